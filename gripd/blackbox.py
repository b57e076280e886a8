"""The black box: the seconds around each fault, in an MCAP file of their own.

In the I/O process (never the control thread), whether or not the recording is on.
The last ``recording.blackbox_s`` of tick rows are kept in a preallocated ring, the
recent events beside them.  A fault raised (a ``fault`` event whose ``data.what`` is
``raised``) opens an *episode*: ticks ``fault - blackbox_s`` .. ``fault +
blackbox_after_s`` (as far as the run has them), written once the last of them has
arrived to ``blackbox-<UTC time of the fault>-<code>.mcap`` by the recording's own
writer and channels (:class:`gripd.recording.RecordingWriter`), so ``read_recording``
and ``gripd plot`` read it like any recording.

One file per episode, not per fault: a fault raised while an episode's window is still
open (before its last tick) joins it: its event names the same file and its code is
listed in the file's ``blackbox`` metadata; the window is not stretched, so a storm of
faults cannot grow a file beyond ``blackbox_s + blackbox_after_s``.  The next fault
after the window opens the next episode.  A fault that repeats (the same code while
active) is no new episode.

The fault event names its file (``data.blackbox``, an absolute path) before the file
exists: the I/O side adds it as the event passes, so the event stream, the recording
and the ``faults`` replica's record all carry it.  Writing happens on one background
thread (the pump never waits for the disk); each outcome is reported by
:meth:`BlackBox.outcomes` for the worker to announce: ``blackbox_written`` with the
file's tick range, or ``blackbox_failed`` (a full disk, an unwritable folder; the
partial file is removed).  Beyond ``blackbox_keep_files`` the oldest black-box files of
the folder are deleted, oldest by the time in their names (not their mtimes: a coarse
file-system clock makes them equal, a copied folder makes them anything).
"""

from __future__ import annotations

import collections
import io
import os
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gripd.errors import OutputError
from gripd.files import write_whole
from gripd.ring import TICK_DTYPE

#: the event the I/O side emits once a black box is on disk / could not be written
WRITTEN = "blackbox_written"
FAILED = "blackbox_failed"
#: ring room beyond the window: rows the pump may have read past a fault before its
#: event is seen (the I/O worker drains the events before it hands over a batch, so
#: only the events sent while it read the batch); a longer lag costs the file its
#: earliest seconds
_SLACK_S = 1.0
#: rows given to the file's writer at a time, the GIL released between (bench:
#: tests/bench/blackbox.py, a thread of the same process waits at most a slice)
_SLICE = 64
_PREFIX = "blackbox-"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")
#: a black-box file's name (:func:`file_name`), its UTC time the first group
_NAME = re.compile(re.escape(_PREFIX) + r"(\d{8}T\d{6}\.\d{3}Z)-[A-Za-z0-9_.-]+\.mcap")


def file_name(code: str, unix_ns: int) -> str:
    """``blackbox-<UTC time, ms>-<code>.mcap``: sorts by time, says what it was."""
    sec, ns = divmod(unix_ns, 1_000_000_000)
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(sec)) + f".{ns // 1_000_000:03d}Z"
    return f"{_PREFIX}{stamp}-{_SAFE.sub('_', code)}.mcap"


@dataclass
class Episode:
    """One black-box file being gathered."""

    path: Path
    fault_tick: int
    first_tick: int
    end_tick: int
    #: (code, tick) of every fault raised in the window, the first one first
    faults: list[tuple[str, int]] = field(default_factory=list)
    chunks: list[np.ndarray] = field(default_factory=list)
    last_tick: int = -1
    #: the ticks up to end_tick have all arrived (not cut short by the exit)
    complete: bool = False

    def take(self, rows: np.ndarray) -> None:
        ticks = rows["tick"]
        sel = rows[(ticks > self.last_tick) & (ticks >= self.first_tick) & (ticks <= self.end_tick)]
        if len(sel):
            self.chunks.append(sel.copy())
            self.last_tick = int(sel["tick"][-1])


@dataclass(frozen=True)
class Outcome:
    """What became of one episode: ``name`` is WRITTEN or FAILED; ``detail`` the event's."""

    name: str
    path: Path
    detail: str


class BlackBox:
    """The last seconds of ticks and events, and the episodes being gathered and written."""

    def __init__(
        self,
        folder: Path,
        *,
        before_s: float,
        after_s: float,
        period_s: float,
        start_ns: int,
        config: dict[str, Any] | None = None,
        gains: dict[str, Any] | None = None,
        keep_files: int = 100,
    ) -> None:
        self.folder = folder.absolute()
        self.before_s, self.after_s = before_s, after_s
        self.period_s = period_s
        self.start_ns = start_ns
        self._config, self._gains = config, gains
        self.keep_files = keep_files
        self._before = round(before_s / period_s)
        self._after = round(after_s / period_s)
        self._cap = self._before + self._after + 1 + round(_SLACK_S / period_s)
        self._ring = np.zeros(self._cap, dtype=TICK_DTYPE)
        self._head = 0  # next slot to write
        self._count = 0  # rows held (<= cap)
        self._latest = -1  # the newest tick seen
        self._events: collections.deque[tuple[int, dict[str, Any]]] = collections.deque()
        self._open: list[Episode] = []
        self._outcomes: queue.SimpleQueue[Outcome] = queue.SimpleQueue()
        self._jobs: queue.SimpleQueue[tuple[Episode, list[dict[str, Any]]] | None] = (
            queue.SimpleQueue()
        )
        self._pending = 0
        #: let the GIL go between a file's slices (off once closing: no pump to wait)
        self._yield = True
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self.written: list[Path] = []

    # ------------------------------------------------------------------ the pump's side

    def add_rows(self, rows: np.ndarray) -> None:
        """A batch of tick rows, in tick order, as the pump reads them from the ring."""
        n = len(rows)
        if not n:
            return
        for ep in self._open:
            ep.take(rows)
        if n >= self._cap:
            self._ring[:] = rows[-self._cap :]
            self._head, self._count = 0, self._cap
        else:
            k = min(n, self._cap - self._head)
            self._ring[self._head : self._head + k] = rows[:k]
            self._ring[: n - k] = rows[k:]
            self._head = (self._head + n) % self._cap
            self._count = min(self._cap, self._count + n)
        self._latest = int(rows["tick"][-1])

    def on_event(self, ev: dict[str, Any]) -> None:
        """Every event, as it passes; a fault raised opens an episode (or joins the open
        one) and gets ``data.blackbox``, the file's path."""
        tick = round(float(ev.get("t_s", 0.0)) / self.period_s)
        self._events.append((tick, ev))
        horizon = min([self._latest - self._cap, *(e.first_tick for e in self._open)])
        while self._events and self._events[0][0] < horizon:
            self._events.popleft()
        data = ev.get("data")
        if ev.get("kind") != "fault" or not isinstance(data, dict) or data.get("what") != "raised":
            return
        code = str(ev.get("name"))
        ep = next((e for e in self._open if e.end_tick >= tick), None)
        if ep is None:
            ep = self._open_episode(code, tick)
        ep.faults.append((code, tick))
        data["blackbox"] = str(ep.path)

    def poll(self) -> None:
        """Hand the episodes whose last tick has arrived to the writer (the pump calls it
        after draining the events: a tick's events come before its row)."""
        done = [e for e in self._open if self._latest >= e.end_tick]
        for ep in done:
            self._open.remove(ep)
            ep.complete = True
            self._submit(ep)

    def check_folder(self) -> list[Outcome]:
        """At start: a folder that cannot hold black boxes is told at once (each fault
        still tries again)."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            if not os.access(self.folder, os.W_OK | os.X_OK):
                raise PermissionError(13, "not writable")
        except OSError as exc:
            why = f"{exc.strerror or exc}: black boxes cannot be written to {self.folder}"
            return [Outcome(FAILED, self.folder, why)]
        return []

    def outcomes(self) -> list[Outcome]:
        """The episodes written or failed since the last call."""
        out = []
        while True:
            try:
                out.append(self._outcomes.get_nowait())
            except queue.Empty:
                return out

    def close(self, timeout_s: float) -> bool:
        """Write the open episodes with the ticks they have; True when all were written
        (or failed) within ``timeout_s``."""
        self._yield = False  # the pump has stopped: each yield would only slow the exit
        for ep in self._open:
            self._submit(ep)
        self._open = []
        if self._thread is None:
            return True
        self._jobs.put(None)
        self._thread = None  # it ends after the jobs queued; a later one starts anew
        with self._cond:
            return self._cond.wait_for(lambda: self._pending == 0, timeout_s)

    # ------------------------------------------------------------------ episodes

    def _open_episode(self, code: str, tick: int) -> Episode:
        name = file_name(code, self.start_ns + round(tick * self.period_s * 1e9))
        path = self.folder / name
        if path.exists() or any(e.path == path for e in self._open):
            path = path.with_name(f"{path.stem}-{tick}.mcap")
        ep = Episode(path, tick, tick - self._before, tick + self._after)
        ep.take(self._held())
        self._open.append(ep)
        return ep

    def _held(self) -> np.ndarray:
        if self._count < self._cap:
            return self._ring[: self._count]
        return np.concatenate((self._ring[self._head :], self._ring[: self._head]))

    def _submit(self, ep: Episode) -> None:
        events = [ev for t, ev in self._events if ep.first_tick <= t <= ep.end_tick]
        with self._cond:
            self._pending += 1
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="gripd-blackbox", daemon=True)
            self._thread.start()
        self._jobs.put((ep, events))

    # ------------------------------------------------------------------ the writer thread

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            ep, events = job
            try:
                self._outcomes.put(self._write(ep, events))
            finally:
                with self._cond:
                    self._pending -= 1
                    self._cond.notify_all()

    def _write(self, ep: Episode, events: list[dict[str, Any]]) -> Outcome:
        rows = np.concatenate(ep.chunks) if ep.chunks else np.zeros(0, dtype=TICK_DTYPE)
        first = int(rows["tick"][0]) if len(rows) else None
        last = int(rows["tick"][-1]) if len(rows) else None
        info: dict[str, Any] = {
            "file": str(ep.path),
            "code": ep.faults[0][0],
            "fault_tick": ep.fault_tick,
            "fault_t_s": ep.fault_tick * self.period_s,
            "faults": [{"code": c, "tick": t} for c, t in ep.faults],
            "first_tick": first,
            "last_tick": last,
            "ticks": len(rows),
            "before_s": self.before_s,
            "after_s": self.after_s,
            "complete": ep.complete,
        }
        what = f"fault {ep.faults[0][0]} at tick {ep.fault_tick}"
        try:
            ep.path.parent.mkdir(parents=True, exist_ok=True)
            write_whole(ep.path, self._encode(ep.path, rows, events, info), sync=True)
        except (OSError, OutputError) as exc:
            why = getattr(exc, "strerror", None) or str(exc)
            return Outcome(FAILED, ep.path, f"{why}: black box of {what} not written ({ep.path})")
        self.written.append(ep.path)
        self._retain()
        span = "" if first is None else f", ticks {first}..{last}"
        return Outcome(WRITTEN, ep.path, f"{ep.path} ({what}{span})")

    def _encode(
        self, path: Path, rows: np.ndarray, events: list[dict[str, Any]], info: dict[str, Any]
    ) -> bytes:
        """The file, in memory: the disk sees one plain write (a full disk is one clear
        error, not a writer failing on every message)."""
        from gripd.recording import RecordingWriter

        buf = io.BytesIO()
        w = RecordingWriter(
            path,
            start_ns=self.start_ns,
            period_s=self.period_s,
            config=self._config,
            gains=self._gains,
            into=buf,
        )
        try:
            w.add_metadata("blackbox", info)
            ticks = rows["tick"]
            i = 0

            def put(upto: int) -> None:
                # a slice at a time, the GIL let go between: the pump and the API's
                # replies, on this process's other threads, wait a slice, not the file
                nonlocal i
                while i < upto:
                    w.add_rows(rows[i : min(upto, i + _SLICE)])
                    i = min(upto, i + _SLICE)
                    if self._yield:
                        time.sleep(0)

            # in tick order: a tick's events before its row, as in the recording
            for ev in sorted(events, key=lambda e: float(e.get("t_s", 0.0))):
                put(max(i, int(np.searchsorted(ticks, round(float(ev["t_s"]) / self.period_s)))))
                w.add_event_record(ev)
            put(len(rows))
        finally:
            w.close()
        return buf.getvalue()

    def _retain(self) -> None:
        """Delete the folder's oldest black boxes beyond ``keep_files``, by the time in
        their names; a file not named like one is not ours and stays."""
        try:
            files = sorted(
                (m.group(1), q.name, q)
                for q in self.folder.iterdir()
                for m in (_NAME.fullmatch(q.name),)
                if m is not None
            )
        except OSError:
            return
        for _, _, q in files[: max(0, len(files) - self.keep_files)]:
            _remove(q)


def _remove(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
