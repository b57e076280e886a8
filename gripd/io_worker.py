"""The I/O worker: everything of `gripd run` that is not the control loop.

It drains the rings the control thread fills (see :mod:`gripd.ipc`), writes
the MCAP recording, keeps a mirror of the state (latest tick, the replica of the
fault registry built from its events, loop figures) for the API, prints the live
status line, and, after a grasp cycle,
writes its Fig. 8 plot and summary.  It runs in its own process (default) so
its Python work never holds the control process's GIL, or as a thread of the
control process for comparison (``loop.io: thread``).

It exits when the control side sends the internal ``shutdown`` event, or
when the control process dies (PR_SET_PDEATHSIG, plus a parent check).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import math
import os
import pickle
import select
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gripd.blackbox import FAILED, WRITTEN
from gripd.commands import Reply
from gripd.control.sequence import FINAL_STEPS
from gripd.errors import GripdError
from gripd.faults import DISK_CLEAR, EVENT_KINDS, FaultRegistry
from gripd.files import write_whole
from gripd.ipc import Channels, Layout, SharedChannels, drain
from gripd.ring import FIELD_NAMES, Flags

_PR_SET_PDEATHSIG = 1
_FINAL_STEPS = frozenset(s.name.lower() for s in FINAL_STEPS)
#: ticks in the loop figures (wake-up and compute p99) of the state mirror
_WINDOW = 1000
_PERCENTILE_EVERY_S = 0.1
#: how often the free space where the recording is written is looked at (s)
_DISK_EVERY_S = 5.0
#: how long the exit waits for a cycle's plot and summary to be written (s); the
#: recording is closed before this wait, and the daemon gives the whole exit IO_JOIN_S.
#: Not after a signal: SIGTERM is to end gripd within 100 ms, and drawing the plot of a
#: grasp that ended just before takes 1-2 s (the recording has the cycle)
_CYCLE_WRITE_S = 2.0
#: the black box's events, printed on the terminal as they come back numbered
_BLACKBOX_TOLD = frozenset((WRITTEN, FAILED))


@dataclass
class IoSpec:
    """What the I/O worker needs; picklable (passed to the I/O process on its stdin)."""

    #: the shared mapping's descriptor, as the I/O process inherits it; None when the
    #: worker is a thread
    shm: int | None
    layout: Layout
    #: the read end of the wake-up pipe, as the I/O process inherits it
    wake: int | None
    parent_pid: int
    config: dict[str, Any]
    period_s: float
    start_ns: int
    record_path: str | None = None
    #: what `gripd gains` prints, attached to every recording file
    gains: dict[str, Any] | None = None
    out_dir: str | None = None
    #: where black-box files go (gripd.blackbox); None: no black box
    blackbox_dir: str | None = None
    status_line: bool = False
    api: bool = False
    #: keep off the control thread's CPU (loop.cpu), and yield to it under SCHED_OTHER
    avoid_cpu: int | None = None
    #: added to the control process's nice (:func:`io_nice`)
    nice: int = 10
    #: how often the rings are looked at when nothing pokes the worker (loop.io_poll_s)
    poll_s: float = 0.01
    #: the write end of the start-up pipe: a byte on it when the worker takes ticks from
    #: now on (recording, black box and API started), then closed; the control loop
    #: starts on it (gripd.daemon).  None: nobody waits
    ready: int | None = None


@dataclass
class StateMirror:
    """The latest state as seen from the I/O side (what `status` and `state` report)."""

    row: dict[str, Any] = field(default_factory=dict)
    mode: str = "unconfigured"
    step: str = "idle"
    #: the last grasp's outcome (gripd.control.sequence.OUTCOMES), None while one runs
    outcome: str | None = None
    #: the replica of the control thread's fault registry, built from its events only
    faults: FaultRegistry = field(default_factory=FaultRegistry)
    overruns: int = 0
    rows_seen: int = 0
    rows_lost: int = 0
    wake_p99_s: float = 0.0
    compute_p99_s: float = 0.0
    events: int = 0
    #: events the control side could not hand over (gaps in their seq)
    events_lost: int = 0
    last_seq: int = -1

    @property
    def active_faults(self) -> list[str]:
        return self.faults.active


class CycleWriter:
    """One background thread that writes finished cycles' summaries and plots.

    One at a time: pyplot is not thread-safe, and a burst of short cycles (grasp,
    then release or a fault at once, as a client may do many times) must not start
    a plotting thread each. A cycle that finishes while another is being written
    replaces any cycle still waiting (``replaced`` counts them; the recording has
    them all).
    """

    def __init__(self, write: Callable[..., None], say: Callable[[str], None]) -> None:
        self._write = write
        self._say = say
        self._cond = threading.Condition()
        self._pending: tuple[Any, ...] | None = None
        self._busy = False
        self._closing = False
        self._thread: threading.Thread | None = None
        self.replaced = 0

    def submit(self, job: tuple[Any, ...]) -> None:
        with self._cond:
            if self._pending is not None:
                self.replaced += 1
            self._pending = job
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="gripd-cycle", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closing)
                job, self._pending = self._pending, None
                if job is None:
                    return
                self._busy = True
            try:
                self._write(*job)
            except Exception as exc:  # a plotting bug must not stop the next cycle's plot
                self._say(f"gripd: cannot write the cycle's plot/summary: {exc!r}")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    @property
    def idle(self) -> bool:
        return self._pending is None and not self._busy

    def close(self, timeout_s: float) -> bool:
        """Write what is waiting, within ``timeout_s``; True when everything was written."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
            return self._cond.wait_for(lambda: self.idle, timeout_s)


class IoWorker:
    """Runs in the I/O process (or thread) until the control side shuts it down."""

    def __init__(self, spec: IoSpec, channels: Channels, wake_fd: int) -> None:
        self.spec = spec
        self.ch = channels
        self.wake_fd = wake_fd
        self.state = StateMirror()
        self._since = 0
        self._window = np.zeros((2, _WINDOW))
        self._window_rows = 0
        self._last_percentile = 0.0
        self._cycle: list[np.ndarray] | None = None
        self._cycle_events: list[dict[str, Any]] = []
        self._cycle_writer = CycleWriter(self._write_cycle, self._say)
        self._next_id = 1
        #: request id -> (verb, the future its reply resolves)
        self._futures: dict[int, tuple[str, Future[Reply]]] = {}
        self._calibration: tuple[Path | None, float] | None = None
        #: warnings this side raised (through the control thread's registry)
        self._warned: set[str] = set()
        self._last_disk = -math.inf
        self._lock = threading.Lock()
        self._stop = False
        self._hurry = False
        self._recorder: Any = None
        self._blackbox: Any = None
        self.live: Any = None
        self._next_state = self._next_faults = 0.0
        self._last_status = 0.0
        #: callbacks run with each batch of new rows / each event (the API hooks in here)
        self.on_rows: list[Callable[[np.ndarray], None]] = []
        self.on_event: list[Callable[[dict[str, Any]], None]] = []
        self.api: Any = None
        self.messages: list[str] = []

    # ------------------------------------------------------------------ commands (API side)

    def submit(self, verb: str, args: dict[str, Any]) -> Future[Reply]:
        """Queue a request for the control thread; the future resolves with its reply."""
        fut: Future[Reply] = Future()
        with self._lock:
            rid = self._next_id
            self._next_id += 1
            data = json.dumps({"id": rid, "verb": verb, "args": args}).encode()
            if not self.ch.commands.push(data):
                fut.set_result(
                    {"ok": False, "error": {"code": "busy", "message": "the command queue is full"}}
                )
                return fut
            self._futures[rid] = (verb, fut)
        return fut

    def post_event(self, name: str, detail: str) -> None:
        """An ``info`` event of the I/O side's own (the API's refusals), from any thread.

        It goes through the control thread, which numbers and records it like its own
        (a full command ring drops it: the API counts what it refused anyway).
        """
        self.submit("io_event", {"name": name, "detail": detail[:200]})

    # ------------------------------------------------------------------ main loop

    def run(self) -> None:
        spec = self.spec
        try:
            if not self._start_feed():
                return
            self._start_blackbox()
            if spec.api and not self._start_api():
                return
            self._tell_ready()
            while not self._stop:
                with contextlib.suppress(InterruptedError):
                    select.select([self.wake_fd], [], [], spec.poll_s)
                drain(self.wake_fd)
                self._pump()
                self._check_disk()
                if spec.status_line:
                    self._status_line()
                if os.getppid() != spec.parent_pid and spec.shm is not None:
                    break  # the control process is gone (pdeathsig normally ends us first)
            self._pump()
        finally:
            self._close_ready()  # not started: the control side reads end of file
            # a black box still gathering (bounded: it is small and in memory), before the
            # recording so that gets its event; the recording: it is the data; then the
            # API; a plot last (and bounded)
            if self._blackbox is not None:
                if not self._blackbox.close(_CYCLE_WRITE_S):
                    self._say("gripd: exit: a black box was not written in time")
                self._announce_blackbox(exiting=True)
            if self._recorder is not None:
                self._recorder.close()
                self._warn_recording()
            if self.live is not None:
                self.live.close()
            if self.api is not None and not self.api.close():
                self._say(
                    "gripd: exit: the API session's close was given up after "
                    f"{self.api.close_s * 1000:.0f} ms (a client not reading, or a busy host); "
                    "its clients see their links close"
                )
            if not self._cycle_writer.close(0.0 if self._hurry else _CYCLE_WRITE_S):
                self._say(
                    "gripd: exit: the last cycle's plot was not finished"
                    + (" (stopped by a signal)" if self._hurry else " in time")
                )
            if spec.status_line:
                sys.stdout.write("\n")
                sys.stdout.flush()

    def _tell_ready(self) -> None:
        fd = self.spec.ready
        if fd is not None:
            with contextlib.suppress(OSError):
                os.write(fd, b"r")
        self._close_ready()

    def _close_ready(self) -> None:
        fd, self.spec.ready = self.spec.ready, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def _start_feed(self) -> bool:
        """The recording and the live Foxglove view (one feed); False when it cannot start."""
        from gripd.config import Config

        spec = self.spec
        cfg = Config.model_validate(spec.config)
        live = cfg.live.foxglove.enabled
        if not spec.record_path and not live:
            return True
        import foxglove

        from gripd.recording import Feed, Recorder, attachments

        feed = Feed(foxglove.Context(), start_ns=spec.start_ns, period_s=spec.period_s)
        self._recorder = Recorder(
            feed,
            base=Path(spec.record_path).with_suffix("") if spec.record_path else None,
            policy=cfg.recording,
            rig=cfg.rig.name,
            attachments=attachments(spec.config, spec.gains),
        )
        if live:
            from gripd.errors import GripdError
            from gripd.live import LiveView

            view = LiveView(cfg.live.foxglove, feed.context, cfg.rig.name)
            try:
                view.start()
            except GripdError as exc:
                print(f"gripd: live: {exc}", file=sys.stderr, flush=True)
                return False
            self.live = view
            host = cfg.live.foxglove.host
            host = f"[{host}]" if ":" in host else host
            self._say(f"live view: ws://{host}:{view.port} (Foxglove WebSocket)")
        return True

    def _start_blackbox(self) -> None:
        """The black box (gripd.blackbox), when the config keeps one."""
        from gripd.blackbox import BlackBox
        from gripd.config import RecordingConfig

        spec = self.spec
        if spec.blackbox_dir is None:
            return
        rc = RecordingConfig.model_validate(spec.config["recording"])
        self._blackbox = BlackBox(
            Path(spec.blackbox_dir),
            before_s=rc.blackbox_s,
            after_s=rc.blackbox_after_s,
            period_s=spec.period_s,
            start_ns=spec.start_ns,
            config=spec.config,
            gains=spec.gains,
            keep_files=rc.blackbox_keep_files,
        )
        self._announce_blackbox(self._blackbox.check_folder())

    def _announce_blackbox(
        self, outcomes: list[Any] | None = None, *, exiting: bool = False
    ) -> None:
        """Each black box written (an ``info`` event, numbered by the control thread like
        the I/O side's other events) or not (the warning blackbox_failed, in the registry,
        counted per failure; the next one written clears it).  The line on the terminal
        is printed when the event comes back numbered (:meth:`_event`): once it shows,
        the event stream and the recording have it.  At exit the control thread takes no
        more requests: the recording alone gets the event, as ``info``."""
        for o in self._blackbox.outcomes() if outcomes is None else outcomes:
            if exiting:
                t_s = float(self.state.row.get("t_s", 0.0))
                self._event({"t_s": t_s, "kind": "info", "name": o.name, "detail": o.detail})
            elif o.name == WRITTEN:
                self.post_event(WRITTEN, o.detail)
                self._warn("blackbox_failed", False)
            else:
                self._warn("blackbox_failed", True, o.detail, each=True)

    def _warn_recording(self) -> None:
        """What stopped the recording, as an event (and a line on the terminal)."""
        for code, message in self._recorder.warnings():
            self._say(f"gripd: {code}: {message}")
            t_s = float(self.state.row.get("t_s", 0.0))
            self._event({"t_s": t_s, "kind": "info", "name": code, "detail": message})

    def _feed_state(self) -> None:
        """The state on the feed at STATE_RATE_HZ, the faults once a second besides their
        changes (a live client that joins late sees both at once)."""
        from gripd.api.server import faults_snapshot, state_snapshot
        from gripd.recording import STATE_RATE_HZ

        now = time.monotonic()
        if now < self._next_state:
            return
        self._next_state = now + 1.0 / STATE_RATE_HZ
        t_s = float(self.state.row.get("t_s", 0.0))
        rig = self.spec.config["rig"]["name"]
        self._recorder.add_state(t_s, state_snapshot(self.state, rig, self.spec.period_s))
        if now >= self._next_faults:
            self._next_faults = now + 1.0
            self._recorder.add_faults(t_s, faults_snapshot(self.state))

    def _start_api(self) -> bool:
        """Serve the Zenoh API; False (reason on stderr) when it cannot start."""
        from gripd.api.server import ApiServer

        api = ApiServer(self, self.spec.config)
        try:
            api.start()
        except GripdError as exc:
            print(f"gripd: api: {exc}", file=sys.stderr, flush=True)
            return False
        self.api = api
        return True

    def _deliver_replies(self) -> None:
        raw = self.ch.replies.pop()
        if raw is None:
            return
        # the control thread pushed the events of a command (mode, step, faults) before
        # its reply: mirror them first, or a client's next `status` could contradict
        # the reply it has just been given (deactivate -> "inactive", status -> "active")
        self._drain_events()
        while raw is not None:
            msg = json.loads(raw)
            with self._lock:
                verb, fut = self._futures.pop(int(msg["id"]), ("", None))
            reply = msg["reply"]
            if verb == "tare" and reply.get("ok"):
                reply = self._save_tare(reply)
            if fut is not None and not fut.done():
                fut.set_result(reply)
            raw = self.ch.replies.pop()

    def _warn(self, code: str, active: bool, message: str = "", *, each: bool = False) -> None:
        """Raise or clear one of the warnings this side sees, in the one registry;
        ``each``: every raise reaches the registry (a repeat there), not only the first."""
        if active == (code in self._warned) and not (active and each):
            return
        if active:
            self._warned.add(code)
            self.submit("health", {"code": code, "active": 1, "message": message[:200]})
        else:
            self._warned.discard(code)
            self.submit("health", {"code": code, "active": 0})

    def _check_disk(self) -> None:
        path = self.spec.record_path
        now = time.monotonic()
        if path is None or now - self._last_disk < _DISK_EVERY_S:
            return
        self._last_disk = now
        try:
            st = os.statvfs(Path(path).parent)
        except OSError:
            return
        free_mb = st.f_bavail * st.f_frsize / 1e6
        floor_mb = float(self.spec.config.get("recording", {}).get("warn_free_mb", 0.0))
        if free_mb < floor_mb:
            self._warn("disk_low", True, f"{free_mb:.0f} MB free for the recording")
        elif free_mb > floor_mb * DISK_CLEAR:
            self._warn("disk_low", False)

    def _save_tare(self, reply: Reply) -> Reply:
        """Persist a tare's offset (the control thread only applied it in memory).

        The reply says whether it was saved: ``saved``, ``file`` and, when saving
        failed, ``save_error`` (the offset then holds until gripd restarts, which
        reads the file's old one back).
        """
        from gripd.drivers.calibration import save_offset

        path, gain = self._calibration_file()
        if path is None:
            return {**reply, "saved": False, "file": None}
        try:
            save_offset(path, float(reply["offset_counts"]), gain)
        except GripdError as exc:
            self._warn("calibration_unsaved", True, str(exc))
            return {**reply, "saved": False, "file": str(path), "save_error": str(exc)}
        self._warn("calibration_unsaved", False)
        return {**reply, "saved": True, "file": str(path)}

    def _calibration_file(self) -> tuple[Path | None, float]:
        if self._calibration is None:
            from gripd.config import Config
            from gripd.drivers.calibration import gain_nm_per_count

            cfg = Config.model_validate(self.spec.config)
            f = cfg.driver.calibration.file
            self._calibration = (Path(f) if f else None, gain_nm_per_count(cfg))
        return self._calibration

    def _drain_events(self) -> None:
        while True:
            raw = self.ch.events.pop()
            if raw is None:
                break
            self._event(json.loads(raw))

    def _pump(self) -> None:
        # replies first, and again between the longer steps: a client is waiting on
        # each (the API holds its query until then), and a reply the control thread
        # wrote while this pump records would otherwise wait for the whole pump
        deliver = self._deliver_replies
        deliver()
        rows, self._since, lost = self.ch.ticks.read_since(self._since)
        box = self._blackbox
        if box is not None:
            # a fault's event before the rows past it: a batch can hold seconds of ticks
            # (the I/O side's start-up), more than the black box's ring keeps
            self._drain_events()
            box.add_rows(rows)
        st = self.state
        if lost:
            st.rows_lost += lost
        if len(rows):
            st.rows_seen += len(rows)
            self._mirror(rows)
            deliver()
            if self._recorder is not None:
                # the events of these rows' ticks first: a file split at an event (a grasp
                # cycle's start) then starts exactly at its tick
                self._drain_events()
                self._recorder.add_rows(rows)
                self._warn_recording()
                self._feed_state()
                deliver()
            if self._cycle is not None:
                self._cycle.append(rows)
            for fn in self.on_rows:
                fn(rows)
            deliver()
        self._drain_events()
        if box is not None:
            box.poll()
            self._announce_blackbox()
        # progress the control side can see: a pump that hangs stops moving this
        self.ch.ticks.mark_consumed(self._since)

    def _mirror(self, rows: np.ndarray) -> None:
        st = self.state
        last = rows[-1]
        st.row = dict(zip(FIELD_NAMES, last.item(), strict=True))  # one .item(): 16 cost ~0.5 ms
        st.overruns += int(np.count_nonzero(rows["flags"] & int(Flags.OVERRUN)))
        # loop figures over the last _WINDOW ticks (~2 s), kept in a preallocated ring;
        # the percentiles at most every _PERCENTILE_EVERY_S: computed on every pump they
        # cost ~1.5 ms, which delayed the API's command replies queued behind them
        n = min(len(rows), _WINDOW)
        idx = (self._window_rows + np.arange(n)) % _WINDOW
        self._window[0, idx] = rows["wake_latency_s"][-n:]
        self._window[1, idx] = rows["compute_s"][-n:]
        self._window_rows += n
        now = time.monotonic()
        if now - self._last_percentile >= _PERCENTILE_EVERY_S:
            self._last_percentile = now
            p99 = np.percentile(self._window[:, : min(self._window_rows, _WINDOW)], 99, axis=1)
            st.wake_p99_s = float(p99[0])
            st.compute_p99_s = float(p99[1])

    def request_stop(self, hurry: bool = False) -> None:
        """End ``run`` after the current pass (safe from a signal handler: sets flags);
        ``hurry``: without waiting for a cycle's plot."""
        self._hurry = self._hurry or hurry
        self._stop = True

    def _event(self, ev: dict[str, Any]) -> None:
        st = self.state
        kind, name = ev.get("kind"), ev.get("name")
        if kind == "internal":
            if name == "shutdown":
                self._hurry = self._hurry or bool(ev.get("hurry"))
                self.request_stop()
            return
        if self._blackbox is not None:
            self._blackbox.on_event(ev)  # a fault raised: data.blackbox names its file
            if name in _BLACKBOX_TOLD and kind in ("info", "warning") and ev.get("detail"):
                self._say(f"gripd: {name}: {ev['detail']}")
        st.events += 1
        seq = ev.get("seq")
        if isinstance(seq, int):
            if seq > st.last_seq + 1:
                st.events_lost += seq - st.last_seq - 1
            st.last_seq = max(st.last_seq, seq)
        if kind == "mode":
            st.mode = str(name)
        elif kind == "step":
            st.step = str(name)
            if name in _FINAL_STEPS:
                data = ev.get("data")
                st.outcome = str(data["outcome"]) if isinstance(data, dict) else None
            if name == "move_to_object":
                st.outcome = None
                self._cycle = []
                self._cycle_events = []
            if self._cycle is not None:
                self._cycle_events.append(ev)
            if name in _FINAL_STEPS and self._cycle is not None:
                self._finish_cycle()
        elif kind in EVENT_KINDS:
            st.faults.apply(ev)
            if kind == "fault" and self._cycle is not None:
                self._cycle_events.append(ev)
                self._finish_cycle()
        if self._recorder is not None:
            self._recorder.add_event(ev)
            if kind == "mode" or kind in EVENT_KINDS:
                from gripd.api.server import faults_snapshot

                self._recorder.add_faults(float(ev["t_s"]), faults_snapshot(st))
        for fn in self.on_event:
            fn(ev)

    def _finish_cycle(self) -> None:
        """After a grasp cycle: its summary and Fig. 8 plot in the output folder.

        On the cycle writer's thread: plotting takes ~1 s, and this thread also
        resolves the API's command replies (they would wait behind the plot).
        """
        cycle, self._cycle = self._cycle, None
        out = self.spec.out_dir
        if not cycle or out is None:
            return
        self._cycle_writer.submit((cycle, list(self._cycle_events), out))

    def _write_cycle(self, cycle: list[np.ndarray], events: list[dict[str, Any]], out: str) -> None:
        from gripd.metrics import grasp_metrics
        from gripd.plot import fig8

        rows = np.concatenate(cycle)
        grasp_nm = float(self.spec.config["sequence"]["grasp_torque_nm"])
        summary = grasp_metrics(rows, events, self.spec.period_s, grasp_nm)
        path = Path(out)
        try:
            # whole or not at all: a client waits for the file to exist, then reads it
            text = json.dumps(_finite(summary), indent=2) + "\n"
            write_whole(path / "summary.json", text.encode())
            fig8(rows, events, path / "fig8.png", title="gripd run: grasp cycle")
        except (OSError, ValueError) as exc:
            self._say(f"gripd: cannot write the cycle's plot/summary: {exc}")
            return
        self._say(f"cycle finished: plot {path / 'fig8.png'}, summary {path / 'summary.json'}")

    def _say(self, text: str) -> None:
        self.messages.append(text)
        if self.spec.status_line:
            sys.stdout.write("\r\033[K" + text + "\n")
            sys.stdout.flush()
        else:
            print(text, flush=True)

    def _status_line(self) -> None:
        now = time.monotonic()
        if now - self._last_status < 0.25:
            return
        self._last_status = now
        st = self.state
        r = st.row
        if not r:
            return
        faults = ",".join(st.active_faults) or "-"
        line = (
            f"{st.mode:<8} {st.step:<15} θ {r['arm_position_rad']:+7.4f} rad  "
            f"Γ {r['torque_nm']:+8.5f} N·m  u {r['arm_voltage_v']:+6.2f}/"
            f"{r['finger_voltage_v']:+5.3f} V  p99 {st.wake_p99_s * 1e6:5.0f} µs  "
            f"overruns {st.overruns}  faults {faults}"
        )
        sys.stdout.write("\r\033[K" + line)
        sys.stdout.flush()


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v


def io_nice(loop_cpu: int | None) -> int:
    """How much nicer than the control process the I/O process runs.

    10 where the two can share a CPU (no ``loop.cpu``): under SCHED_OTHER the control
    thread then wins the CPU from the pump and the API.  0 where the control thread has
    a CPU of its own, which the I/O process keeps off: yielding there protects nothing,
    and at nice 10 any other program at nice 0 took the I/O process's CPU (the API soak
    on a busy host: the pump runnable and waiting for 3 s, io_stalled; the Zenoh session
    silent past its lease, its clients' queries in flight lost).
    """
    return 10 if loop_cpu is None else 0


def _stay_out_of_the_way(spec: IoSpec) -> None:
    """Lower priority than the control thread, and off its CPU when it has one of its own."""
    try:
        os.nice(spec.nice)
    except OSError:
        pass
    if spec.avoid_cpu is not None:
        others = os.sched_getaffinity(0) - {spec.avoid_cpu}
        if others:
            try:
                os.sched_setaffinity(0, others)
            except OSError:
                pass


#: SIGTERMs this process got (a list: the handler only changes what is in it)
_SIGTERMS = [0]


def sigterm(workers: list[IoWorker]) -> None:
    """SIGTERM: stop the pump at its next pass (it drains, closes the recording, exits).

    Never raise from here: an exception thrown into the main thread at an arbitrary
    bytecode can leave a lock held (a queue's mutex was, and the API's close() then hung
    forever in an orphaned process).  A second SIGTERM means the control process gave up
    waiting (``IO_JOIN_S``): exit at once.
    """
    _SIGTERMS[0] += 1
    if _SIGTERMS[0] > 1:
        os._exit(1)
    for w in workers:
        w.request_stop(hurry=True)


def io_process_entry() -> None:
    """Where the I/O process starts (gripd.daemon launches it): its IoSpec comes
    pickled on stdin, written by the control process that started it."""
    try:
        # the pipe from the control process that started us (as multiprocessing spawn)
        spec = pickle.load(sys.stdin.buffer)  # noqa: S301
    except (EOFError, pickle.UnpicklingError):
        os._exit(1)  # the control process died before it wrote the whole spec
    io_process_main(spec)


def io_process_main(spec: IoSpec) -> None:
    """The I/O process, given its spec."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass
    if os.getppid() != spec.parent_pid:
        return  # the parent died before we got here
    # SIGTERM (pdeathsig, or systemd's KillMode=mixed) ends the worker cleanly;
    # SIGINT (Ctrl-C reaches the whole process group) is the control process's to handle
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _stay_out_of_the_way(spec)
    # Zenoh's callback threads must not wait 5 ms (the default) for the GIL while the
    # worker thread records: a short switch interval keeps query replies prompt
    # (50 µs: status p99 1.2-1.5 ms against 1.4-1.6 ms at 200 µs, inside this VM's
    # run-to-run noise; no cost seen on the loop)
    sys.setswitchinterval(5e-5)
    workers: list[IoWorker] = []
    signal.signal(signal.SIGTERM, lambda _sig, _frame: sigterm(workers))
    assert spec.shm is not None and spec.wake is not None
    shared = SharedChannels(spec.layout, spec.shm)
    worker = IoWorker(spec, shared.channels, spec.wake)  # non-blocking: Wakeup's pipe2
    workers.append(worker)
    code = 1
    try:
        if not _SIGTERMS[0]:
            worker.run()
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        del worker
        shared.close()
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
            sys.stderr.flush()
        # the recording is closed and synced: skip the interpreter teardown (tens of
        # ms), the control process is waiting for us to exit.  Whatever happened: an
        # exception that reached multiprocessing would have it wait, before exiting,
        # for every non-daemon thread (zenoh-python's callback threads), forever (I/O
        # processes were found so, orphaned, after their control process was SIGKILLed)
        os._exit(code)
