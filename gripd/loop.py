"""The control loop: absolute deadlines, sleep-then-spin, overrun counting, statistics.

One thread (the process's main thread) runs ``ControlLoop.run``.  Deadlines
are absolute (``next += period``); the thread sleeps until ``spin_s`` before
the deadline and busy-waits the rest.  A tick that wakes a whole period or
more late does not burst to catch up: the missed deadlines are skipped and
counted as overruns, and the tick index jumps with them so control time stays
aligned with the wall clock.  Per tick it measures the wake-up latency
(actual start minus deadline) and the compute time (start to outputs written)
into fixed-size histograms, so long runs cost no memory.

Drivers that poll their boards get ``driver.sync(tick)`` ``sync_lead_s``
before the deadline, so the answers are in when the tick reads.

On the stepped clock (``loop.clock: stepped``, test rigs only) there are no
deadlines: tick k sends SYNC(k), waits (``driver.wait_tick``, at most
``loop.step_timeout_s``) until the board emulator has answered it in full, then
runs; nothing is ever skipped, and the wall period is only a floor between tick
starts.  The run is then the same tick by tick on a fast host, a slow host and
under load (docs/architecture.md, "Timing").

In virtual time (``gripd simulate``) nothing waits: ticks run back to back.

The clock and the sleep are injected (``clock``, ``sleep``): the tests run every
branch of the timing on a fake clock.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gripd.config import LoopConfig
from gripd.drivers.base import Driver
from gripd.supervisor import Supervisor

_BIN_S = 1e-6
#: the stepped clock's wait for TICK_DONE looks at stop() this often (s)
STOP_POLL_S = 0.05
#: virtual time: at most this many ticks back to back between two looks at stop()
_VIRTUAL_RUN = 256


class LatencyHistogram:
    """Latencies in 1 µs bins up to ``max_s`` (larger ones in the last bin, max kept exactly)."""

    __slots__ = ("_bins", "_n", "count", "max_s", "total_s")

    def __init__(self, max_s: float = 0.1) -> None:
        self._n = int(max_s / _BIN_S) + 1
        self._bins = np.zeros(self._n, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0
        self.total_s = 0.0

    def add(self, value_s: float) -> None:
        i = int(value_s * 1e6)
        if i < 0:
            i = 0
        elif i >= self._n:
            i = self._n - 1
        self._bins[i] += 1
        self.count += 1
        self.total_s += value_s
        self.max_s = max(self.max_s, value_s)

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100) in seconds (upper edge of its bin); ~0.1 ms to compute."""
        if not self.count:
            return 0.0
        target = q / 100.0 * self.count
        i = int(np.searchsorted(np.cumsum(self._bins), target))
        if i >= self._n - 1:
            return self.max_s
        return min((i + 1) * _BIN_S, self.max_s)

    def count_above(self, threshold_s: float) -> int:
        i0 = int(threshold_s * 1e6)
        return int(self._bins[i0:].sum())

    def summary(self) -> dict[str, float]:
        return {
            "count": self.count,
            "p50_us": self.percentile(50) * 1e6,
            "p99_us": self.percentile(99) * 1e6,
            "p99_9_us": self.percentile(99.9) * 1e6,
            "max_us": self.max_s * 1e6,
            "mean_us": (self.total_s / self.count * 1e6) if self.count else 0.0,
        }


class WindowHistogram:
    """A coarse, resettable histogram (50 µs bins up to 10 ms) for figures shown live.

    Its percentile costs a few µs, cheap enough for the control thread once a second.
    """

    __slots__ = ("_bins", "count", "max_s")

    _BIN = 50e-6
    _N = 201

    def __init__(self) -> None:
        self._bins = [0] * self._N
        self.count = 0
        self.max_s = 0.0

    def add(self, value_s: float) -> None:
        i = int(value_s * 20000.0)
        self._bins[i if 0 <= i < 200 else (0 if i < 0 else 200)] += 1
        self.count += 1
        if value_s > self.max_s:
            self.max_s = value_s

    def percentile(self, q: float) -> float:
        target = q / 100.0 * self.count
        acc = 0
        for i, n in enumerate(self._bins):
            acc += n
            if acc >= target and n:
                return self.max_s if i == 200 else min((i + 1) * self._BIN, self.max_s)
        return self.max_s

    def reset(self) -> None:
        self._bins = [0] * self._N
        self.count = 0
        self.max_s = 0.0


@dataclass
class RealtimeReport:
    """What the real-time set-up achieved; every step is tried, none is fatal."""

    steps: list[tuple[str, bool, str]] = field(default_factory=list)

    def add(self, name: str, ok: bool, detail: str) -> None:
        self.steps.append((name, ok, detail))

    def as_dict(self) -> dict[str, Any]:
        return {name: {"ok": ok, "detail": detail} for name, ok, detail in self.steps}

    @property
    def fifo(self) -> bool:
        return any(name == "sched_fifo" and ok for name, ok, _ in self.steps)


_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def realtime_setup(cfg: LoopConfig) -> RealtimeReport:
    """SCHED_FIFO for the calling thread, CPU affinity, mlockall; each reported."""
    rep = RealtimeReport()
    if cfg.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            rep.add("sched_fifo", True, f"priority {cfg.priority}")
        except OSError as exc:
            rep.add("sched_fifo", False, f"refused: {exc.strerror} (running SCHED_OTHER)")
    else:
        rep.add("sched_fifo", False, "disabled by loop.priority = 0")
    if cfg.cpu is not None:
        try:
            os.sched_setaffinity(0, {cfg.cpu})
            rep.add("affinity", True, f"cpu {cfg.cpu}")
        except OSError as exc:
            rep.add("affinity", False, f"refused: {exc.strerror}")
    if cfg.mlock:
        _lock_memory(rep)
    return rep


def _lock_memory(rep: RealtimeReport, libc: Any = None) -> None:
    """mlockall with MCL_ONFAULT, the heap populated: what the process uses is locked, the
    reserves it never touched are not read in to be locked.

    Plain ``MCL_CURRENT`` populated every mapping, ~270 MB on the simulated rig: 128 MB of
    it the two OpenBLAS copies' buffers, ~50 MB their library text, none of which the loop
    touches, and the kernel then took ~45 ms to unlock and free it all at exit.  With
    ``MCL_ONFAULT`` the pages in memory are locked and the others as they are touched;
    the heap (see :func:`_populate_heap`) is then populated in full as before, so the
    loop does not fault in the interpreter's arenas page by page.  Kernels before 4.4
    refuse the flag (EINVAL): every mapping is then populated as before.
    """
    if libc is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        except OSError as exc:
            rep.add("mlockall", False, f"unavailable: {exc}")
            return
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        mb = _populate_heap(libc) / 2**20
        rep.add("mlockall", True, f"pages in memory and touched later; heap ({mb:.0f} MB) in full")
        return
    err = ctypes.get_errno()
    if err == errno.EINVAL and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        rep.add("mlockall", True, "current and future pages locked (MCL_ONFAULT refused)")
        return
    rep.add("mlockall", False, f"refused: {os.strerror(ctypes.get_errno())}")


#: anonymous mappings up to this size are the heap (the interpreter's 1 MiB arenas,
#: merged when adjacent, and malloc's larger blocks); larger ones are reserves that
#: libraries map and may never use (OpenBLAS: 64 MB and 2 x 32 MB)
_HEAP_MAPPING_MAX = 8 * 2**20


def _populate_heap(libc: Any) -> int:
    """``mlock`` (which reads in, unlike MCL_ONFAULT) the heap, the stack and anonymous
    writable mappings up to ``_HEAP_MAPPING_MAX``; returns the bytes so locked."""
    libc.mlock.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
    total = 0
    with open("/proc/self/maps", encoding="ascii") as maps:
        for line in maps:
            fields = line.split()
            name = fields[5] if len(fields) > 5 else ""
            if not fields[1].startswith("rw") or name not in ("", "[heap]", "[stack]"):
                continue
            start, end = (int(x, 16) for x in fields[0].split("-"))
            if (name or end - start <= _HEAP_MAPPING_MAX) and libc.mlock(start, end - start) == 0:
                total += end - start
    return total


def _thread_faults() -> tuple[int, int]:
    """The calling thread's (minor, major) page faults so far."""
    use = resource.getrusage(resource.RUSAGE_THREAD)
    return use.ru_minflt, use.ru_majflt


#: the most ticks skipped without a rehearsal after late ones (~2 s at 2 ms)
MAX_REHEARSAL_BACKOFF = 1024


class ControlLoop:
    """Runs ``supervisor.tick`` every period until ``stop()`` or a tick limit."""

    def __init__(
        self,
        supervisor: Supervisor,
        cfg: LoopConfig,
        wall_period_s: float,
        *,
        virtual: bool = False,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        rehearse: Callable[[], object] | None = None,
    ) -> None:
        self.sup = supervisor
        self.period_s = wall_period_s
        self.spin_s = min(cfg.spin_s, wall_period_s / 2)
        self.gc_freeze = cfg.gc_freeze
        self.virtual = virtual
        self.stepped = cfg.clock == "stepped" and not virtual
        self.step_timeout_s = cfg.step_timeout_s
        self.clock = clock
        self.sleep = sleep
        #: stepped clock: ticks that ran without the rig's TICK_DONE (waited step_timeout_s)
        self.step_timeouts = 0
        self.sync_lead_s = min(supervisor.driver.sync_lead_s, wall_period_s * 0.8)
        self.wake = LatencyHistogram()
        self.compute = LatencyHistogram()
        #: wake-up latency since the last ``window.reset()`` (live STATUS figures)
        self.window = WindowHistogram()
        self.overruns = 0
        self.ticks_run = 0
        #: wall time spent ticking in the last run (excludes the GC set-up), the process's
        #: CPU time in it (all its threads) and the control thread's
        self.run_wall_s = 0.0
        self.run_cpu_s = 0.0
        self.run_thread_cpu_s = 0.0
        #: page faults of the control thread in the last run (minor: a page not yet
        #: mapped, major: one read from disk); a locked working set takes none
        self.run_thread_faults = (0, 0)
        self._stop = False
        #: why the loop was asked to stop ("signal", "io_died", ...), None if it was not
        self.stop_reason: str | None = None
        #: (every_n_ticks, callback) run on the control thread; callbacks must not block
        self.hooks: list[tuple[int, Callable[[int], object]]] = []
        #: wall clock: called in the spin before each deadline when at least half of the
        #: spin is left and no late one is being backed off from (gripd.rehearsal)
        self.rehearse = rehearse
        #: rehearsals run, skipped (less than half the spin left, or backing off after a
        #: late one), ended after the deadline
        self.rehearsals = 0
        self.rehearsals_skipped = 0
        self.rehearsals_late = 0
        #: after a late rehearsal the next ``_backoff`` ticks have none; it doubles with
        #: each late one in a row (a host too slow for them: one late tick in 2 s at most)
        self._backoff = 0
        self._skip_left = 0
        #: why the rehearsals ended (an exception inside one), None while they run
        self.rehearsal_error: str | None = None

    def stop(self, reason: str = "signal") -> None:
        """Ask the loop to end after the current tick (safe from a signal handler)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop = True

    @property
    def stopping(self) -> bool:
        return self._stop

    def every(self, ticks: int, fn: Callable[[int], object]) -> None:
        self.hooks.append((max(1, ticks), fn))

    def stats(self) -> dict[str, Any]:
        """Figures of the last run; on the stepped clock ``wake_latency`` is the wait for
        the rig's TICK_DONE (SYNC sent to the tick's start)."""
        return {
            "clock": "stepped" if self.stepped else ("virtual" if self.virtual else "wall"),
            "ticks": self.ticks_run,
            "overruns": self.overruns,
            "step_timeouts": self.step_timeouts,
            "period_s": self.period_s,
            "run_wall_s": self.run_wall_s,
            "run_cpu_s": self.run_cpu_s,
            "run_thread_cpu_s": self.run_thread_cpu_s,
            "run_thread_minor_faults": self.run_thread_faults[0],
            "run_thread_major_faults": self.run_thread_faults[1],
            "wake_latency": self.wake.summary(),
            "compute": self.compute.summary(),
            "late_by_a_period": self.wake.count_above(self.period_s),
            "rehearsal": {
                "on": self.rehearse is not None or self.rehearsal_error is not None,
                "ran": self.rehearsals,
                "skipped": self.rehearsals_skipped,
                "late": self.rehearsals_late,
                "error": self.rehearsal_error,
            },
        }

    def run(
        self,
        max_ticks: int | None = None,
        until: Callable[[Supervisor], bool] | None = None,
        start_tick: int = 0,
    ) -> None:
        """Tick until stopped, ``max_ticks`` ticks have run, or ``until(supervisor)`` is true.

        ``start_tick`` (virtual time only) may be negative: ticks before 0 run at t < 0.
        """
        if self.gc_freeze:
            if not self.virtual:
                # the real-time loop starts from a settled heap; in virtual time there is
                # no deadline for a collection to delay, and one costs ~15 ms (the largest
                # share of a batch trial's set-up and metrics)
                gc.collect()
            gc.freeze()
            gc.disable()
        t0 = self.clock()
        cpu0 = time.process_time()
        thread0 = time.thread_time()
        faults0 = _thread_faults()
        try:
            if self.virtual:
                self._run_virtual(max_ticks, until, start_tick)
            elif self.stepped:
                self._run_stepped(max_ticks, until)
            else:
                self._run_realtime(max_ticks, until)
        finally:
            self.run_wall_s = self.clock() - t0
            self.run_cpu_s = time.process_time() - cpu0
            self.run_thread_cpu_s = time.thread_time() - thread0
            faults = _thread_faults()
            self.run_thread_faults = (faults[0] - faults0[0], faults[1] - faults0[1])
            if self.gc_freeze:
                gc.enable()
                gc.unfreeze()

    def _run_virtual(
        self, max_ticks: int | None, until: Callable[[Supervisor], bool] | None, start_tick: int
    ) -> None:
        sup = self.sup
        hooks = self.hooks
        ran = 0
        while not self._stop and (max_ticks is None or ran < max_ticks):
            # in runs of ticks inside the (compiled) supervisor, up to the next hook's
            # tick and at most _VIRTUAL_RUN (a stop is seen within it); one at a time
            # while ``until`` is tested after each
            n = 1 if until is not None else _VIRTUAL_RUN
            if max_ticks is not None and max_ticks - ran < n:
                n = max_ticks - ran
            for every, _ in hooks:
                due = every - ran % every
                if due < n:
                    n = due
            try:
                sup.run_ticks(start_tick + ran, n)
            except BaseException:
                self.ticks_run = sup.tick_index - start_tick  # those before the one that raised
                raise
            ran += n
            self.ticks_run = ran
            for every, fn in hooks:
                if ran % every == 0:
                    fn(ran)
            if until is not None and until(sup):
                break

    def _run_realtime(
        self, max_ticks: int | None, until: Callable[[Supervisor], bool] | None
    ) -> None:
        sup = self.sup
        driver = sup.driver
        period = self.period_s
        spin = self.spin_s
        lead = self.sync_lead_s
        clock = self.clock
        sleep = self.sleep
        wake_add = self.wake.add
        window_add = self.window.add
        compute_add = self.compute.add
        hooks = self.hooks
        half_spin = spin / 2
        tick = 0
        ran = 0
        deadline = clock() + period
        while not self._stop and (max_ticks is None or ran < max_ticks):
            if lead > 0.0:
                _wait_until(deadline - lead, spin, clock, sleep)
                driver.sync(tick)
            if self.rehearse is not None:
                _wait_until(deadline - spin, 0.0, clock, sleep)
                if self._skip_left == 0 and deadline - clock() >= half_spin:
                    self._rehearse(deadline)
                else:
                    self.rehearsals_skipped += 1
                    if self._skip_left:
                        self._skip_left -= 1
            _wait_until(deadline, spin, clock, sleep)
            now = clock()
            late = now - deadline
            overrun = False
            if late >= period:
                # skip the missed deadlines instead of bursting through them
                missed = int(late / period)
                self.overruns += missed
                tick += missed
                deadline += missed * period
                overrun = True
                driver.skipped(missed)
            sup.tick(tick, late, now, clock, overrun)
            compute_add(clock() - now)
            wake_add(late)
            window_add(late)
            ran += 1
            self.ticks_run = ran
            for every, fn in hooks:
                if ran % every == 0:
                    fn(tick)
            if until is not None and until(sup):
                break
            tick += 1
            deadline += period

    def _rehearse(self, deadline: float) -> None:
        rehearse = self.rehearse
        assert rehearse is not None
        try:
            rehearse()
        except Exception as exc:  # the twin's, never the rig's: the loop goes on without it
            self.rehearse = None
            self.rehearsal_error = f"{type(exc).__name__}: {exc}"
            self.sup.emit("info", "rehearsal_ended", self.rehearsal_error)
            return
        self.rehearsals += 1
        if self.clock() > deadline:
            self.rehearsals_late += 1
            self._backoff = min(2 * self._backoff or 1, MAX_REHEARSAL_BACKOFF)
            self._skip_left = self._backoff
        else:
            self._backoff = 0

    def _run_stepped(
        self, max_ticks: int | None, until: Callable[[Supervisor], bool] | None
    ) -> None:
        sup = self.sup
        driver = sup.driver
        floor = self.period_s
        clock = self.clock
        sleep = self.sleep
        wake_add = self.wake.add
        window_add = self.window.add
        compute_add = self.compute.add
        hooks = self.hooks
        tick = 0
        ran = 0
        next_start = clock()
        while not self._stop and (max_ticks is None or ran < max_ticks):
            ahead = next_start - clock()
            if ahead > 0.0:
                sleep(ahead)  # the floor: a pace, not a schedule (nothing is caught up)
            start = clock()
            next_start = start + floor
            driver.sync(tick)
            answered = self._await_tick(driver, tick, start + self.step_timeout_s)
            now = clock()
            waited = now - start
            timed_out = not answered and not self._stop
            if timed_out:
                self.step_timeouts += 1
            # a tick that ran without the rig's answer is flagged like a skipped deadline
            sup.tick(tick, waited, now, clock, timed_out)
            compute_add(clock() - now)
            wake_add(waited)
            window_add(waited)
            ran += 1
            self.ticks_run = ran
            for every, fn in hooks:
                if ran % every == 0:
                    fn(tick)
            if until is not None and until(sup):
                break
            tick += 1
        if not self._stop:
            # the tick that follows, Supervisor.shutdown's, reads a whole answer too (a stop
            # is a wall-clock moment anyway): SYNC it and wait as for any other
            following = sup.tick_index + 1
            driver.sync(following)
            self._await_tick(driver, following, clock() + self.step_timeout_s)

    def _await_tick(self, driver: Driver, tick: int, give_up: float) -> bool:
        """Wait for the rig's answer to ``tick`` until ``give_up`` (or stop())."""
        clock = self.clock
        while True:
            left = give_up - clock()
            if driver.wait_tick(tick, min(STOP_POLL_S, left if left > 0.0 else 0.0)):
                return True
            if self._stop or clock() >= give_up:
                return False


def _wait_until(
    deadline: float, spin: float, clock: Callable[[], float], sleep: Callable[[float], None]
) -> None:
    remaining = deadline - clock() - spin
    if remaining > 0.0:
        sleep(remaining)
    while clock() < deadline:
        pass
