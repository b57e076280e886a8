"""`gripd run`: the real-time daemon.

Start-up order matters:

1. the driver opens (a failure exits 1 with the driver's reason; nothing was
   powered);
2. the I/O process is spawned (before the real-time set-up, so it inherits
   neither SCHED_FIFO nor the memory lock);
3. real-time set-up of the control thread (each step reported, none fatal);
4. the I/O side says it takes ticks (its recording and API started): the loop waits
   for it, so the tick ring never holds rows nobody will take;
5. the loop runs: sensors verified -> INACTIVE -> ``READY=1`` to systemd;
   ``WATCHDOG=1`` every ~100 ms from the loop's own progress, so a stuck
   loop stops the pings; ``STATUS=`` once a second.

Whatever ends the loop (SIGTERM/SIGINT, ``--duration``, an exception), the
``finally`` writes zero volts through the driver and closes it, then tells
the I/O process (back at the control process's nice) to drain the rings and
close the recording; while it does, the loop's figures are gathered; once it
has exited, ``--stats-json`` is written.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gripd.commands import Request
from gripd.config import Config
from gripd.control.report import gains_report
from gripd.drivers import create_driver
from gripd.drivers.base import Command, Driver
from gripd.errors import DriverError, OutputError
from gripd.health import Health
from gripd.io_worker import IoSpec, IoWorker, io_nice
from gripd.ipc import Channels, EventWriter, Layout, SharedChannels, ShmCommandQueue, Wakeup
from gripd.loop import ControlLoop, RealtimeReport, realtime_setup
from gripd.notify import SdNotifier, ticks_between_pings
from gripd.rehearsal import rehearsal_for
from gripd.ring import TickRing
from gripd.supervisor import Mode, Supervisor, SupervisorEvent

#: how long the I/O process may go without progress at exit, draining the rings and
#: closing the recording, before it is given up (s)
IO_JOIN_S = 5.0
#: how long the loop's start, and the stop, wait for an I/O worker that has not started
#: taking ticks (s)
IO_START_S = 30.0

#: perf_counter stamps of the shutdown: "signal", "zero" (outputs zeroed), "closed"
timing: dict[str, float] = {}


@dataclass
class RunOptions:
    duration_s: float | None = None
    stats_json: Path | None = None
    cycle: bool = False
    out_dir: Path | None = None
    status_line: bool = False
    api: bool = False


class _IoHandle:
    """The I/O worker, as a process (default) or a thread (``loop.io: thread``)."""

    def __init__(self, cfg: Config, spec_kw: dict[str, Any], layout: Layout) -> None:
        self.wake = Wakeup()
        self.mode = cfg.loop.io
        self.proc: subprocess.Popen[bytes] | None = None
        self.thread: threading.Thread | None = None
        #: the start-up pipe (IoSpec.ready): the worker writes a byte on it once it takes
        #: ticks, and its end closes when it exits (or gives up starting)
        self._ready_r, ready_w = os.pipe2(os.O_CLOEXEC)
        if self.mode == "process":
            self.shared: SharedChannels | None = SharedChannels(layout)
            self.channels: Channels = self.shared.channels
            spec = IoSpec(
                shm=self.shared.fd, layout=layout, wake=self.wake.r, ready=ready_w, **spec_kw
            )
            try:
                self.proc = _start_io_process(spec)
            finally:
                os.close(ready_w)  # the child's copy is the one that counts
        else:
            self.shared = None
            self.channels = Channels(memoryview(bytearray(layout.size)), layout, init=True)
            spec = IoSpec(shm=None, layout=layout, wake=None, ready=ready_w, **spec_kw)
            self.worker = IoWorker(spec, self.channels, self.wake.r)
            self.thread = threading.Thread(target=self.worker.run, name="gripd-io", daemon=True)
            self.thread.start()
        #: the supervisor's events into the event ring (a full ring: they wait, in order)
        self.events = EventWriter(self.channels, self.wake.poke)

    def wait_ready(self, timeout_s: float, stopping: Callable[[], bool]) -> str | None:
        """Until the worker takes ticks: None then; "io_died" when it exited first (or
        gave up starting: the recording or the API could not start), "io_not_started"
        after ``timeout_s``; None too as soon as ``stopping()`` (a signal: the loop then
        runs no tick)."""
        fd, self._ready_r = self._ready_r, -1
        deadline = time.monotonic() + timeout_s
        try:
            while not stopping():
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return "io_not_started"
                with contextlib.suppress(InterruptedError):
                    readable, _, _ = select.select([fd], [], [], min(left, 0.05))
                    if readable:
                        return None if os.read(fd, 1) else "io_died"
            return None
        finally:
            os.close(fd)

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.poll() is None
        return self.thread is not None and self.thread.is_alive()

    def _patience(self, idle_s: float) -> Callable[[], bool]:
        """Whether the worker is still worth waiting for at its stop: while it takes
        ticks, and ``idle_s`` after the last it took; one that has taken none yet is
        still starting (imports, the API: seconds on a slow or busy host) and gets
        ``IO_START_S`` from now.  A fixed wait gave up on a worker still importing, and
        the recording was never written."""
        ring = self.channels.ticks
        seen = [ring.consumed(), time.monotonic()]

        def keep() -> bool:
            now, consumed = time.monotonic(), ring.consumed()
            if consumed != seen[0]:
                seen[0], seen[1] = consumed, now
                return True
            return now - seen[1] < (IO_START_S if consumed == 0 else idle_s)

        return keep

    def stop(self, timeout_s: float, hurry: bool = False) -> None:
        """Ask the worker to drain and stop (:meth:`wait` for it), at the control
        process's own priority.

        ``hurry`` (a signal stopped gripd): the worker does not wait for a cycle's plot.
        """
        if self.proc is not None:
            _renice(self.proc.pid, os.getpriority(os.PRIO_PROCESS, 0))
        # after every event still waiting for room in the ring: the worker stops at it
        stop = json.dumps(
            {"seq": -1, "t_s": 0.0, "kind": "internal", "name": "shutdown", "hurry": hurry}
        )
        keep = self._patience(timeout_s)
        while True:
            self.events.retry()
            if not self.events.waiting and self.channels.events.push(stop.encode()):
                break
            if not keep() or not self.alive():
                break
            self.wake.poke()
            time.sleep(0.005)
        self.wake.poke()

    def wait(self, timeout_s: float) -> bool:
        """After :meth:`stop`: True when the worker finished, False when it was given up
        (no progress for ``timeout_s``, see :meth:`_patience`; a process is then sent
        SIGTERM, its own stop, and given 1 s more)."""
        done = True
        keep = self._patience(timeout_s)
        if self.proc is not None:
            if not _exited(self.proc, keep):
                done = False
                self.proc.terminate()
                deadline = time.monotonic() + 1.0
                _exited(self.proc, lambda: time.monotonic() < deadline)
        elif self.thread is not None:
            while self.thread.is_alive() and keep():
                self.thread.join(0.1)
            done = not self.thread.is_alive()
        if self.shared is not None:
            self.shared.close()
        self.wake.close()
        if self._ready_r >= 0:  # the loop never waited for the start (it failed before)
            os.close(self._ready_r)
            self._ready_r = -1
        return done


#: the I/O process's program: this interpreter with the control process's module path
#: (the spec follows on its stdin)
_IO_BOOT = (
    "import json, sys; sys.path[:] = json.loads(sys.argv[1]); "
    "from gripd.io_worker import io_process_entry; io_process_entry()"
)


def _start_io_process(spec: IoSpec) -> subprocess.Popen[bytes]:
    """A fresh interpreter (no fork of this process and its state) that inherits the
    shared mapping, the wake-up pipe's read end and the start-up pipe's write end, at
    the same numbers.

    Not multiprocessing's ``spawn``: it starts a resource tracker, a third process
    with nothing to track here (the mapping has no name) that systemd would wait for
    at every stop (its exit came 10-70 ms after gripd's).
    """
    assert spec.shm is not None and spec.wake is not None and spec.ready is not None
    proc = subprocess.Popen(
        [sys.executable, "-c", _IO_BOOT, json.dumps(sys.path)],
        stdin=subprocess.PIPE,
        pass_fds=(spec.shm, spec.wake, spec.ready),
    )
    assert proc.stdin is not None
    # a few kB into an empty pipe: no wait; a child already dead is io_died later
    with contextlib.suppress(BrokenPipeError):
        proc.stdin.write(pickle.dumps(spec))
    with contextlib.suppress(BrokenPipeError):
        proc.stdin.close()
    return proc


def _exited(proc: subprocess.Popen[bytes], keep: Callable[[], bool]) -> bool:
    """Wait for the child to exit while ``keep()`` says so, and reap it: woken the
    moment it exits (a pidfd), where ``Popen.wait`` with a timeout polls with a back-off
    of up to 50 ms (the stop took 24, 41 or 74 ms, in steps)."""
    if proc.returncode is not None:
        return True
    try:
        fd: int | None = os.pidfd_open(proc.pid)
    except OSError:
        fd = None  # a kernel before 5.3: the polling wait
    try:
        while True:
            if fd is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(0.1)
                    return True
            elif select.select([fd], [], [], 0.1)[0]:
                proc.wait()
                return True
            if not keep():
                return False
    finally:
        if fd is not None:
            os.close(fd)


def _renice(pid: int, nice: int) -> None:
    """Every thread of process ``pid`` to ``nice`` (Linux keeps a nice per thread).

    The I/O process runs at ``IoSpec.nice`` beside the loop; once the loop has stopped
    nothing is left to yield to, and at nice 10 its exit waited for a busy host's CPU.
    Lowering a nice needs CAP_SYS_NICE or RLIMIT_NICE (gripd.service: LimitNICE=20);
    without either, nothing changes.
    """
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return
    for tid in tids:
        with contextlib.suppress(OSError, ValueError):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)


#: loop stop reasons that are the I/O side's failure: exit 1 (systemd restarts gripd)
_IO_FAULTS = {
    "io_died": "the I/O process died",
    "io_stalled": "the I/O process stalled",
    "io_not_started": f"the I/O process did not start taking ticks within {IO_START_S:g} s",
}


class IoStallWatch:
    """The I/O side's progress as the control thread sees it: the ring's consumed word.

    Armed once the I/O side has taken its first ticks (it imports and opens the API
    first, which takes a while on a slow host); then rows waiting and no progress for
    ``stall_s`` is a stall. Two shared words read: cheap enough for any tick.
    """

    def __init__(self, ring: TickRing, stall_s: float) -> None:
        self.ring = ring
        self.stall_s = stall_s
        self._last = 0
        self._since_s = 0.0
        #: the longest time seen without progress while rows waited (s): the margin a
        #: busy host left below ``stall_s`` (``--stats-json``: ``io.longest_stall_s``)
        self.longest_s = 0.0

    def lag(self) -> int | None:
        """Ticks the I/O side has yet to take; None before it has taken any."""
        consumed = self.ring.consumed()
        return self.ring.written() - consumed if consumed else None

    def stalled_s(self, now_s: float) -> float | None:
        """How long the I/O side has made no progress, once that is ``stall_s`` or more."""
        consumed = self.ring.consumed()
        if consumed == 0:
            return None
        if consumed != self._last or self.ring.written() == consumed:
            self._last = consumed
            self._since_s = now_s
            return None
        idle_s = now_s - self._since_s
        self.longest_s = max(self.longest_s, idle_s)
        return idle_s if idle_s >= self.stall_s else None


def _record_path(cfg: Config, opts: RunOptions) -> Path | None:
    if not cfg.recording.enabled:
        return None
    if opts.out_dir is not None:
        return opts.out_dir / "recording.mcap"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path(cfg.recording.dir) / f"gripd-{stamp}.mcap"


def _blackbox_dir(cfg: Config, opts: RunOptions) -> Path | None:
    r = cfg.recording
    if not r.blackbox_s:
        return None
    if r.blackbox_dir is not None:
        return Path(r.blackbox_dir)
    return (opts.out_dir or Path(r.dir)) / "blackbox"


def _prepare_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {path}: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path} is not writable")


def run_daemon(cfg: Config, opts: RunOptions) -> int:
    """Run until signalled or ``duration_s``; returns the process exit code."""
    record = _record_path(cfg, opts)
    blackbox = _blackbox_dir(cfg, opts)
    if record is not None:
        _prepare_dir(record.parent)
    if opts.out_dir is not None:
        _prepare_dir(opts.out_dir)
    driver = create_driver(cfg)
    driver.open()  # DriverOpenError -> the CLI exits 1 with the reason
    io: _IoHandle | None = None
    loop: ControlLoop | None = None
    sup: Supervisor | None = None
    watch: IoStallWatch | None = None
    sd = SdNotifier()
    rt = RealtimeReport()
    exit_code = 0
    reason = "stopped"
    try:
        layout = Layout(ticks=cfg.loop.ring_ticks)
        io = _IoHandle(
            cfg,
            {
                "parent_pid": os.getpid(),
                "config": cfg.model_dump(mode="json"),
                "period_s": cfg.rig.period_s,
                "start_ns": time.time_ns(),
                "record_path": str(record) if record else None,
                "gains": gains_report(cfg) if record or blackbox else None,
                "out_dir": str(opts.out_dir) if opts.out_dir else None,
                "blackbox_dir": str(blackbox) if blackbox else None,
                "status_line": opts.status_line,
                "avoid_cpu": cfg.loop.cpu,
                "nice": io_nice(cfg.loop.cpu),
                "poll_s": cfg.loop.io_poll_s,
                "api": opts.api,
            },
            layout,
        )
        poke = io.wake.poke
        on_event = io.events

        def event(ev: SupervisorEvent) -> None:
            on_event(ev)
            if ev["kind"] == "mode" and ev["name"] == "inactive" and not ready[0]:
                ready[0] = True
                sd.ready("sensors verified, inactive")

        ready = [False]
        sup = Supervisor(
            cfg,
            driver,
            io.channels.ticks,
            commands=ShmCommandQueue(io.channels, poke),
            on_event=event,
        )
        loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s, rehearse=rehearsal_for(cfg))
        _install_signals(loop, sup)
        health, watch = _add_hooks(loop, sup, sd, io, opts, cfg)
        rt = realtime_setup(cfg.loop)
        health.realtime(rt)
        max_ticks = None
        if opts.duration_s is not None:
            # the stepped clock runs in plant time: --duration is that many ticks of it
            per_tick_s = cfg.rig.period_s if cfg.loop.clock == "stepped" else cfg.wall_period_s
            max_ticks = max(1, round(opts.duration_s / per_tick_s))
        # the loop starts once the I/O side takes ticks: until then the ring would fill
        # with rows nobody records (a busy host starved a starting I/O process at nice
        # 10 past the ring's 16 s once, and the recording lost its first ticks)
        sd.status("starting the I/O side")
        not_started = io.wait_ready(IO_START_S, lambda: loop.stopping)
        if not_started is not None:
            loop.stop(not_started)
        sd.status("verifying sensors")
        loop.run(max_ticks=max_ticks)
        reason = loop.stop_reason or "duration reached"
        sup.shutdown(reason)
        if reason in _IO_FAULTS:
            reason = _IO_FAULTS[reason]
            exit_code = 1
        elif sup.mode is Mode.UNCONFIGURED and reason != "signal":
            exit_code = 1
            reason = "sensors never verified (no fresh, plausible readings)"
    finally:
        _zero_and_close(driver)
        timing["zero"] = time.perf_counter()
        sd.stopping(f"stopping: {reason}")
        if io is not None:
            io.stop(IO_JOIN_S, hurry=reason == "signal")
        # the loop's figures (~10 ms of histogram walks) while the I/O process drains
        # and closes (on the other CPU), off the path from the signal to the exit
        stats = None
        if opts.stats_json is not None and loop is not None and sup is not None:
            stats = _stats(cfg, loop, sup, driver, rt, reason, watch)
        io_ok = io.wait(IO_JOIN_S) if io is not None else True
        timing["closed"] = time.perf_counter()
        if stats is not None:
            assert opts.stats_json is not None
            stats["io_closed_cleanly"] = io_ok
            stats["shutdown"] = {
                f"{k}_after_signal_s": timing[k] - timing["signal"]
                for k in ("zero", "closed")
                if "signal" in timing and k in timing
            }
            stats["events_lost"] = io.events.lost if io is not None else 0
            stats["cycle"] = _cycle_summary(opts.out_dir)
            _write_stats(opts.stats_json, stats)
        sd.close()
    if reason != "signal" and exit_code:
        print(f"gripd: {reason}", file=sys.stderr)
    return exit_code


def _zero_and_close(driver: Driver) -> None:
    try:
        driver.write(Command())
    except DriverError:
        pass  # close() tries again and the boards' own watchdog zeroes the outputs anyway
    driver.close()


def _install_signals(loop: ControlLoop, sup: Supervisor) -> None:
    """SIGTERM/SIGINT end the loop; SIGUSR1 is a local e-stop (e.g. from a hardware input)."""

    def stop(_signum: int, _frame: object) -> None:
        if loop.stop_reason is None:
            timing["signal"] = time.perf_counter()
        loop.stop()

    def estop(_signum: int, _frame: object) -> None:
        sup.estop_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGUSR1, estop)


def _add_hooks(
    loop: ControlLoop, sup: Supervisor, sd: SdNotifier, io: _IoHandle, opts: RunOptions, cfg: Config
) -> tuple[Health, IoStallWatch]:
    period = cfg.wall_period_s
    every = ticks_between_pings(sd, period)
    if every:
        # from the loop's own progress: a loop that stops ticking stops pinging
        loop.every(every, lambda _t: sd.watchdog())
    ticks_per_s = max(1, round(1.0 / period))
    watch = IoStallWatch(io.channels.ticks, cfg.loop.io_stall_s)
    health = Health(sup, loop, watch.lag, period)

    def status(_tick: int) -> None:
        health.check()  # the graded warnings, once a second
        w = loop.window
        seq = sup.sequence
        lag = watch.lag()
        sd.status(
            f"{sup.mode.name.lower()} step={seq.step.name.lower() if seq else 'idle'} "
            f"wake_p99={w.percentile(99) * 1e6:.0f}us max={w.max_s * 1e6:.0f}us "
            f"overruns={loop.overruns} faults={','.join(sup.faults.active) or '-'} "
            f"warnings={','.join(sup.faults.warnings) or '-'} "
            f"io_lag={'starting' if lag is None else lag}"
        )
        w.reset()
        if not io.alive():
            sup.fault("io_died", "the I/O process stopped: no recording, no API")
            loop.stop("io_died")

    loop.every(ticks_per_s, status)

    def io_progress(_tick: int) -> None:
        stalled_s = watch.stalled_s(time.monotonic())
        if stalled_s is not None:
            sup.fault(
                "io_stalled",
                f"the I/O process took no ticks for {stalled_s:.1f} s: no recording, no API",
            )
            loop.stop("io_stalled")

    loop.every(max(1, round(0.1 / period)), io_progress)
    events = io.events
    # events waiting for room in the event ring (the I/O side is behind): every ~10 ms
    loop.every(max(1, round(0.01 / period)), lambda _t: events.retry() if events.waiting else None)
    if opts.cycle:
        started = [False]

        def cycle(_tick: int) -> None:
            if not started[0] and sup.mode is Mode.INACTIVE:
                started[0] = True
                for verb in ("activate", "grasp"):
                    reply = sup.apply(Request(verb))
                    if reply is not None and not reply.get("ok"):
                        sup.emit("info", "cycle_refused", json.dumps(reply))
                        break

        loop.every(1, cycle)
    return health, watch


def _stats(
    cfg: Config,
    loop: ControlLoop,
    sup: Supervisor,
    driver: Driver,
    rt: RealtimeReport,
    reason: str,
    watch: IoStallWatch | None,
) -> dict[str, Any]:
    """``--stats-json`` but what the I/O process's exit tells (``io_closed_cleanly``,
    ``shutdown``, ``events_lost``, ``cycle``: :func:`run_daemon` adds them)."""
    return {
        "rig": cfg.rig.name,
        "reason": reason,
        "mode": sup.mode.name.lower(),
        "faults": sup.faults.as_dict(),
        "loop": loop.stats(),
        "realtime": rt.as_dict(),
        "driver": driver.health(),
        "events": sup.events,
        "io": {
            "stall_limit_s": cfg.loop.io_stall_s,
            "longest_stall_s": watch.longest_s if watch is not None else None,
        },
    }


def _cycle_summary(out_dir: Path | None) -> Any:
    """The cycle's summary.json, written by the I/O process (None without one)."""
    if out_dir is None or not (out_dir / "summary.json").exists():
        return None
    try:
        return json.loads((out_dir / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _write_stats(path: Path, stats: dict[str, Any]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(stats, indent=2, default=str) + "\n", encoding="utf-8")
    except OSError as exc:
        print(f"gripd: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
