"""Supervisor in process: lifecycle, commands, safety latch, tare, setpoints and deadman."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from gripd.commands import Request
from gripd.config import Config
from gripd.drivers.calibration import save_offset
from gripd.drivers.sim import SimDriver
from gripd.errors import OutputError
from gripd.ring import TickRing
from gripd.supervisor import Mode, Supervisor


class Rig:
    """A supervisor on the simulated driver, ticked by hand."""

    def __init__(self, overrides: dict[str, Any] | None = None) -> None:
        self.cfg = Config.model_validate(overrides or {})
        self.driver = SimDriver(self.cfg)
        self.driver.open()
        self.ring = TickRing.in_memory(1 << 16)
        self.sup = Supervisor(self.cfg, self.driver, self.ring, verify_ticks=3)
        self.k = 0
        self.replies: list[dict[str, Any]] = []

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.sup.tick(self.k)
            self.k += 1

    def cmd(self, verb: str, **args: Any) -> dict[str, Any]:
        """Queue a command, run the tick that applies it, return its reply."""
        got: list[dict[str, Any]] = []
        assert self.sup.commands.put(Request(verb, args, reply=got.append))
        self.tick()
        assert len(got) == 1, f"{verb}: {len(got)} replies"
        return got[0]

    def last_row(self) -> Any:
        rows, _, _ = self.ring.read_since(self.ring.written() - 1)
        return rows[-1]


@pytest.fixture
def rig() -> Rig:
    r = Rig()
    r.tick(3)
    assert r.sup.mode is Mode.INACTIVE
    return r


def test_sensors_must_verify_before_inactive() -> None:
    r = Rig({"driver": {"kind": "sim", "faults": {"freeze_arm_after_s": 0.0}}})
    r.tick(20)
    assert r.sup.mode is Mode.UNCONFIGURED
    assert r.cmd("activate")["error"]["code"] == "not_ready"
    assert r.driver.last_arm_voltage_v == 0.0


def test_activate_holds_where_the_arm_is_and_is_bumpless(rig: Rig) -> None:
    rep = rig.cmd("activate")
    assert rep["ok"] and rep["mode"] == "active" and rep["applied_tick"] == rig.k - 1
    rig.tick(5)
    assert abs(rig.last_row()["arm_voltage_v"]) < 0.05  # at rest, holding: no jump
    assert rig.cmd("activate")["note"] == "already active"
    assert rig.cmd("deactivate")["mode"] == "inactive"
    rig.tick()
    assert rig.last_row()["arm_voltage_v"] == 0.0


@pytest.mark.parametrize(
    ("verb", "args", "code"),
    [
        ("move", {"position_rad": 0.5, "duration_s": 1.0}, "not_active"),
        ("torque", {"torque_nm": 0.01}, "not_active"),
        ("grasp", {}, "not_active"),
        ("release", {}, "not_active"),
        ("setpoint", {"arm_position_rad": 0.1}, "not_active"),
        ("warp", {}, "unknown_verb"),
    ],
)
def test_commands_refused_when_inactive(
    rig: Rig, verb: str, args: dict[str, Any], code: str
) -> None:
    rep = rig.cmd(verb, **args)
    assert rep == {"ok": False, "error": {"code": code, "message": rep["error"]["message"]}}
    assert rep["error"]["message"]


@pytest.mark.parametrize(
    ("args", "code"),
    [
        ({"position_rad": 5.0, "duration_s": 1.0}, "out_of_range"),
        ({"position_rad": float("nan"), "duration_s": 1.0}, "bad_argument"),
        ({"position_rad": "far", "duration_s": 1.0}, "bad_argument"),
        ({"position_rad": True, "duration_s": 1.0}, "bad_argument"),
        ({"position_rad": 0.5}, "bad_argument"),
        ({"position_rad": 0.5, "duration_s": 1.0, "speed": 3}, "bad_argument"),
        ({"position_rad": 0.5, "duration_s": 0.0}, "out_of_range"),
    ],
)
def test_move_arguments_are_checked(rig: Rig, args: dict[str, Any], code: str) -> None:
    rig.cmd("activate")
    assert rig.cmd("move", **args)["error"]["code"] == code


def test_move_is_applied_on_the_next_tick_and_tracked(rig: Rig) -> None:
    rig.cmd("activate")
    rep = rig.cmd("move", position_rad=0.3, duration_s=0.5)
    assert rep["ok"] and rep["to_rad"] == 0.3 and rep["applied_t_s"] == rep["applied_tick"] * 0.002
    rig.tick(400)
    row = rig.last_row()
    assert row["arm_reference_rad"] == pytest.approx(0.3)
    assert abs(row["arm_position_rad"] - 0.3) < 2e-3


def test_grasp_runs_and_refuses_a_second_one(rig: Rig) -> None:
    rig.cmd("activate")
    assert rig.cmd("grasp")["step"] == "move_to_object"
    assert rig.cmd("grasp")["error"]["code"] == "busy"
    assert rig.cmd("move", position_rad=0.1, duration_s=1.0)["error"]["code"] == "busy"
    assert rig.cmd("tare")["error"]["code"] in ("moving", "in_contact")


def test_fault_latches_zero_and_reset_needs_the_cause_gone(rig: Rig) -> None:
    rig.cmd("activate")
    rig.cmd("move", position_rad=0.5, duration_s=1.0)
    rig.tick(100)
    assert rig.last_row()["arm_voltage_v"] != 0.0
    rig.driver.faults.bridge_fault = "open"
    rig.tick()
    assert rig.sup.mode is Mode.FAULT and "bridge_open" in rig.sup.faults.active
    assert rig.last_row()["arm_voltage_v"] == 0.0 and rig.last_row()["finger_voltage_v"] == 0.0
    assert rig.cmd("activate")["error"]["code"] == "faulted"
    rep = rig.cmd("reset")
    assert rep["error"]["code"] == "cause_present" and "bridge_open" in rep["error"]["message"]
    rig.driver.faults.bridge_fault = None
    rig.tick()
    assert rig.cmd("reset")["mode"] == "inactive"
    assert rig.sup.faults.active == []


def test_estop_zeroes_on_its_tick_and_only_reset_clears_it(rig: Rig) -> None:
    rig.cmd("activate")
    rig.cmd("move", position_rad=0.5, duration_s=1.0)
    rig.tick(100)
    rep = rig.cmd("estop")
    assert rep["ok"]
    row = rig.last_row()
    assert row["tick"] == rep["applied_tick"]
    assert row["arm_voltage_v"] == 0.0 and row["finger_voltage_v"] == 0.0
    assert rig.driver.last_arm_voltage_v == 0.0
    rig.tick(50)
    assert rig.sup.mode is Mode.FAULT
    assert rig.cmd("reset")["ok"] and rig.sup.mode is Mode.INACTIVE


def test_driver_write_failure_faults_with_outputs_zero(rig: Rig) -> None:
    rig.cmd("activate")
    rig.driver.faults.write_fail_after_s = 0.0
    rig.tick()
    assert rig.sup.mode is Mode.FAULT and "driver_io" in rig.sup.faults.active
    assert rig.sup.core.arm_voltage_v == 0.0


def test_tare_averages_and_applies_the_offset_in_memory_only(tmp_path: Path) -> None:
    calib = tmp_path / "calib.json"
    r = Rig(
        {
            "driver": {"kind": "sim", "calibration": {"file": str(calib)}},
            "sim": {"bridge": {"offset_v": 0.05, "noise_v": 0.0}},
        }
    )
    r.tick(3)
    before = r.sup.last_meas.finger_torque_nm
    assert before > 1e-3  # the amplifier offset reads as torque
    got: list[dict[str, Any]] = []
    r.sup.commands.put(Request("tare", {"ticks": 20}, reply=got.append))
    r.tick(25)
    assert len(got) == 1 and got[0]["ok"] and got[0]["samples"] == 20
    r.tick()
    assert abs(r.sup.last_meas.finger_torque_nm) < 1e-6
    # the control thread writes no file: saving is the I/O process's (test_control_thread)
    assert not calib.exists() and "saved" not in got[0]


def test_the_saved_offset_is_written_atomically_and_read_back_at_open(tmp_path: Path) -> None:
    calib = tmp_path / "sub" / "calib.json"
    cfg = Config.model_validate({"driver": {"kind": "sim", "calibration": {"file": str(calib)}}})
    save_offset(calib, 123.5, 1e-6)
    assert json.loads(calib.read_text())["offset_counts"] == 123.5
    assert not list(calib.parent.glob(".*.part"))  # no temporary file left behind
    d = SimDriver(cfg)
    d.open()
    assert d.calibration.offset_counts == 123.5
    with pytest.raises(OutputError, match="cannot save calibration"):
        save_offset(calib / "not-a-dir" / "x.json", 1.0, 1.0)


def test_setpoints_track_and_the_deadman_holds(rig: Rig) -> None:
    rig.cmd("activate")
    for i in range(20):
        assert rig.cmd("setpoint", arm_position_rad=0.001 * i)["ok"]
    assert rig.sup.core.arm_ref.value == pytest.approx(0.019)
    rig.cmd("setpoint", torque_nm=0.0)
    deadman_ticks = int(rig.cfg.safety.deadman_s / 0.002)
    rig.tick(deadman_ticks + 2)
    assert rig.sup.mode is Mode.ACTIVE
    assert rig.sup.core.finger_mode.name == "OFF"
    assert any(e["name"] == "deadman" for e in rig.sup.events)
    assert rig.sup.core.arm_ref.value == pytest.approx(0.019)


def test_deadman_can_fault_instead() -> None:
    r = Rig({"safety": {"deadman_action": "fault", "deadman_s": 0.05}})
    r.tick(3)
    r.cmd("activate")
    r.cmd("setpoint", arm_position_rad=0.0)
    r.tick(40)
    assert r.sup.mode is Mode.FAULT and "deadman" in r.sup.faults.active


def test_sequence_fault_no_object_latches(tmp_path: Path) -> None:
    r = Rig(
        {
            "sim": {"object": {"present": False}},
            "sequence": {
                "object_position_rad": 0.1,
                "move_duration_s": 0.3,
                "approach_timeout_s": 0.2,
            },
        }
    )
    r.tick(3)
    r.cmd("activate")
    r.cmd("grasp")
    r.tick(400)
    assert r.sup.mode is Mode.FAULT and "no_object" in r.sup.faults.active
    assert r.last_row()["finger_voltage_v"] == 0.0
