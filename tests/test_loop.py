"""The control loop's timing, on an injected clock: every branch, exactly.

The loop takes its clock and its sleep from the caller.  Here the clock is fake
(:class:`~tests.wire_helpers.FakeClock`), and the sleep advances it, plus an
oversleep the test plans for one chosen wait: a host that stalls exactly when
and as long as the test says.  The board emulator (lock-step, on a python-can
virtual bus) is served inside that sleep, so every SYNC is answered before the
deadline the loop waits for, unless the test says otherwise.  What is checked:
skipped deadlines (how many, the tick index, the OVERRUN flag), the age of a
sample taken before them, how staleness is counted across a stall, the stepped
clock's floor and its bound on the wait for TICK_DONE.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from gripd.config import Config
from gripd.drivers.base import Command, Driver, Measurement
from gripd.drivers.sim import SimDriver
from gripd.drivers.socketcan import SocketCanDriver
from gripd.loop import ControlLoop
from gripd.rehearsal import CHECK_EVERY, Rehearsal, rehearsal_for
from gripd.ring import Flags
from gripd.sim.emulator import CanLink, Emulator
from gripd.simulate import start_cycle, supervise
from gripd.supervisor import Mode, Supervisor
from tests.wire_helpers import PAPER_YAML, FakeClock, can_overrides, load_cfg, unique_channel

PERIOD_S = 0.002
_OVERRUN = int(Flags.OVERRUN)
_FAULT = int(Flags.FAULT)
_ARM_FRESH = int(Flags.ARM_FRESH)


@dataclass
class Host:
    """The fake time of one run: ``sleep`` advances the clock (plus the planned oversleeps,
    keyed by the number of the sleep call) and then lets ``serve`` run (the emulator)."""

    clock: FakeClock = field(default_factory=lambda: FakeClock(10.0, read_step_s=1e-7))
    oversleep_s: dict[int, float] = field(default_factory=dict)
    serve: Any = None
    calls: int = 0
    slept_s: list[float] = field(default_factory=list)

    def sleep(self, dt_s: float) -> None:
        self.calls += 1
        self.slept_s.append(dt_s)
        self.clock.advance(dt_s + self.oversleep_s.get(self.calls, 0.0))
        if self.serve is not None:
            self.serve()


def rows_of(sup: Supervisor) -> np.ndarray:
    assert sup.ring is not None
    rows, _, _ = sup.ring.read_since(0)
    return rows


@contextmanager
def on_the_bus(*overrides: str) -> Iterator[tuple[Config, SocketCanDriver, Emulator]]:
    """The CAN driver and the emulator (lock-step, not in a thread) on a virtual channel."""
    channel = unique_channel()
    cfg = load_cfg(*can_overrides(channel), "loop.spin_s=0", *overrides, base=PAPER_YAML)
    link = CanLink.open("virtual", channel)
    emu = Emulator(cfg, link, mode="lockstep")
    driver = SocketCanDriver(cfg)
    try:
        yield cfg, driver, emu
    finally:
        driver.close()
        link.close()


def run_loop(cfg: Config, driver: Driver, host: Host, ticks: int) -> tuple[ControlLoop, Supervisor]:
    sup, _ring, _events = supervise(cfg, driver, ticks + 64)
    loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep)
    driver.open()
    loop.run(max_ticks=ticks)
    return loop, sup


# --------------------------------------------------------------------------- wall clock


def test_on_time_ticks_are_one_period_apart_and_never_late() -> None:
    with on_the_bus() as (cfg, driver, emu):
        host = Host(serve=emu.serve_once)
        loop, sup = run_loop(cfg, driver, host, 40)
    rows = rows_of(sup)
    assert list(rows["tick"]) == list(range(40))
    assert loop.overruns == 0 and not np.any(rows["flags"] & _OVERRUN)
    assert np.all(rows["wake_latency_s"] < 1e-5)  # the fake clock's reading steps only
    # sleep until SYNC (lead 0.6 ms before the deadline), then until the deadline
    assert host.slept_s[2] == pytest.approx(PERIOD_S - 0.0006, abs=1e-5)
    assert host.slept_s[3] == pytest.approx(0.0006, abs=1e-5)
    assert sup.mode is Mode.INACTIVE and driver.health()["missed"] == {"arm": 0, "finger": 0}


@pytest.mark.parametrize(("stall_periods", "skipped"), [(0.9, 0), (1.0, 1), (3.5, 3), (6.2, 6)])
def test_a_stall_after_the_sync_skips_whole_periods_and_ages_the_sample(
    stall_periods: float, skipped: int
) -> None:
    """The thread oversleeps after tick 20's SYNC went out: the loop skips the deadlines
    it missed (no burst), the tick index jumps with them, the row says OVERRUN, and the
    sample (taken at tick 20) is used as that many ticks old."""
    with on_the_bus() as (cfg, driver, emu):
        # sleep calls: 2 per tick (to the SYNC, to the deadline); tick 20's second is 42
        host = Host(serve=emu.serve_once, oversleep_s={42: stall_periods * PERIOD_S})
        ages: list[int] = []
        read = driver.read

        def read_and_note() -> Measurement:
            m = read()
            ages.append(m.age_ticks)
            return m

        driver.read = read_and_note  # type: ignore[method-assign]
        loop, sup = run_loop(cfg, driver, host, 30)
    rows = rows_of(sup)
    ticks = list(rows["tick"])
    assert ticks == [*range(20), *range(20 + skipped, 30 + skipped)]
    assert loop.overruns == skipped
    assert [bool(f & _OVERRUN) for f in rows["flags"][19:22]] == [False, skipped > 0, False]
    assert rows["wake_latency_s"][20] == pytest.approx(stall_periods * PERIOD_S, abs=1e-4)
    assert ages[20] == skipped and ages[19] == ages[21] == 0
    # the reading of tick 20 was fresh (its SYNC had been answered) and the next too
    assert np.all(rows["flags"] & _ARM_FRESH)
    # the plant went on through the skipped periods (lock-step: SYNC 21 + n advanced n + 1)
    assert emu.rig.ticks == 29 + skipped and emu.sync_gaps == (1 if skipped else 0)


def test_a_stall_before_the_sync_skips_deadlines_and_the_answer_comes_a_tick_late() -> None:
    """The thread oversleeps before tick 20's SYNC: the SYNC goes out when the deadline has
    passed already, so the tick (run as tick 22) reads before the boards could answer; the
    answer arrives during the next tick, with its old counter: late, not fresh."""
    with on_the_bus() as (cfg, driver, emu):
        host = Host(serve=emu.serve_once, oversleep_s={41: 2.5 * PERIOD_S})
        loop, sup = run_loop(cfg, driver, host, 30)
    rows = rows_of(sup)
    # late by 2.5 periods less the SYNC lead: 2 deadlines skipped
    assert loop.overruns == 2 and list(rows["tick"][19:23]) == [19, 22, 23, 24]
    assert rows["flags"][20] & _OVERRUN and not rows["flags"][20] & _ARM_FRESH
    assert rows["flags"][21] & _ARM_FRESH and not rows["flags"][21] & _OVERRUN
    assert driver.health()["rx"]["late"] == 2  # ENCODER(20), STRAIN(20) during tick 23


def test_staleness_counts_the_ticks_that_ran_not_the_deadlines_skipped() -> None:
    """Two lost answers around a 5-deadline stall: 2 stale ticks (safety.stale_ticks 3:
    no fault).  A skipped deadline sent no SYNC, so no reading was lost on it."""
    burst = ("emulator.faults.drop_burst_at_s=0.04", "emulator.faults.drop_burst_ticks=2")
    with on_the_bus(*burst) as (cfg, driver, emu):
        host = Host(serve=emu.serve_once, oversleep_s={42: 5.5 * PERIOD_S})
        loop, sup = run_loop(cfg, driver, host, 40)
    rows = rows_of(sup)
    fresh = (rows["flags"] & _ARM_FRESH) != 0
    assert loop.overruns == 5 and list(rows["tick"][19:23]) == [19, 25, 26, 27]
    assert list(fresh[19:23]) == [True, False, False, True]  # SYNC 20 and 26 unanswered
    assert sup.mode is Mode.INACTIVE and not sup.faults.active
    assert sup.safety.arm_stale == 0


def test_three_lost_answers_in_a_row_fault_on_the_third_with_or_without_a_stall() -> None:
    burst = ("emulator.faults.drop_burst_at_s=0.04", "emulator.faults.drop_burst_ticks=3")
    for oversleep in ({}, {44: 4.5 * PERIOD_S}):
        with on_the_bus(*burst) as (cfg, driver, emu):
            host = Host(serve=emu.serve_once, oversleep_s=oversleep)
            _loop, sup = run_loop(cfg, driver, host, 30)
        rows = rows_of(sup)
        f = int(np.argmax((rows["flags"] & _FAULT) != 0))
        assert f == 22, (oversleep, rows["tick"][18:24], rows["flags"][18:24])
        assert sup.faults.active == ["arm_stale"]


# --------------------------------------------------------------------------- rehearsal


def cycle_on_sim(host: Host, ticks: int, rehearse: Any) -> tuple[ControlLoop, Supervisor]:
    """The paper's cycle on the sim driver, on the wall clock of ``host``."""
    cfg = load_cfg()
    sup, _ring, _events = supervise(cfg, SimDriver(cfg), ticks + 64)
    loop = ControlLoop(
        sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep, rehearse=rehearse
    )
    started = [False]

    def cycle(_tick: int) -> None:  # as the daemon's --cycle: once the sensors are verified
        if not started[0] and sup.mode is Mode.INACTIVE:
            started[0] = True
            start_cycle(sup)

    loop.every(1, cycle)
    sup.driver.open()
    loop.run(max_ticks=ticks)
    return loop, sup


#: the rows' fields the loop's own timing writes (the rest is what the rig did)
_TIMING = ("wake_latency_s", "compute_s")


def test_the_rehearsal_runs_in_the_spin_of_every_tick_and_changes_nothing_the_rig_does() -> None:
    cfg = load_cfg()
    twin = Rehearsal(cfg)
    primed = twin.tick_index  # ticked before the loop: its sensors verified, a grasp begun
    assert twin.sup.active and twin.sup.sequence is not None and twin.restarts == 1
    host = Host()
    called_at: list[float] = []

    def rehearse() -> None:
        called_at.append(host.clock.t_s)
        twin()

    ticks = 1500  # 3 s: the rig verifies its sensors, activates and starts its grasp
    loop, sup = cycle_on_sim(host, ticks, rehearse)
    _loop, plain = cycle_on_sim(Host(), ticks, None)
    rows, plain_rows = rows_of(sup), rows_of(plain)
    for name in rows.dtype.names or ():
        if name not in _TIMING:
            assert np.array_equal(rows[name], plain_rows[name]), name
    assert sup.sequence is not None and plain.sequence is not None
    assert sup.sequence.step is plain.sequence.step and not sup.sequence.finished
    stats = loop.stats()["rehearsal"]
    assert stats == {"on": True, "ran": ticks, "skipped": 0, "late": 0, "error": None}
    # one rehearsal a period, each at the start of the spin (spin_s before the deadline)
    gaps = np.diff(called_at)
    assert np.allclose(gaps, PERIOD_S, atol=1e-5), (gaps.min(), gaps.max())
    spin = cfg.loop.spin_s
    first_deadline = 10.0 + PERIOD_S  # Host's clock starts at 10 s
    assert called_at[0] == pytest.approx(first_deadline - spin, abs=1e-5)
    # the twin is a rig of its own, running the cycle: never the real one's objects
    assert twin.tick_index == primed + ticks and twin.sup.active
    assert twin.sup.sequence is not None and not twin.sup.sequence.finished
    assert twin.sup.driver is not sup.driver and twin.sup.ring is not sup.ring


def test_a_rehearsal_is_skipped_when_less_than_half_the_spin_is_left() -> None:
    """Sleep call 6 (tick 5's, one per tick) wakes 160 µs late: 40 µs before the deadline,
    less than half the 200 µs spin; tick 5 runs without its rehearsal, and on time."""
    host = Host(oversleep_s={6: 160e-6})
    calls = [0]
    loop, sup = cycle_on_sim(host, 20, lambda: calls.__setitem__(0, calls[0] + 1))
    r = loop.stats()["rehearsal"]
    assert r == {"on": True, "ran": 19, "skipped": 1, "late": 0, "error": None}
    assert calls[0] == 19 and loop.overruns == 0
    assert list(rows_of(sup)["tick"]) == list(range(20))
    assert np.all(rows_of(sup)["wake_latency_s"] < 1e-5)


def test_late_rehearsals_back_off_and_an_on_time_one_ends_the_back_off() -> None:
    """Each rehearsal takes 300 µs of a 200 µs spin (a host too slow for them): each is
    late, and the next 1, 2, 4, ... ticks have none; once they fit again, every tick."""
    host = Host()
    ticks_done = [0]
    ran_at: list[int] = []

    def rehearse() -> None:
        ran_at.append(ticks_done[0])
        if ticks_done[0] < 100:
            host.clock.advance(300e-6)

    cfg = load_cfg()
    sup, _ring, _events = supervise(cfg, SimDriver(cfg), 300)
    loop = ControlLoop(
        sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep, rehearse=rehearse
    )
    loop.every(1, lambda k: ticks_done.__setitem__(0, k + 1))
    sup.driver.open()
    loop.run(max_ticks=200)
    # late at 0 (skip 1), 2 (skip 2), 5 (4), 10 (8), 19 (16), 36 (32), 69 (64); at 134 it
    # fits, and so does every one after
    assert ran_at == [0, 2, 5, 10, 19, 36, 69, *range(134, 200)]
    r = loop.stats()["rehearsal"]
    assert (r["ran"], r["late"], r["skipped"]) == (7 + 66, 7, 200 - 7 - 66)
    # the ticks after the late ones started late; the others on time
    late = rows_of(sup)["wake_latency_s"] > 50e-6
    assert list(np.nonzero(late)[0]) == [0, 2, 5, 10, 19, 36, 69]


def test_a_rehearsal_that_raises_ends_the_rehearsals_not_the_loop() -> None:
    calls = [0]

    def rehearse() -> None:
        calls[0] += 1
        if calls[0] == 3:
            raise RuntimeError("the twin broke")

    loop, sup = cycle_on_sim(Host(), 30, rehearse)
    assert list(rows_of(sup)["tick"]) == list(range(30)) and calls[0] == 3
    r = loop.stats()["rehearsal"]
    assert r == {
        "on": True,
        "ran": 2,
        "skipped": 0,
        "late": 0,
        "error": "RuntimeError: the twin broke",
    }
    assert [e["detail"] for e in sup.events if e["name"] == "rehearsal_ended"] == [
        "RuntimeError: the twin broke"
    ]
    assert sup.faults.active == []


@pytest.mark.parametrize(
    "overrides",
    [
        # the rig's own fault knobs are not the twin's: it never stalls or raises
        ("driver.faults.stall_after_s=0.01", "driver.faults.crash_after_s=0.02"),
        # a board driver's config: the twin is still a simulated rig
        (*can_overrides("gripd-twin"),),
    ],
    ids=["sim-with-faults", "can"],
)
def test_the_twin_keeps_running_grasp_cycles_on_a_plant_of_its_own(
    overrides: tuple[str, ...],
) -> None:
    cfg = load_cfg(*overrides)
    twin = Rehearsal(cfg)
    assert isinstance(twin.sup.driver, SimDriver)
    cycle_ticks = round(cfg.sequence.end_s / cfg.rig.period_s)
    for _ in range(cycle_ticks * 2 + 2 * CHECK_EVERY):
        twin()
    assert twin.restarts >= 2  # a cycle ended and the next began
    assert twin.sup.active and twin.sup.sequence is not None
    assert not twin.sup.sequence.finished
    assert rehearsal_for(load_cfg(*overrides, "loop.rehearse=false")) is None
    assert rehearsal_for(load_cfg(*overrides, "loop.clock=stepped")) is None


# --------------------------------------------------------------------------- stepped clock


class Stepped(Driver):
    """The simulated rig on the stepped clock: ``wait_tick`` says False for chosen ticks
    (the rig's TICK_DONE did not come) and may take fake time.  It wraps a SimDriver
    (compiled by mypyc at install, which an interpreted class cannot subclass)."""

    def __init__(self, cfg: Config, host: Host, unanswered: set[int], wait_s: float) -> None:
        super().__init__(cfg)
        self.sim = SimDriver(cfg)
        self.host = host
        self.unanswered = unanswered
        self.wait_s = wait_s
        self.waits: list[tuple[int, float]] = []

    def wait_tick(self, tick: int, timeout_s: float) -> bool:
        self.waits.append((tick, timeout_s))
        if tick in self.unanswered:
            self.host.clock.advance(timeout_s)
            return False
        self.host.clock.advance(self.wait_s)
        return True

    def read(self) -> Measurement:
        return self.sim.read()

    def skipped(self, periods: int) -> None:
        self.sim.skipped(periods)

    def health(self) -> dict[str, Any]:
        return dict(self.sim.health())

    def _open(self) -> None:
        self.sim.open()

    def _read(self, meas: Measurement) -> None:
        raise AssertionError("read() is the wrapped rig's")

    def _write(self, command: Command) -> None:
        self.sim.write(command)

    def _close(self) -> None:
        self.sim.close()


def stepped_cfg(*overrides: str) -> Config:
    return load_cfg("loop.clock=stepped", *overrides, base=PAPER_YAML)


def test_stepped_ticks_never_skip_and_the_wall_period_is_only_a_floor() -> None:
    cfg = stepped_cfg("loop.step_timeout_s=0.5")
    host = Host()
    # half the floor's worth of waiting per tick, and one tick 40 periods late
    driver = Stepped(cfg, host, set(), 0.001)
    host.oversleep_s = {}
    sup, _ring, _events = supervise(cfg, driver, 200)
    loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep)

    def slow(tick: int) -> None:
        if tick == 10:
            host.clock.advance(40 * PERIOD_S)

    loop.every(1, slow)
    driver.open()
    loop.run(max_ticks=50)
    rows = rows_of(sup)
    assert list(rows["tick"]) == list(range(50)) and loop.overruns == 0
    assert not np.any(rows["flags"] & _OVERRUN) and loop.step_timeouts == 0
    # each tick waits out the rest of the floor, except after the slow one (no catching up)
    assert len(host.slept_s) == 49 - 1
    assert all(s == pytest.approx(0.001, abs=1e-5) for s in host.slept_s)
    assert rows["wake_latency_s"][5] == pytest.approx(0.001, abs=1e-5)  # the wait for TICK_DONE


def test_stepped_wait_is_bounded_counted_and_flagged() -> None:
    cfg = stepped_cfg("loop.step_timeout_s=0.3")
    host = Host()
    driver = Stepped(cfg, host, {30, 31}, 0.0)
    sup, _ring, _events = supervise(cfg, driver, 200)
    loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep)
    driver.open()
    loop.run(max_ticks=40)
    rows = rows_of(sup)
    assert loop.step_timeouts == 2 and list(rows["tick"]) == list(range(40))
    assert [bool(f & _OVERRUN) for f in rows["flags"][29:33]] == [False, True, True, False]
    assert rows["wake_latency_s"][30] == pytest.approx(0.3, abs=1e-3)
    # the wait is sliced (stop() is seen within 50 ms) and never exceeds the bound
    slices = [t for k, t in driver.waits if k == 30]
    assert len(slices) == 6 and all(t == pytest.approx(0.05, abs=1e-3) for t in slices)
    assert loop.stats()["step_timeouts"] == 2 and loop.stats()["clock"] == "stepped"


def test_stepped_stop_ends_the_wait_at_once_and_is_not_a_timeout() -> None:
    cfg = stepped_cfg("loop.step_timeout_s=100")
    host = Host()
    driver = Stepped(cfg, host, {12}, 0.0)
    sup, _ring, _events = supervise(cfg, driver, 200)
    loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s, clock=host.clock, sleep=host.sleep)
    waits = driver.wait_tick

    def wait_then_stop(tick: int, timeout_s: float) -> bool:
        if tick == 12 and sum(1 for k, _ in driver.waits if k == 12) == 2:
            loop.stop("signal")  # during the third slice of tick 12's wait
        return waits(tick, timeout_s)

    driver.wait_tick = wait_then_stop  # type: ignore[method-assign]
    driver.open()
    loop.run(max_ticks=100)
    assert loop.ticks_run == 13 and loop.step_timeouts == 0
    assert sum(1 for k, _ in driver.waits if k == 12) == 3


def test_stepped_on_the_wire_waits_for_tick_done_and_reads_every_answer() -> None:
    """The real driver and emulator (in a thread, real time): each tick reads the answer
    of its own SYNC, whatever the threads' timing."""
    channel = unique_channel()
    cfg = load_cfg(*can_overrides(channel), "loop.clock=stepped", base=PAPER_YAML)
    link = CanLink.open("virtual", channel)
    emu = Emulator(cfg, link, mode="lockstep")
    emu.start()
    driver = SocketCanDriver(cfg)
    try:
        sup, _ring, _events = supervise(cfg, driver, 300)
        loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s)
        driver.open()
        loop.run(max_ticks=200)
    finally:
        driver.close()
        emu.stop()
        link.close()
    rows = rows_of(sup)
    assert loop.step_timeouts == 0 and list(rows["tick"]) == list(range(200))
    assert np.all(rows["flags"] & _ARM_FRESH) and sup.mode is Mode.INACTIVE
    h = driver.health()
    # and the SYNC of the tick that follows (a daemon's shutdown tick), answered in full
    assert h["marks"] == {"received": 201, "stale": 0} and h["rx"]["late"] == 0
    assert emu.rig.ticks == 200 and emu.marks_sent == 201


def test_virtual_time_runs_hooks_until_and_a_failing_tick_as_tick_by_tick() -> None:
    """Virtual time ticks in runs inside the supervisor (``run_ticks``): the hooks still
    see every multiple of their period, ``until`` the tick it became true on, a stop the
    end of the run it came in, and a tick that raises leaves ``ticks_run`` at the ones
    before it."""
    cfg = load_cfg(base=PAPER_YAML)
    driver = SimDriver(cfg)
    driver.open()
    sup, ring, _events = supervise(cfg, driver, 2000)
    loop = ControlLoop(sup, cfg.loop, cfg.rig.period_s, virtual=True)
    seen: dict[int, list[int]] = {7: [], 300: []}
    for every, calls in seen.items():
        loop.every(every, lambda k, calls=calls: calls.append(k) or None)
    loop.run(max_ticks=700, start_tick=-10)
    assert loop.ticks_run == 700 and sup.tick_index == 689
    assert seen[7] == list(range(7, 701, 7)) and seen[300] == [300, 600]
    assert list(rows_of(sup)["tick"]) == list(range(-10, 690))

    loop.hooks.clear()
    loop.run(max_ticks=50, until=lambda s: s.tick_index == 700, start_tick=690)
    assert loop.ticks_run == 11 and sup.tick_index == 700

    loop.every(100, lambda k: loop.stop("test"))
    loop.run(max_ticks=1000, start_tick=701)
    assert loop.ticks_run == 100 and loop.stop_reason == "test"

    # the simulated crash: read raises on the tick whose plant time reaches 2.1 s
    driver.faults.crash_after_s = 2.1
    loop2 = ControlLoop(sup, cfg.loop, cfg.rig.period_s, virtual=True)
    written = ring.written()
    with pytest.raises(RuntimeError, match="simulated crash"):
        loop2.run(max_ticks=500, start_tick=801)
    ran = ring.written() - written
    assert 0 < ran < 500 and loop2.ticks_run == ran and sup.tick_index == 801 + ran
