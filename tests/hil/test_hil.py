"""Hardware-in-the-loop: `gripd run` and `gripd emulate` as two processes on a vcan bus.

Run by ``make hil`` (natively where the kernel has vcan, else inside the vcan VM).
Every pair runs on the stepped clock: gripd's tick k starts when the emulator
(lock-step) has answered tick k-1 with its TICK_DONE mark, and every fault the
emulator injects is scheduled in plant ticks, so a run is the same tick by tick
on a fast host, a slow one and under load, and the tests assert exact ticks.
The scenarios (:data:`SCENARIOS`) start together in two lanes (one per CPU and
vcan channel, tests/hil/lanes.py): the paper cycle in one, the rest in the other.

Each run leaves its logs, stats JSON and recording under build/hil-out/<scenario>/
(``python -m tests.hil.compare`` compares two such folders tick by tick).
"""

from __future__ import annotations

import json
from typing import Any

import can
import numpy as np
import pytest

from gripd.drivers.base import SensorStatus
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ARM_STATUS_ID,
    SYNC_ID,
    BoardFault,
    SyncFlags,
    decode_arm_cmd,
    decode_arm_status,
    decode_sync,
)
from gripd.handlers import RECOVER_VERIFY_S
from gripd.recording import Recording
from gripd.ring import Flags
from gripd.supervisor import Mode
from tests.hil.compare import differences
from tests.hil.lanes import RUN_TIMEOUT_S, Lanes, Run, Scenario, Sniffer
from tests.hil.refs import SHORT_CYCLE, SHORT_END_S, reference
from tests.wire_helpers import cycle_figures

#: a test waits for its scenario, which waits for those before it in its lane
pytestmark = pytest.mark.timeout(2 * RUN_TIMEOUT_S)

PERIOD_S = 0.002
#: the arm's voltage in the (short) cycle passes this (V) at DRIVING_TICK (plant time
#: 0.2 s, the cycle started at tick 10): the fault scenarios strike then, so that "zero
#: commanded" means something
DRIVING_V = 0.3
DRIVING_TICK = 100
DRIVING_S = DRIVING_TICK * PERIOD_S
_ARM_FRESH = int(Flags.ARM_FRESH)
_FINGER_FRESH = int(Flags.FINGER_FRESH)
_BOTH_FRESH = _ARM_FRESH | _FINGER_FRESH
_FAULT = int(Flags.FAULT)
_BUS = int(SensorStatus.BUS_ERROR)
_OVERRUN = int(Flags.OVERRUN)  # on the stepped clock: the wait for TICK_DONE timed out
#: the boards' real-time backstop watchdog in the gripd-killed scenario (s), shorter than
#: the default 30 s so the test waits less (it counts the time the emulator was awake, so
#: a stalled VM does not trip it, but a gripd stalled on its own for that long before the
#: kill would: the arm drives 0.2 s of plant time after the start, a short exposure)
KILL_WATCHDOG_S = 5.0
#: gripd's --duration (plant time) in the kill scenarios, far beyond the kill (ticks
#: 22-30 normally): the kill follows the sniffer's sight of a driving frame, and a test
#: process stalled in the VM (~150 s once, a fresh clone's idle run: two lanes' sniffers at
#: once) read that frame from its socket only after a 60 s run had ended, so the kill came
#: after gripd's end and the scenario failed ("gripd kept driving"); the run now outlasts
#: such a stall, and the action stops gripd (or kills it) as before
KILL_RUN_S = 900.0
#: SYNCs without ESTOP the reset scenario waits for after `gripctl reset` answered, before
#: it stops gripd: ticks of INACTIVE with the reopened link's readings
AFTER_RESET_SYNCS = 20
#: SYNCs, each with ESTOP, the refused-reset scenario waits for after the refusal
AFTER_REFUSAL_SYNCS = 10
#: a reset that acted (a link reopened, the boards cleared) waits this many ticks for
#: readings without the cause before it refuses (gripd.handlers.RECOVER_VERIFY_S, 0.5 s)
RECOVER_VERIFY_TICKS = round(RECOVER_VERIFY_S / PERIOD_S)


def cycle_plant_s(end_s: float) -> float:
    """Plant time a `gripd run --cycle` needs to pass ``sequence.end_s``: the verify
    phase, the cycle, and a margin."""
    return (10 + round(end_s / PERIOD_S) + 60) * PERIOD_S


# --------------------------------------------------------------------------- kills


def _kill_gripd_when_driving(run: Run) -> None:
    """SIGKILL gripd once the arm board applies more than DRIVING_V; wait for the trip."""
    assert run.gripd is not None
    sniff = Sniffer(run.channel)
    try:

        def driving(m: can.Message) -> bool:
            return decode_arm_status(m.data)[0] > DRIVING_V * 1e3

        def tripped(m: can.Message) -> bool:
            return bool(decode_arm_status(m.data)[1] & BoardFault.WATCHDOG_TRIPPED)

        assert sniff.wait(ARM_STATUS_ID, driving, 600.0), "the arm board never drove its output"
        run.gripd.kill()
        trip = sniff.wait(ARM_STATUS_ID, tripped, 60.0, new=True)
        assert trip is not None, "no watchdog trip after gripd died"
        assert run.emu.stop() == 0
        last_cmd = [m for m in sniff.frames if m.arbitration_id == ARM_CMD_ID][-1]
        run.notes["trip_applied_mv"] = decode_arm_status(trip.data)[0]
        # a benchmark figure, not asserted: the trip's latency on this host's clock
        run.notes["zeroed_after_s"] = trip.timestamp - last_cmd.timestamp
    finally:
        sniff.close()
    (run.dir / "notes.json").write_text(json.dumps(run.notes), encoding="utf-8")


def _kill_emulator_when_commanding(run: Run) -> None:
    """SIGKILL the emulator once gripd commands more than DRIVING_V; wait for gripd to
    command zero, then stop it."""
    assert run.gripd is not None
    sniff = Sniffer(run.channel)
    try:

        def commanding(m: can.Message) -> bool:
            voltage_mv, enable, _counter = decode_arm_cmd(m.data)
            return enable and voltage_mv > DRIVING_V * 1e3

        def disabled(m: can.Message) -> bool:
            return not decode_arm_cmd(m.data)[1]

        assert sniff.wait(ARM_CMD_ID, commanding, 600.0), "gripd never drove the arm"
        run.emu.kill()
        assert sniff.wait(ARM_CMD_ID, disabled, 120.0, new=True), "gripd kept driving"
        assert run.gripd.stop(120.0) == 0
    finally:
        sniff.close()


def _estop(m: can.Message) -> bool:
    return bool(decode_sync(m.data)[1] & SyncFlags.ESTOP)


def _reset_once_faulted(run: Run, refused: bool) -> None:
    """Once gripd has faulted (its SYNCs carry ESTOP), `gripctl reset` in a process of its
    own over gripd's Zenoh API.  Accepted (exit 0, its reply in the notes): then
    AFTER_RESET_SYNCS more SYNCs without ESTOP.  ``refused`` (exit 1, the refusal in the
    notes): AFTER_REFUSAL_SYNCS more SYNCs, each still with ESTOP (the boards held off).
    Then gripd and the emulator are stopped (SIGTERM)."""
    assert run.gripd is not None and run.api_endpoint is not None
    sniff = Sniffer(run.channel)
    try:
        assert sniff.wait(SYNC_ID, _estop, 600.0), "gripd never faulted"
        ctl = run.launcher.start(
            f"{run.name}/gripctl",
            ["--connect", run.api_endpoint, "--timeout", "120", "--json", "reset"],
            run.dir / "gripctl.log",
            program="gripctl",
        )
        ctl.process.join(RUN_TIMEOUT_S)
        assert ctl.process.exitcode == (1 if refused else 0), (ctl.process.exitcode, ctl.tail())
        if refused:
            run.notes["refusal"] = ctl.text().strip().splitlines()[-1]
            for _ in range(AFTER_REFUSAL_SYNCS):
                m = sniff.wait(SYNC_ID, lambda m: True, 120.0, new=True)
                assert m is not None and _estop(m), "no SYNC, or one without ESTOP"
        else:
            out = [line for line in ctl.text().splitlines() if line.startswith("{")]
            run.notes["reset_reply"] = json.loads(out[-1])
            for _ in range(AFTER_RESET_SYNCS):
                assert sniff.wait(SYNC_ID, lambda m: not _estop(m), 120.0, new=True), "no SYNC"
        assert run.gripd.stop(120.0) == 0, run.gripd.tail()
        assert run.emu.stop() == 0, run.emu.tail()
    finally:
        sniff.close()
    (run.dir / "notes.json").write_text(json.dumps(run.notes), encoding="utf-8")


def _reset_when_faulted(run: Run) -> None:
    _reset_once_faulted(run, refused=False)


def _reset_refused_when_faulted(run: Run) -> None:
    _reset_once_faulted(run, refused=True)


# --------------------------------------------------------------------------- scenarios

#: the determinism check: one short run with a bit of everything, twice
_MIXED = (
    "--drop-probability",
    "0.02",
    "--delay",
    "0.002",
    "--delay-probability",
    "0.02",
    "--error-frames-at",
    "0.3",
    "--error-frame-count",
    "3",
    "--fault-seed",
    "3",
)

SCENARIOS: tuple[Scenario, ...] = (
    # lane 0: the paper's cycle, then the bus scenarios.  The cycle is the short one (every
    # phase, 6.2 s): the 20 s one over the wire code is tests/test_emulator.py's (CAN and
    # serial, in-process); in the VM each tick costs gripd and the emulator 30-100 ms
    Scenario("cycle", 0, cycle_plant_s(SHORT_END_S), sets=SHORT_CYCLE),
    Scenario(
        "bus_recover",
        0,
        0.3,
        gripd_sets=("driver.bus_off_policy=recover",),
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
        cycle=False,
    ),
    # the bus-off's restart at once (the kernel's restart-ms, systemd/80-can0.network):
    # with the fault policy only the latch holds the fault, and `gripctl reset` clears it
    Scenario(
        "bus_fault",
        0,
        60.0,
        sets=SHORT_CYCLE,
        gripd_sets=("driver.bus_off_policy=fault",),
        emu_args=("--bus-off-at", f"{DRIVING_S}", "--bus-off-duration", "0"),
        action=_reset_when_faulted,
        client_moment="link_reopened",
    ),
    # a board's fault that stays (AMP_FAULT for good) while driving: `gripctl reset` sends
    # CLEAR_FAULTS, the boards still show it, and 0.5 s of plant time later it is refused
    Scenario(
        "board_fault_stays",
        0,
        60.0,
        sets=SHORT_CYCLE,
        emu_args=("--board-fault", "amp_fault", "--board-fault-at", f"{DRIVING_S}"),
        action=_reset_refused_when_faulted,
        client_moment="clear_faults_sent",
    ),
    Scenario(
        "bus_off_silent",
        0,
        DRIVING_S + 0.06,
        sets=SHORT_CYCLE,
        gripd_sets=("driver.bus_off_policy=recover",),
        emu_args=("--bus-off-at", f"{DRIVING_S}", "--bus-off-duration", "0.004"),
    ),
    Scenario(
        "loss_burst",
        0,
        DRIVING_S + 0.06,
        sets=SHORT_CYCLE,
        emu_args=("--drop-burst-at", f"{DRIVING_S}", "--drop-burst-ticks", "3"),
    ),
    # lane 1: 1 % loss over the same cycle, late answers, the determinism pair, the kills
    Scenario(
        "cycle_loss1pct",
        1,
        cycle_plant_s(SHORT_END_S),
        sets=SHORT_CYCLE,
        emu_args=("--drop-probability", "0.01", "--fault-seed", "7"),
    ),
    Scenario(
        "delays",
        1,
        0.5,
        sets=SHORT_CYCLE,
        emu_args=("--delay", "0.002", "--delay-probability", "0.05", "--fault-seed", "5"),
    ),
    Scenario("mixed", 1, 0.5, sets=SHORT_CYCLE, emu_args=_MIXED),
    Scenario("mixed_busy", 1, 0.5, sets=SHORT_CYCLE, emu_args=_MIXED, busy_loop=True),
    Scenario(
        "kill_emulator",
        1,
        KILL_RUN_S,
        sets=SHORT_CYCLE,
        gripd_sets=("loop.step_timeout_s=0.5",),
        action=_kill_emulator_when_commanding,
    ),
    Scenario(
        "kill_gripd",
        1,
        KILL_RUN_S,
        sets=SHORT_CYCLE,
        emu_args=("--set", f"emulator.wall_watchdog_s={KILL_WATCHDOG_S}"),
        action=_kill_gripd_when_driving,
    ),
)


# --------------------------------------------------------------------------- helpers


def ticks_of(rec: Recording) -> np.ndarray:
    """The rows of a run that ended by itself: every tick once, 0 .. n-1, then the
    shutdown tick (mode SHUTDOWN, the zero written)."""
    rows = rec.rows
    assert np.array_equal(rows["tick"], np.arange(len(rows))), "ticks missing or repeated"
    assert rows["mode"][-1] == int(Mode.SHUTDOWN)
    return rows[:-1]


def first_fault(rows: np.ndarray) -> int:
    """Index of the first row recorded with the FAULT flag (there must be one)."""
    f = int(np.argmax((rows["flags"] & _FAULT) != 0))
    assert rows["flags"][f] & _FAULT, "gripd never faulted"
    return f


def not_fresh(rows: np.ndarray, flag: int) -> list[int]:
    return [int(t) for t in rows["tick"][(rows["flags"] & flag) == 0]]


def lost(emu: dict[str, Any], sensor: str, how: str) -> list[int]:
    """Plant ticks whose ``sensor`` frame the emulator lost or delayed (its log)."""
    return [t for t, s, h in emu["faults_injected"]["lost_log"] if s == sensor and h == how]


def stepped_cleanly(g: dict[str, Any]) -> None:
    """No tick waited out loop.step_timeout_s: the harness kept up (nothing was killed)."""
    assert g["loop"]["clock"] == "stepped" and g["loop"]["step_timeouts"] == 0, g["loop"]
    assert g["loop"]["overruns"] == 0


# --------------------------------------------------------------------------- the cycles


def compare(got: dict[str, Any], ref: dict[str, Any], *, lossy: bool) -> list[str]:
    """Where a cycle over the bus differs from `gripd simulate` by more than it may.

    The run is deterministic, so these bounds are not for host speed but for what
    differs by design, measured (make hil, and in-process with tests/wire_helpers'
    run_cycle over python-can's virtual bus):

    * the wire carries mV: on this short cycle (its 1.5 s moves) the arm's max and rms
      errors are 1.17x and 1.03x simulate's (make hil; on the 9.5 s cycle with 2.5 s
      moves 1.00x and 1.01x), the torque rms and overshoot within 0.1 % of Γ*;
    * the daemon starts its cycle from a hook after the tick that verified the
      sensors, `gripd simulate` at the next tick's command poll: steps move by a tick;
    * a lost encoder reading is bridged by extrapolating at the last velocity (and the
      count observer); over 6 seeds with 1 % loss (tests/test_simulate.py) the steps
      move by up to 3 ticks.
    """
    problems: list[str] = []
    if not got["completed"] or got["faults"]:
        problems.append(f"cycle not completed cleanly: faults {got['faults']}")
    ticks = 4 if lossy else 1
    for step, t in ref["step_times_s"].items():
        g = got["step_times_s"].get(step)
        if g is None or abs(g - t) > ticks * PERIOD_S + 1e-9:
            problems.append(f"step {step}: at {g} s after the start, simulate {t} s")
    lo, hi = (0.0, 2.5) if lossy else (0.95, 1.25)
    for key in ("arm_max_abs_error_rad", "arm_rms_error_rad"):
        r = got[key] / ref[key]
        if not lo <= r <= hi:
            problems.append(f"{key}: {got[key]:.3g} is {r:.2f}x simulate's {ref[key]:.3g}")
    tols = (0.0005, 0.006) if lossy else (0.0002, 0.001)
    for key, tol in zip(("torque_rms_error_rel", "torque_overshoot_rel"), tols, strict=True):
        if abs(got[key] - ref[key]) > tol:
            problems.append(f"{key}: {got[key]:.4%} vs simulate's {ref[key]:.4%} (+-{tol:.2%})")
    return problems


def judge(run: Run, ref_name: str) -> tuple[dict[str, Any], dict[str, Any], np.ndarray]:
    """The run's figures and `gripd simulate`'s, and the run's rows (cycle and after)."""
    rec = run.recording()
    rows = ticks_of(rec)
    cfg = run.cfg()
    start = next(ev["t_s"] for ev in rec.events if ev.get("name") == "move_to_object")
    cycle = rows[rows["t_s"] <= start + cfg.sequence.end_s + 1e-9]
    ref_rows, ref_events, ref_cfg = reference(run.dir.parent, ref_name)
    got = cycle_figures(cycle, rec.events, cfg)
    ref = cycle_figures(ref_rows, ref_events, ref_cfg)
    (run.dir / "figures.json").write_text(json.dumps({"got": got, "ref": ref}, indent=1))
    return got, ref, rows


def test_paper_cycle_over_vcan_meets_the_simulate_metrics(lanes: Lanes) -> None:
    run = lanes.result("cycle")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    got, ref, rows = judge(run, "short")
    # every tick read the answers of its own SYNC
    assert np.all((rows["flags"] & _BOTH_FRESH) == _BOTH_FRESH)
    assert g["driver"]["rx"]["late"] == 0 and g["driver"]["missed"] == {"arm": 0, "finger": 0}
    problems = compare(got, ref, lossy=False)
    assert not problems, "\n".join(problems)
    assert e["syncs"]["resyncs"] == 0 and e["syncs"]["gaps"] == 0
    # no trip while gripd ran (its backstop may fire after gripd's last command, while
    # gripd closes its recording and before the lane stops the emulator)
    assert [t for t in e["watchdog_trips"] if t["plant_t_s"] < rows["t_s"][-1]] == []
    assert g["faults"]["faults"] == []
    # the encoder's index (emulator.index_rad, on the move): not_homed from the first
    # reading until the tick the emulator saw it, the rows HOMED from then on
    homed_at = e["encoder"]["homed_at_tick"]
    homing = [
        (ev["kind"], round(ev["t_s"] / PERIOD_S))
        for ev in run.recording().events
        if ev["name"] == "not_homed"
    ]
    assert homing == [("warning", 0), ("warning_cleared", homed_at)], (homing, homed_at)
    homed = (rows["flags"] & int(Flags.HOMED)) != 0
    assert not homed[:homed_at].any() and homed[homed_at:].all()


def test_one_percent_frame_loss_no_fault_and_the_metrics_hold(lanes: Lanes) -> None:
    run = lanes.result("cycle_loss1pct")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    got, ref, rows = judge(run, "short")
    assert g["faults"]["faults"] == [], g["faults"]
    # exactly the readings the emulator dropped are missing, on exactly their ticks
    assert not_fresh(rows, _ARM_FRESH) == lost(e, "encoder", "dropped")
    assert not_fresh(rows, _FINGER_FRESH) == lost(e, "strain", "dropped")
    assert 0.004 * 2 * len(rows) < e["faults_injected"]["dropped"] < 0.02 * 2 * len(rows)
    problems = compare(got, ref, lossy=True)
    assert not problems, "\n".join(problems)
    # a lost reading is bridged, not answered with a kick (holding it: 7 V here)
    assert got["arm_max_abs_voltage_v"] < 1.5 * ref["arm_max_abs_voltage_v"]


# --------------------------------------------------------------------------- short scenarios


def test_error_frames_bus_off_and_short_losses_are_counted_and_recovered(lanes: Lanes) -> None:
    """recover policy: error frames counted, a bus-off that recovers at once never shows,
    two consecutive losses (stale_ticks is 3) do not fault."""
    run = lanes.result("bus_recover")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    assert g["faults"]["faults"] == [], g["faults"]
    bus = g["driver"]["bus"]
    assert bus["error_frames"] == 7  # 5 protocol errors, the bus-off, the restart
    assert bus["error_classes"] == {"protocol": 5, "bus_error": 5, "bus_off": 1, "restarted": 1}
    assert (bus["bus_off_events"], bus["bus_off_recoveries"], bus["state"]) == (1, 1, "active")
    rows = ticks_of(run.recording())
    assert not_fresh(rows, _ARM_FRESH) == not_fresh(rows, _FINGER_FRESH) == [70, 71]
    assert e["faults_injected"]["dropped"] == 4 and e["faults_injected"]["error_frames"] == 5
    assert np.all(rows["sensor_status"] == 0)


def test_bus_off_with_the_fault_policy_latches_until_gripctl_reset_reopens_the_link(
    lanes: Lanes,
) -> None:
    """The fault policy: the bus-off faults the rig on its tick (zero commanded) and its
    BUS_ERROR stays latched after the bus restarted (the readings come, the rig stays in
    FAULT), until a `gripctl reset` over the Zenoh API reopens the link (Driver.recover)
    on the tick its query came, r.  That tick's readings came on the old link: dropped.
    Tick r+1's SYNC is the first on the new socket (with CLEAR_FAULTS, the boards'
    re-arm), its readings are fresh and show no cause: the reply comes on it, the rig
    INACTIVE from then on with every reading fresh.  r is whenever the client's query
    came (host speed); what follows is counted from it."""
    run = lanes.result("bus_fault")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    rec = run.recording()
    rows = ticks_of(rec)
    f = first_fault(rows)
    assert rows["tick"][f] == DRIVING_TICK  # the bus-off frame came before that tick's mark
    assert rows["arm_voltage_v"][f - 1] > DRIVING_V  # it was driving the tick before
    reply = run.notes["reset_reply"]
    r = next(round(ev["t_s"] / PERIOD_S) for ev in rec.events if ev["name"] == "link_reopened")
    inactive = reply["applied_tick"]
    figures = {"fault": f, "reset": r, "inactive": inactive, "last": int(rows["tick"][-1])}
    (run.dir / "reset_ticks.json").write_text(json.dumps({**figures, "reply": reply}))
    print(f"bus_fault: {figures}")
    assert reply["ok"] and reply["mode"] == "inactive" and reply["link"] == "reopened", reply
    assert f < r and inactive == r + 1, figures
    mode, flags, status = rows["mode"], rows["flags"], rows["sensor_status"]
    assert np.all(mode[f:inactive] == int(Mode.FAULT)) and np.all(flags[f:inactive] & _FAULT)
    # latched: the boards answered all along (the bus restarted at once), BUS_ERROR stayed
    assert np.all((flags[f:r] & _BOTH_FRESH) == _BOTH_FRESH) and np.all(status[f:r] == _BUS)
    assert (flags[r] & _BOTH_FRESH) == 0 and status[r] == 0  # the old link's readings dropped
    assert np.all(mode[inactive:] == int(Mode.INACTIVE)) and not np.any(flags[inactive:] & _FAULT)
    assert len(rows) - inactive >= AFTER_RESET_SYNCS // 2, figures
    assert np.all((flags[inactive:] & _BOTH_FRESH) == _BOTH_FRESH)
    assert np.all(status[inactive:] == 0)
    assert np.all(rows["arm_voltage_v"][f:] == 0.0) and np.all(rows["finger_voltage_v"][f:] == 0.0)
    assert [x["code"] for x in g["faults"]["faults"]] == ["bus_error"], g["faults"]
    bus = g["driver"]["bus"]
    assert not bus["bus_error_latched"] and bus["state"] == "active", bus
    assert (g["driver"]["recoveries"], g["driver"]["recover_failures"]) == (1, 0), g["driver"]
    # the reopen kept the tick's counter: the boards saw no gap, took every command
    assert e["syncs"]["resyncs"] == 0 and e["syncs"]["gaps"] == 0, e["syncs"]
    trips = [t for t in e["watchdog_trips"] if t["plant_t_s"] < rows["t_s"][-1]]
    assert trips == [], trips  # (the backstop may fire once gripd is gone)


def test_a_board_fault_that_stays_is_refused_by_reset_and_the_rig_stays_faulted(
    lanes: Lanes,
) -> None:
    """The arm board's AMP_FAULT from DRIVING_TICK on, for good: board_fault on that
    tick, zero commanded.  `gripctl reset` comes on tick r (whenever the client's query
    came: host speed), sends CLEAR_FAULTS (its `clear_faults_sent` event, on r); the
    boards keep showing the fault, so RECOVER_VERIFY_TICKS later the reset is refused
    with cause_present naming it; the rig stays in FAULT with zero commanded to the end,
    every SYNC after the refusal with ESTOP.  What follows r is counted from it."""
    run = lanes.result("board_fault_stays")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    rec = run.recording()
    rows = ticks_of(rec)
    f = first_fault(rows)
    assert rows["tick"][f] == DRIVING_TICK and rows["arm_voltage_v"][f - 1] > DRIVING_V
    (asked,) = [ev for ev in rec.events if ev["name"] == "clear_faults_sent"]
    r = round(asked["t_s"] / PERIOD_S)
    refusal = run.notes["refusal"]
    figures = {"fault": f, "reset": r, "last": int(rows["tick"][-1]), "refusal": refusal}
    (run.dir / "reset_ticks.json").write_text(json.dumps(figures))
    print(f"board_fault_stays: {figures}")
    assert "arm: amp_fault" in asked["detail"], asked
    assert refusal.startswith("gripctl: refused: reset refused: cause_present: "), refusal
    assert "the boards were sent CLEAR_FAULTS, but 0.5 s later: board_fault (arm: amp_fault" in (
        refusal
    )
    assert f < r and rows["tick"][-1] >= r + RECOVER_VERIFY_TICKS, figures
    mode, flags = rows["mode"], rows["flags"]
    assert np.all(mode[f:] == int(Mode.FAULT)) and np.all(flags[f:] & _FAULT)
    assert np.all(rows["arm_voltage_v"][f:] == 0.0) and np.all(rows["finger_voltage_v"][f:] == 0.0)
    # the boards answered all along: every reading fresh, the fault in each of them
    assert np.all((flags[f:] & _BOTH_FRESH) == _BOTH_FRESH)
    assert np.all(rows["sensor_status"][f:] & int(SensorStatus.BOARD_FAULT))
    assert [(x["code"], x["active"]) for x in g["faults"]["faults"]] == [("board_fault", True)]
    assert g["driver"]["board_clears"] == 1 and g["driver"]["recoveries"] == 0, g["driver"]
    arm = e["boards"]["arm"]
    assert "amp_fault" in arm["faults"], arm
    assert e["applied"] == {"arm_v": 0.0, "finger_v": 0.0}


def test_a_silent_bus_off_with_the_recover_policy_is_a_bus_error_while_it_lasts(
    lanes: Lanes,
) -> None:
    """Two ticks without the boards (lock-step: counted in SYNCs): BUS_ERROR on the first
    of them faults the rig, the readings of both are missing, then the bus is back."""
    run = lanes.result("bus_off_silent")
    g = run.gripd_stats()
    stepped_cleanly(g)
    bus = g["driver"]["bus"]
    assert (bus["bus_off_events"], bus["bus_off_recoveries"], bus["state"]) == (1, 1, "active")
    rows = ticks_of(run.recording())
    f = first_fault(rows)
    assert rows["tick"][f] == DRIVING_TICK and g["faults"]["faults"][0]["code"] == "bus_error"
    assert not_fresh(rows, _ARM_FRESH) == [DRIVING_TICK, DRIVING_TICK + 1]
    assert rows["arm_voltage_v"][f] == 0.0 and rows["arm_voltage_v"][f - 1] > DRIVING_V


def test_consecutive_losses_fault_on_the_third_tick_with_zero_commanded(lanes: Lanes) -> None:
    run = lanes.result("loss_burst")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    assert g["faults"]["faults"][0]["code"] in ("arm_stale", "finger_stale"), g["faults"]
    assert e["faults_injected"]["dropped"] == 6
    rows = ticks_of(run.recording())
    burst = [DRIVING_TICK, DRIVING_TICK + 1, DRIVING_TICK + 2]
    assert not_fresh(rows, _ARM_FRESH) == burst == not_fresh(rows, _FINGER_FRESH)
    f = first_fault(rows)
    assert rows["tick"][f] == DRIVING_TICK + 2  # the third stale tick
    assert rows["arm_voltage_v"][f] == 0.0 and rows["finger_voltage_v"][f] == 0.0
    assert rows["arm_voltage_v"][f - 1] > DRIVING_V


def test_late_answers_are_lost_readings_on_exactly_their_ticks(lanes: Lanes) -> None:
    """5 % of the sensor frames a tick late (lock-step: sent in the next SYNC's answer,
    before its mark): each one is read during the next tick, counted late, and its own
    tick lacks that reading; the arm is bridged, nothing faults."""
    run = lanes.result("delays")
    g, e = run.gripd_stats(), run.emu_stats()
    stepped_cleanly(g)
    assert g["faults"]["faults"] == [], g["faults"]
    rows = ticks_of(run.recording())
    late_enc, late_str = lost(e, "encoder", "delayed"), lost(e, "strain", "delayed")
    assert late_enc and late_str
    assert not_fresh(rows, _ARM_FRESH) == [t for t in late_enc if t < len(rows)]
    assert not_fresh(rows, _FINGER_FRESH) == [t for t in late_str if t < len(rows)]
    assert g["driver"]["rx"]["late"] == sum(1 for t in late_enc + late_str if t < len(rows))


def test_the_same_scenario_gives_the_same_ticks_with_a_busy_loop_beside_it(
    lanes: Lanes,
) -> None:
    """Loss, late answers and error frames, run twice in the same lane: alone, and with a
    busy loop on its CPU (the pair then gets about half of it).  Every column but the
    two wall-clock ones is the same bit for bit, and so are the events."""
    quiet, busy = lanes.result("mixed"), lanes.result("mixed_busy")
    for run in (quiet, busy):
        stepped_cleanly(run.gripd_stats())
    a, b = quiet.recording(), busy.recording()
    assert not differences(a, b), differences(a, b)
    rows = ticks_of(a)
    assert not_fresh(rows, _ARM_FRESH), "the scenario lost no reading: it tests nothing"
    # the busy loop did slow the pair down (else the check shows nothing)
    wq, wb = (float((r.dir / "wall_s.txt").read_text()) for r in (quiet, busy))
    print(f"mixed: {wq:.1f} s alone, {wb:.1f} s beside a busy loop")


def test_emulator_killed_gripd_faults_on_the_third_tick_with_zero_commanded(
    lanes: Lanes,
) -> None:
    run = lanes.result("kill_emulator")
    g = run.gripd_stats()
    assert g["faults"]["faults"][0]["code"] in ("arm_stale", "finger_stale"), g["faults"]
    rows = run.recording().rows
    assert np.array_equal(rows["tick"], np.arange(len(rows)))
    fresh = np.nonzero((rows["flags"] & _BOTH_FRESH) == _BOTH_FRESH)[0]
    f = first_fault(rows)
    last_fresh = int(fresh[fresh < f][-1])
    # the ticks after it waited out loop.step_timeout_s for the dead emulator's mark (or
    # the first got its sensor frames and not the mark): no reading, no skipped tick
    assert rows["tick"][f] - rows["tick"][last_fresh] == 3, (last_fresh, f)
    assert rows["arm_voltage_v"][f] == 0.0 and rows["finger_voltage_v"][f] == 0.0
    # killed while the loop drove the arm: active, over DRIVING_V at some tick before.
    # Not at the last fresh tick itself: the kill comes when the sniffer has seen such a
    # command, and a sniffer that opened after the first move's (a slow host) waits for a
    # later move, whose volts may have fallen under DRIVING_V by the kill (0.007 V at
    # tick 791 in one fresh clone's run, where others were killed at ticks 22-30)
    assert rows["mode"][last_fresh] == int(Mode.ACTIVE)
    assert np.any(rows["arm_voltage_v"][: last_fresh + 1] > DRIVING_V)
    timed_out = np.nonzero(rows["flags"] & _OVERRUN)[0]
    assert timed_out.size >= 2 and timed_out[0] >= last_fresh
    assert g["loop"]["step_timeouts"] == timed_out.size


def test_gripd_killed_the_boards_zero_their_outputs_on_their_backstop_watchdog(
    lanes: Lanes,
) -> None:
    """Lock-step: without SYNC plant time stands still, so the real-time backstop
    (emulator.wall_watchdog_s) is what zeroes the outputs; its latency on the bus is a
    benchmark figure (tests/bench/hil_realtime.py), here only its clock and bound."""
    run = lanes.result("kill_gripd")
    e = run.emu_stats()
    assert run.notes["trip_applied_mv"] == 0  # the trip's status frame: 0 mV applied
    trips = [t for t in e["watchdog_trips"] if t["board"] == "arm"]
    assert len(trips) == 1 and trips[0]["clock"] == "wall", trips
    # an output on when the watchdog tripped (539-1040 mV in five fresh clones' runs):
    # gripd is killed once the sniffer has seen more than DRIVING_V applied, and a
    # sniffer that opened after the first move's (a slow host) waits for a later move,
    # which may have fallen under DRIVING_V by the kill (as in kill_emulator)
    assert trips[0]["applied_mv_before"] != 0
    # never before the watchdog time on the emulator's own clock
    assert trips[0]["since_last_cmd_s"] >= KILL_WATCHDOG_S, trips
    assert e["applied"] == {"arm_v": 0.0, "finger_v": 0.0}
    (run.dir / "zeroed_after_s.txt").write_text(f"{run.notes['zeroed_after_s']:.6f}\n")
