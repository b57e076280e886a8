"""The arm encoder's homing as gripd shows it: `state`/`status` `arm.homed`, the rows'
HOMED flag, and the warning `not_homed` (docs/api.md, "`state`").

The boards' ENCODER says NOT_HOMED until the encoder has seen its index since power-up
(the emulator: until the arm has reached `emulator.index_rad`).  gripd raises the
warning on the first reading that says so and clears it on the first that does not,
an event each way; nothing is refused (`activate` and moves work unhomed, positions
counting from the power-up position).  Over the wire first (`gripd run` against
`gripd emulate --pty`, two processes, the client over Zenoh), then tick by tick with
gripd's driver and supervisor against the emulator in a thread (CAN and serial).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gripd.api.client import Client
from gripd.drivers.sim import SimDriver
from gripd.faults import CODES
from gripd.recording import read_recording
from gripd.ring import Flags
from gripd.simulate import supervise
from gripd.supervisor import Mode
from tests.api_helpers import wait_until
from tests.wire_helpers import (
    BOARD_PAIRS,
    SteppedRig,
    load_cfg,
    rig_over_a_pty,
    stepped_rig,
)

RIG = "homing"
_HOMED = int(Flags.HOMED)
PERIOD_S = 0.002


def homing_events(events: list[dict[str, Any]]) -> list[tuple[str, int]]:
    """The not_homed warning's events: (kind, tick)."""
    return [
        (ev["kind"], round(ev["t_s"] / PERIOD_S))
        for ev in events
        if ev["kind"].startswith("warning") and ev["name"] == "not_homed"
    ]


# --------------------------------------------------------------------------- two processes


def status(c: Client) -> dict[str, Any]:
    return dict(c.call(RIG, "status"))


def test_not_homed_is_a_warning_until_the_arm_crosses_the_index(tmp_path: Path) -> None:
    """The arm starts at 0, the index is at 0.1 rad (the emulator's default): `status`
    says `arm.homed` false with the warning `not_homed`; `activate` is not refused, and
    a move to 0.2 rad crosses the index: homed, the warning cleared on the tick the
    emulator saw the index (its stats), the rows flagged HOMED from that tick on."""
    with rig_over_a_pty(tmp_path, RIG) as (d, c, stats):
        st = wait_until(lambda: (s := status(c))["mode"] == "inactive" and s, "sensors verified")
        assert st["arm"]["homed"] is False and st["warnings"] == ["not_homed"], st
        record = next(r for r in c.call(RIG, "faults")["warning_records"])
        assert record["code"] == "not_homed" and record["cause"] == CODES["not_homed"].cause
        assert c.call(RIG, "activate")["mode"] == "active"  # a warning refuses nothing
        assert c.call(RIG, "move", {"position_rad": 0.2, "duration_s": 0.3})["ok"]
        st = wait_until(lambda: (s := status(c))["arm"]["homed"] and s, "the index")
        assert st["warnings"] == [] and st["mode"] == "active", st
        print(f"homed: {st['arm']}")
        assert c.call(RIG, "deactivate")["mode"] == "inactive"
    rec = read_recording(d.out / "recording.mcap")
    homed_at = stats["emulator"]["encoder"]["homed_at_tick"]
    assert homing_events(rec.events) == [("warning", 0), ("warning_cleared", homed_at)]
    rows = rec.rows
    homed = (rows["flags"] & _HOMED) != 0
    assert not homed[rows["tick"] < homed_at].any() and homed[rows["tick"] >= homed_at].all()
    # the index moves nothing: the position goes on from the power-up position
    i = int(np.flatnonzero(rows["tick"] == homed_at)[0])
    assert abs(rows["arm_position_rad"][i] - rows["arm_position_rad"][i - 1]) < 0.01
    assert 0.1 <= rows["arm_position_rad"][i] < 0.11, rows["arm_position_rad"][i - 1 : i + 1]
    warnings = stats["gripd"]["faults"]["warning_records"]
    assert [(w["code"], w["active"]) for w in warnings] == [("not_homed", False)], warnings


# --------------------------------------------------------------------------- in-process


def flags_homed(rig: SteppedRig) -> np.ndarray:
    rows, _, _ = rig.ring.read_since(0)
    return np.asarray((rows["flags"] & _HOMED) != 0)


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_the_warning_is_raised_on_the_first_reading_and_cleared_on_the_index_tick(
    pair: Any,
) -> None:
    with stepped_rig(pair, "emulator.index_rad=0.01") as rig:
        sup = rig.sup
        assert sup.faults.warnings == ["not_homed"] and sup.mode is Mode.INACTIVE
        assert not sup.last_meas.arm_homed and not flags_homed(rig).any()
        rig.send("activate")
        rig.send("move", position_rad=0.05, duration_s=0.1)
        rig.until(lambda: sup.last_meas.arm_homed)
        homed_at = rig.emu.homed_at_tick
        assert homed_at == rig.k - 1, (homed_at, rig.k)  # the tick that read it
        assert sup.faults.warnings == [] and sup.mode is Mode.ACTIVE
        rig.tick(5)
        assert homing_events(rig.events) == [("warning", 0), ("warning_cleared", homed_at)]
        homed = flags_homed(rig)
        assert not homed[:homed_at].any() and homed[homed_at:].all()
        assert [r["ok"] for r in rig.replies] == [True, True]


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_at_the_index_from_power_up_no_warning(pair: Any) -> None:
    with stepped_rig(pair, "emulator.index_rad=0.0") as rig:
        rig.tick(3)
        assert rig.sup.faults.warnings == [] and homing_events(rig.events) == []
        assert flags_homed(rig).all()


def test_the_simulated_rig_is_homed() -> None:
    """The sim driver knows its absolute position: every row HOMED, never the warning."""
    cfg = load_cfg()
    driver = SimDriver(cfg)
    sup, ring, events = supervise(cfg, driver, 64)
    driver.open()
    for k in range(20):
        sup.tick(k)
    rows, _, _ = ring.read_since(0)
    assert np.all(rows["flags"] & _HOMED) and sup.mode is Mode.INACTIVE
    assert homing_events(events) == [] and sup.faults.warnings == []
