"""Hardware-in-the-loop: `gripd run` and `gripd emulate` as two processes on a vcan bus.

Run by ``make hil`` (natively where the kernel has vcan, else inside the vcan VM;
see conftest.py for the timing profile of each).  The two cycle runs start
together (vcan0 on CPU 0, vcan1 on CPU 1) and are compared with `gripd simulate`
in-process; then the short fault scenarios take turns on vcan2 and vcan3.

Each run leaves its logs, stats JSON and recording under build/hil-out/<run>/.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from gripd import config as config_mod
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ARM_STATUS_ID,
    BoardFault,
    decode_arm_cmd,
    decode_arm_status,
)
from gripd.recording import Recording, read_recording
from gripd.ring import Flags
from gripd.simulate import run_simulation
from gripd.supervisor import Mode
from tests.hil.conftest import REPO, Profile
from tests.hil.procs import Launcher, Proc, load_json
from tests.wire_helpers import cycle_figures

PAPER = REPO / "configs" / "paper.yaml"
PERIOD_S = 0.002
#: the paper cycle with every phase, shortened (9.5 s instead of 20 s) for the 1 % loss run
SHORT_CYCLE = (
    "sequence.move_duration_s=2.5",
    "sequence.hold_s=3.5",
    "sequence.return_duration_s=2.5",
    "sequence.end_s=9.5",
)
#: the arm's voltage in the cycle passes this (V) at DRIVING_S (s): the fault scenarios
#: strike then, so that "zero commanded" means something
DRIVING_V = 0.3
DRIVING_S = 0.4
#: the short fault runs keep gripd's recorder in a thread: one interpreter less to start
THREAD_IO = "loop.io=thread"
_BOTH_FRESH = int(Flags.ARM_FRESH | Flags.FINGER_FRESH)
_FAULT = int(Flags.FAULT)


def _sets(items: tuple[str, ...] | list[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


@dataclass
class Run:
    """One gripd + emulator pair on one channel; its files live in ``dir``."""

    name: str
    dir: Path
    channel: str
    sets: tuple[str, ...]
    emu: Proc
    gripd: Proc | None = None

    def gripd_stats(self) -> dict[str, Any]:
        return load_json(self.dir / "gripd.json")

    def emu_stats(self) -> dict[str, Any]:
        return load_json(self.dir / "emu.json")

    def recording(self) -> Recording:
        found = sorted((self.dir / "out").glob("*.mcap"))
        assert found, f"{self.name}: no recording in {self.dir / 'out'}"
        return read_recording(found[-1])

    def cfg(self) -> config_mod.Config:
        """gripd's config of this run."""
        driver = ("driver.kind=socketcan", f"driver.channel={self.channel}")
        return config_mod.load(PAPER, [*driver, *self.sets])

    def stop(self) -> tuple[int, int]:
        g = self.gripd.stop() if self.gripd is not None else 0
        return g, self.emu.stop()


def start_run(
    launcher: Launcher,
    out_root: Path,
    profile: Profile,
    name: str,
    channel: str,
    *,
    sets: tuple[str, ...] = (),
    gripd_sets: tuple[str, ...] = (),
    emu_args: tuple[str, ...] = (),
    cycle: bool = False,
    duration_s: float = 60.0,
    cpu: int = 1,
) -> Run:
    """The emulator (serving before gripd starts), then gripd; both on ``channel``.

    gripd records into the run's ``out`` folder (``recording.dir``; no ``--out``: the
    cycle's Fig. 8 plot would take minutes in the VM, and the metrics come from the
    recording anyway).
    """
    d = out_root / name
    for old in (d / "gripd.json", d / "emu.json", *(d / "out").glob("*")):
        old.unlink(missing_ok=True)
    pin_emu: tuple[str, ...] = ("--cpu", str(cpu)) if profile.pin_pairs else ()
    if profile.pin_pairs:
        gripd_sets = (*gripd_sets, f"loop.cpu={cpu}")
    emu = launcher.start(
        f"{name}/emulate",
        [
            "emulate",
            "--config",
            str(PAPER),
            "--channel",
            channel,
            "--stats-json",
            str(d / "emu.json"),
            "--priority",
            str(profile.emu_priority),
            *pin_emu,
            *_sets(profile.emu_default),
            *_sets(sets),
            *emu_args,
        ],
        d / "emulate.log",
    )
    emu.wait_for_line("gripd emulate: serving", 120.0)
    argv = [
        "run",
        "--config",
        str(PAPER),
        "--set",
        "driver.kind=socketcan",
        "--set",
        f"driver.channel={channel}",
        *_sets(sets),
        *_sets(gripd_sets),
        "--duration",
        f"{duration_s:g}",
        "--set",
        f"recording.dir={d / 'out'}",
        "--stats-json",
        str(d / "gripd.json"),
        "--no-api",
        "--no-status",
    ]
    if cycle:
        argv.append("--cycle")
    run = Run(name, d, channel, (*sets, *gripd_sets), emu)
    run.gripd = launcher.start(f"{name}/gripd", argv, d / "gripd.log")
    return run


def plant_s_to_wall_s(profile: Profile, plant_s: float) -> float:
    return plant_s / PERIOD_S * profile.short_wall_s


class Sniffer:
    """A third socket on the bus: every frame with its kernel timestamp."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel)
        self.frames: list[can.Message] = []

    def wait(
        self,
        arbitration_id: int,
        match: Callable[[can.Message], bool],
        timeout_s: float,
        *,
        new: bool = False,
    ) -> can.Message | None:
        """The first frame with this ID that ``match``es (``new``: among those still to
        come), reading the bus until it shows up or the deadline passes."""
        seen = len(self.frames) if new else 0
        end = time.monotonic() + timeout_s
        while True:
            for m in self.frames[seen:]:
                if m.arbitration_id == arbitration_id and not m.is_error_frame and match(m):
                    return m
            seen = len(self.frames)
            if time.monotonic() > end:
                return None
            msg = self.bus.recv(0.05)
            while msg is not None:
                self.frames.append(msg)
                msg = self.bus.recv(0.0)

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def sniffer_factory() -> Iterator[Callable[[str], Sniffer]]:
    made: list[Sniffer] = []

    def make(channel: str) -> Sniffer:
        s = Sniffer(channel)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def rows_after_activation(rec: Recording) -> np.ndarray:
    rows = rec.rows
    active = np.nonzero(rows["mode"] == int(Mode.ACTIVE))[0]
    assert active.size, "gripd never became active"
    return rows[active[0] :]


def first_fault(rows: np.ndarray) -> int:
    """Index of the first row recorded with the FAULT flag (there must be one)."""
    f = int(np.argmax((rows["flags"] & _FAULT) != 0))
    assert rows["flags"][f] & _FAULT, "gripd never faulted"
    return f


def run_to_its_end(run: Run) -> None:
    """A short scenario: gripd ends by itself (--duration, exit 0), then the emulator."""
    assert run.gripd is not None
    run.gripd.process.join(120.0)
    assert run.gripd.process.exitcode == 0, run.gripd.tail()
    assert run.emu.stop() == 0


# --------------------------------------------------------------------------- the cycles

#: the two cycle runs, started once for the session, in the background
CYCLE_RUNS = ("cycle", "cycle_loss1pct")


@pytest.fixture(scope="session")
def cycles(launcher: Launcher, out_root: Path, profile: Profile) -> dict[str, Run]:
    runs = {
        "cycle": start_run(
            launcher,
            out_root,
            profile,
            "cycle",
            "vcan0",
            gripd_sets=profile.cycle,
            emu_args=("--lockstep",),
            cycle=True,
            duration_s=cycle_ticks(20.0) * profile.cycle_wall_s,
            cpu=0,  # the loss cycle and the short runs use CPU 1
        ),
        "cycle_loss1pct": start_run(
            launcher,
            out_root,
            profile,
            "cycle_loss1pct",
            "vcan1",
            sets=SHORT_CYCLE,
            gripd_sets=profile.loss,
            emu_args=(
                "--lockstep",
                "--drop-probability",
                "0.01",
                "--fault-seed",
                "7",
            ),
            cycle=True,
            duration_s=cycle_ticks(9.5) * profile.loss_wall_s,
        ),
    }
    return runs


def cycle_ticks(end_s: float) -> int:
    """Loop iterations a `gripd run --cycle` needs to pass ``sequence.end_s``: the verify
    phase, the cycle, and a margin (a skipped deadline advances the tick, not the count)."""
    return 10 + round(end_s / PERIOD_S) + 60


def finish_cycle(run: Run, timeout_s: float) -> tuple[dict[str, Any], dict[str, Any], Recording]:
    """Wait for gripd's --duration to end the run (no plot: it takes minutes in the VM)."""
    assert run.gripd is not None
    run.gripd.process.join(timeout_s)
    codes = run.stop()
    assert codes == (0, 0), (codes, run.gripd.tail(), run.emu.tail())
    return run.gripd_stats(), run.emu_stats(), run.recording()


def cycle_rows(rec: Recording, cfg: config_mod.Config) -> np.ndarray:
    """The rows `gripd simulate` would have: up to ``sequence.end_s`` after the cycle starts
    (the daemon keeps serving, holding home, until it stops), one per tick: recordings made
    in the VM hold some ticks two to four times (same tick, same sequence number; seen in
    the VM only, reported), so the first of each is kept."""
    start = next(ev["t_s"] for ev in rec.events if ev.get("name") == "move_to_object")
    _, first = np.unique(rec.rows["tick"], return_index=True)
    rows = rec.rows[np.sort(first)]
    return rows[rows["t_s"] <= start + cfg.sequence.end_s + 1e-9]


def reference(sets: tuple[str, ...]) -> tuple[np.ndarray, list[dict[str, Any]], config_mod.Config]:
    """`gripd simulate` of the same rig (the simulated driver, virtual time), in-process."""
    cfg = config_mod.load(PAPER, [s for s in sets if s.startswith("sequence.")])
    r = run_simulation(cfg)
    return r.rows, r.events, cfg


#: after a tick the host disturbed, this long (s) is left out of both sides' figures: the
#: arm's loop takes 12-15 ticks to absorb a skipped deadline during a move (measured)
SETTLE_S = 0.1


def undisturbed(rows: np.ndarray, start_s: float, disturbed_rel_s: np.ndarray) -> np.ndarray:
    """Mask of the rows not within SETTLE_S after a disturbance (times from the cycle start)."""
    rel = rows["t_s"] - start_s
    keep = np.ones(len(rows), dtype=bool)
    for t in disturbed_rel_s:
        keep &= ~((rel >= t - 1e-9) & (rel <= t + SETTLE_S + 1e-9))
    return keep


def compare(got: dict[str, Any], ref: dict[str, Any], *, lossy: bool) -> list[str]:
    """Where a cycle over the bus differs from `gripd simulate` by more than it may.

    Measured in-process (tests/test_emulator.py, same code over a virtual bus), which
    sets the tolerances:

    * the wire carries mV: the arm's max and rms error move by 2 % and 6 %;
    * gripd's daemon starts its cycle after a varying number of idle ticks, which
      shifts the phase of the bridge noise: over 50 offsets the torque rms error
      spans 0.164-0.192 % (simulate: 0.184 %), the overshoot 0.46-0.95 % (0.53 %),
      the impact moves by one tick;
    * a lost encoder reading is bridged by extrapolating at the last velocity
      (controller.arm_missed_reading: predict), which is one count or so off at this
      cycle's speeds: with 1 % loss (6 seeds, the short cycle) the arm's max error
      grows up to 1.65x, its rms up to 1.67x, the largest arm voltage by 12 % (holding
      the last reading instead: 3.4x, 2.1x and a 7.3 V kick); torque rms +-0.02 %,
      overshoot +-0.3 %, the steps by up to 3 ticks.

    Strict (an undisturbed run): the first two; lossy (injected loss, or a run the host
    disturbed, whose disturbed ticks judge() leaves out): all three, with about 1.5x
    margin, and no lower bound on the arm's errors.
    """
    problems: list[str] = []
    if not got["completed"] or got["faults"]:
        problems.append(f"cycle not completed cleanly: faults {got['faults']}")
    ticks = 5 if lossy else 2
    for step, t in ref["step_times_s"].items():
        g = got["step_times_s"].get(step)
        if g is None or abs(g - t) > ticks * PERIOD_S + 1e-9:
            problems.append(f"step {step}: at {g} s after the start, simulate {t} s")
    # a disturbance moves where the arm comes to rest in its stiction, and with it the
    # break-away errors later on: after one a run may come out better, so no lower bound
    ratio = {
        "arm_max_abs_error_rad": (2.5, 0.0) if lossy else (1.05, 0.95),
        "arm_rms_error_rad": (2.5, 0.0) if lossy else (1.10, 0.90),
    }
    for key, (hi, lo) in ratio.items():
        r = got[key] / ref[key]
        if not lo <= r <= hi:
            problems.append(f"{key}: {got[key]:.3g} is {r:.2f}x simulate's {ref[key]:.3g}")
    for key, tol in (("torque_rms_error_rel", 0.0005), ("torque_overshoot_rel", 0.006)):
        if abs(got[key] - ref[key]) > tol:
            problems.append(f"{key}: {got[key]:.4%} vs simulate's {ref[key]:.4%} (+-{tol:.2%})")
    return problems


# --------------------------------------------------------------------------- cycle tests


@dataclass
class Judged:
    """A finished cycle run next to `gripd simulate` of the same rig."""

    gripd: dict[str, Any]
    emu: dict[str, Any]
    got: dict[str, Any]
    ref: dict[str, Any]
    missed: int  # active ticks without both readings
    overruns: int  # active ticks after skipped deadlines
    active: int

    def conditions(self) -> str:
        """What the host did to the run (for the failure message)."""
        loop = self.gripd["loop"]
        return (
            f"{self.missed} of {self.active} active ticks lacked a reading "
            f"({self.gripd['driver']['rx']['late']} answers came a tick late), "
            f"{self.overruns} followed skipped deadlines; gripd's wake-up latency max "
            f"{loop['wake_latency']['max_us'] / 1e3:.0f} ms, compute p99 "
            f"{loop['compute']['p99_us'] / 1e3:.1f} ms"
        )


def judge(run: Run, timeout_s: float, *, host_misses: bool) -> Judged:
    """The run's figures and simulate's, over the same ticks.

    Ticks the host disturbed (a skipped deadline; with ``host_misses`` also a reading
    that came late, i.e. when no loss is injected) are counted, and they and the
    SETTLE_S after them are left out of both sides' figures: what is compared is the
    control of the 2 ms design where the host let it run as designed.
    """
    g, e, rec = finish_cycle(run, timeout_s)
    cfg = run.cfg()
    rows = cycle_rows(rec, cfg)
    start = next(ev["t_s"] for ev in rec.events if ev.get("name") == "move_to_object")
    is_active = rows["mode"] == int(Mode.ACTIVE)
    stale = (rows["flags"] & _BOTH_FRESH) != _BOTH_FRESH
    overrun = (rows["flags"] & int(Flags.OVERRUN)) != 0
    bad = is_active & (overrun | stale) if host_misses else is_active & overrun
    disturbed = rows["t_s"][bad] - start
    ref_rows, ref_events, ref_cfg = reference(run.sets)
    j = Judged(
        gripd=g,
        emu=e,
        got=cycle_figures(rows[undisturbed(rows, start, disturbed)], rec.events, cfg),
        ref=cycle_figures(ref_rows[undisturbed(ref_rows, 0.0, disturbed)], ref_events, ref_cfg),
        missed=int(np.count_nonzero(is_active & stale)),
        overruns=int(np.count_nonzero(is_active & overrun)),
        active=int(np.count_nonzero(is_active)),
    )
    figures = {"got": j.got, "ref": j.ref, "conditions": j.conditions()}
    (run.dir / "figures.json").write_text(json.dumps(figures, indent=1), encoding="utf-8")
    return j


def test_paper_cycle_over_vcan_meets_the_simulate_metrics(
    cycles: dict[str, Run], profile: Profile
) -> None:
    j = judge(cycles["cycle"], cycle_ticks(20.0) * profile.cycle_wall_s + 120.0, host_misses=True)
    # lock-step makes the plant independent of host speed, not each answer's arrival
    # before gripd reads it, nor gripd's deadlines: a late answer is a lost reading and a
    # skipped deadline a lost control step; both are counted and left out (see judge);
    # more than 1 % of the ticks disturbed and the host is too busy to judge the run
    assert j.missed + j.overruns <= 0.01 * j.active, j.conditions()
    problems = compare(j.got, j.ref, lossy=bool(j.missed or j.overruns))
    assert not problems, "\n".join([*problems, j.conditions()])
    assert j.emu["syncs"]["resyncs"] == 0 and j.emu["boards"]["arm"]["watchdog_trips"] == 0
    assert j.gripd["faults"]["faults"] == []


def test_one_percent_frame_loss_no_fault_and_the_metrics_hold(
    cycles: dict[str, Run], profile: Profile
) -> None:
    j = judge(
        cycles["cycle_loss1pct"], cycle_ticks(9.5) * profile.loss_wall_s + 120.0, host_misses=False
    )
    assert j.overruns <= 0.01 * j.active, j.conditions()
    assert j.gripd["faults"]["faults"] == [], (j.gripd["faults"], j.conditions())
    dropped = j.emu["faults_injected"]["dropped"]
    assert 0.004 * 2 * j.active < dropped < 0.02 * 2 * j.active, (dropped, j.active)
    problems = compare(j.got, j.ref, lossy=True)
    assert not problems, "\n".join([*problems, j.conditions()])
    # a lost reading is bridged, not answered with a kick (holding it: 7 V here)
    assert j.got["arm_max_abs_voltage_v"] < 1.5 * j.ref["arm_max_abs_voltage_v"], j.conditions()


# --------------------------------------------------------------------------- short scenarios


def test_error_frames_bus_off_and_short_losses_are_counted_and_recovered(
    launcher: Launcher, out_root: Path, profile: Profile
) -> None:
    """recover policy: error frames counted, a bus-off that recovers at once never shows,
    two consecutive losses (stale_ticks is 3) do not fault."""
    run = start_run(
        launcher,
        out_root,
        profile,
        "bus_recover",
        "vcan2",
        gripd_sets=(*profile.short, THREAD_IO, "driver.bus_off_policy=recover"),
        emu_args=(
            "--error-frames-at",
            "0.06",
            "--error-frame-count",
            "5",
            "--bus-off-at",
            "0.10",
            "--bus-off-duration",
            "0",
            "--drop-burst-at",
            "0.14",
            "--drop-burst-ticks",
            "2",
        ),
        duration_s=plant_s_to_wall_s(profile, 0.3) + 1.0,
    )
    run_to_its_end(run)
    g, e = run.gripd_stats(), run.emu_stats()
    assert g["faults"]["faults"] == [], g["faults"]
    bus = g["driver"]["bus"]
    assert bus["error_frames"] == 7  # 5 protocol errors, the bus-off, the restart
    assert bus["error_classes"] == {"protocol": 5, "bus_error": 5, "bus_off": 1, "restarted": 1}
    assert (bus["bus_off_events"], bus["bus_off_recoveries"], bus["state"]) == (1, 1, "active")
    assert g["driver"]["missed"]["arm"] >= 2
    assert e["faults_injected"]["dropped"] == 4 and e["faults_injected"]["error_frames"] == 5


def test_bus_off_with_the_fault_policy_faults_and_zeroes(
    launcher: Launcher, out_root: Path, profile: Profile
) -> None:
    run = start_run(
        launcher,
        out_root,
        profile,
        "bus_fault",
        "vcan2",
        gripd_sets=(*profile.short, THREAD_IO, "driver.bus_off_policy=fault"),
        emu_args=("--bus-off-at", f"{DRIVING_S}", "--bus-off-duration", "0"),
        cycle=True,
        duration_s=plant_s_to_wall_s(profile, DRIVING_S + 0.1) + 1.0,
    )
    run_to_its_end(run)
    g = run.gripd_stats()
    first = g["faults"]["faults"][0]
    assert first["code"] == "bus_error", g["faults"]
    assert g["driver"]["bus"]["bus_error_latched"] and g["driver"]["bus"]["bus_off_events"] == 1
    rows = rows_after_activation(run.recording())
    f = first_fault(rows)
    assert np.all(rows["arm_voltage_v"][f:] == 0.0) and np.all(rows["finger_voltage_v"][f:] == 0.0)
    assert rows["arm_voltage_v"][f - 1] > DRIVING_V  # it was driving the tick before


def test_consecutive_losses_fault_on_the_third_tick_with_zero_commanded(
    launcher: Launcher, out_root: Path, profile: Profile
) -> None:
    run = start_run(
        launcher,
        out_root,
        profile,
        "loss_burst",
        "vcan3",
        gripd_sets=(*profile.short, THREAD_IO),
        emu_args=("--drop-burst-at", f"{DRIVING_S}", "--drop-burst-ticks", "3"),
        cycle=True,
        duration_s=plant_s_to_wall_s(profile, DRIVING_S + 0.1) + 1.0,
    )
    run_to_its_end(run)
    g, e = run.gripd_stats(), run.emu_stats()
    assert g["faults"]["faults"][0]["code"] in ("arm_stale", "finger_stale"), g["faults"]
    assert e["faults_injected"]["dropped"] == 6
    rows = rows_after_activation(run.recording())
    stale = (rows["flags"] & _BOTH_FRESH) != _BOTH_FRESH
    f = first_fault(rows)
    # the fault comes on the third stale tick in a row: the two before it stale, the one
    # before those fresh (and no tick skipped in between)
    assert list(stale[f - 3 : f + 1]) == [False, True, True, True], rows["flags"][f - 4 : f + 1]
    assert rows["tick"][f] - rows["tick"][f - 3] == 3
    assert rows["arm_voltage_v"][f] == 0.0 and rows["finger_voltage_v"][f] == 0.0
    assert rows["arm_voltage_v"][f - 1] > DRIVING_V


def test_gripd_killed_the_boards_zero_their_outputs_within_the_watchdog(
    launcher: Launcher,
    out_root: Path,
    profile: Profile,
    sniffer_factory: Callable[[str], Sniffer],
) -> None:
    w = profile.kill_watchdog_s
    bound = w + profile.kill_slack_s
    run = start_run(
        launcher,
        out_root,
        profile,
        "kill_gripd",
        "vcan2",
        gripd_sets=(*profile.short, THREAD_IO),
        # lock-step: the plant-time watchdog stays 20 ms (10 SYNCs); with gripd dead no SYNC
        # comes, so the real-time one (wall_watchdog_s) fires; wall-clock: watchdog_s is it
        emu_args=(
            "--lockstep" if profile.kill_mode == "lockstep" else "--wall-clock",
            "--set",
            f"emulator.watchdog_s={0.02 if profile.kill_mode == 'lockstep' else w}",
            "--set",
            f"emulator.wall_watchdog_s={w}",
        ),
        cycle=True,
        duration_s=120.0,
    )
    assert run.gripd is not None
    sniff = sniffer_factory("vcan2")

    def driving(m: can.Message) -> bool:
        return decode_arm_status(m.data)[0] > DRIVING_V * 1e3

    def tripped(m: can.Message) -> bool:
        return bool(decode_arm_status(m.data)[1] & BoardFault.WATCHDOG_TRIPPED)

    assert sniff.wait(ARM_STATUS_ID, driving, 120.0), "the arm board never drove its output"
    run.gripd.kill()
    trip_status = sniff.wait(ARM_STATUS_ID, tripped, 10.0, new=True)
    assert trip_status is not None, "no watchdog trip after gripd died"
    assert run.emu.stop() == 0
    last_cmd = [m for m in sniff.frames if m.arbitration_id == ARM_CMD_ID][-1]
    dt = trip_status.timestamp - last_cmd.timestamp  # both kernel stamps
    assert decode_arm_status(trip_status.data)[0] == 0  # applied: 0 mV
    assert dt <= bound, f"outputs zeroed {dt * 1e3:.1f} ms after the last command (max {bound})"
    trips = [t for t in run.emu_stats()["watchdog_trips"] if t["board"] == "arm"]
    assert trips and trips[0]["clock"] == "wall"
    assert trips[0]["applied_mv_before"] > DRIVING_V * 1e3
    assert w <= trips[0]["since_last_cmd_s"] <= bound
    (run.dir / "zeroed_after_s.txt").write_text(f"{dt:.6f}\n", encoding="utf-8")


def test_emulator_killed_gripd_faults_within_3_ticks_with_zero_commanded(
    launcher: Launcher,
    out_root: Path,
    profile: Profile,
    sniffer_factory: Callable[[str], Sniffer],
) -> None:
    run = start_run(
        launcher,
        out_root,
        profile,
        "kill_emulator",
        "vcan3",
        gripd_sets=(*profile.short, THREAD_IO),
        cycle=True,
        duration_s=120.0,
    )
    assert run.gripd is not None
    sniff = sniffer_factory("vcan3")

    def commanding(m: can.Message) -> bool:
        voltage_mv, enable, _counter = decode_arm_cmd(m.data)
        return enable and voltage_mv > DRIVING_V * 1e3

    def disabled(m: can.Message) -> bool:
        return not decode_arm_cmd(m.data)[1]

    assert sniff.wait(ARM_CMD_ID, commanding, 120.0), "gripd never drove the arm"
    run.emu.kill()
    assert sniff.wait(ARM_CMD_ID, disabled, 30.0, new=True), (
        "gripd kept driving after the boards died"
    )
    assert run.gripd.stop() == 0
    g = run.gripd_stats()
    assert g["faults"]["faults"][0]["code"] in ("arm_stale", "finger_stale"), g["faults"]
    rows = rows_after_activation(run.recording())
    fresh = np.nonzero((rows["flags"] & _BOTH_FRESH) == _BOTH_FRESH)[0]
    f = first_fault(rows)
    last_fresh = int(fresh[fresh < f][-1])
    assert rows["tick"][f] - rows["tick"][last_fresh] <= 3, (
        rows["tick"][last_fresh],
        rows["tick"][f],
    )
    assert rows["arm_voltage_v"][f] == 0.0 and rows["finger_voltage_v"][f] == 0.0
    (run.dir / "fault_after_ticks.txt").write_text(
        f"{rows['tick'][f] - rows['tick'][last_fresh]}\n", encoding="utf-8"
    )
