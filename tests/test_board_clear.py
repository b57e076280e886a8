"""A board's latched fault cleared by `reset`, no restart (docs/api.md, "`reset` after a
board fault").

A board that rejected a command outside its range latches CMD_OUT_OF_RANGE, which only
CLEAR_FAULTS clears; gripd faults (`board_fault`) and sends ESTOP in every SYNC.  `reset`
sends the boards CLEAR_FAULTS (with ESTOP: they stay off until the re-arm) and answers
once a status of each faulted board received after that SYNC shows no fault; a fault the
board does not clear (AMP_FAULT) is refused with `cause_present` naming it.

Over the wire first: `gripd run` (serial driver, stepped clock, the API) and `gripd
emulate --pty` (lock-step), two processes, the client over Zenoh.  Then gripd's driver
and supervisor against the emulator in a thread (CAN and serial), tick by tick.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from gripd.api.client import Client
from gripd.config import SerialDriverConfig
from gripd.drivers.base import Command, SensorStatus
from gripd.drivers.boards import TX_BUSY, TX_OK, BoardDriver
from gripd.drivers.protocol import (
    ARM_STATUS_ID,
    FINGER_STATUS_ID,
    PROTOCOL_VERSION,
    SYNC_ID,
    BoardFault,
    SyncFlags,
    decode_sync,
    encode_arm_status,
)
from gripd.recording import read_recording
from gripd.supervisor import Mode
from tests.api_helpers import wait_until
from tests.wire_helpers import (
    BOARD_PAIRS,
    SteppedRig,
    can_pair,
    load_cfg,
    rig_over_a_pty,
    stepped_rig,
)

RIG = "boards"
#: the finger board of these rigs takes at most 0.1 V: a release at 0.2 V is rejected
NARROW = "0.1"
_OUT_OF_RANGE = int(BoardFault.CMD_OUT_OF_RANGE)
_ESTOP_ACTIVE = int(BoardFault.ESTOP_ACTIVE)
_BOARD_FAULT = int(SensorStatus.BOARD_FAULT)
_CLEAR_SYNC = int(SyncFlags.CLEAR_FAULTS)
_ESTOP_SYNC = int(SyncFlags.ESTOP)
#: reset's wait for the readings after the clear: 0.5 s of 2 ms ticks
VERIFY_TICKS = 250


# --------------------------------------------------------------------------- two processes


def mode_is(c: Client, mode: str) -> dict[str, Any] | None:
    st = c.call(RIG, "status")
    return dict(st) if st["mode"] == mode else None


def test_a_rejected_command_is_cleared_by_reset_without_a_restart(tmp_path: Path) -> None:
    """The finger board rejects a 0.2 V release (its range 0.1 V): board_fault.  reset
    sends CLEAR_FAULTS, the rig is inactive on the next tick, and activate drives the
    boards again (a release inside the range is applied)."""
    with rig_over_a_pty(tmp_path, RIG, "--finger-range", NARROW) as (d, c, stats):
        wait_until(lambda: mode_is(c, "inactive"), "sensors verified")
        assert c.call(RIG, "activate")["mode"] == "active"
        assert c.call(RIG, "release", {"voltage_v": -0.2, "duration_s": 0.5})["ok"]
        st = wait_until(lambda: mode_is(c, "fault"), "the board's fault")
        assert st["faults"] == ["board_fault"], st
        reply = c.call(RIG, "reset")
        assert reply["ok"] and reply["mode"] == "inactive", reply
        assert reply["boards"] == "cleared", reply
        assert c.call(RIG, "status")["faults"] == []
        assert c.call(RIG, "activate")["mode"] == "active"
        rel = c.call(RIG, "release", {"voltage_v": -0.05, "duration_s": 0.05})
        assert rel["ok"], rel
        wait_until(lambda: c.call(RIG, "status")["t_s"] > rel["until_s"], "the release ended")
        assert c.call(RIG, "status")["mode"] == "active"
        assert c.call(RIG, "deactivate")["mode"] == "inactive"
    g, e = stats["gripd"], stats["emulator"]
    finger = e["boards"]["finger"]
    assert finger["commands_out_of_range"] == 1, finger
    assert finger["max_abs_applied_mv"] == 50, finger  # the second release: applied
    assert "cmd_out_of_range" not in finger["faults"], finger
    assert [f["code"] for f in g["faults"]["faults"]] == ["board_fault"], g["faults"]
    assert g["driver"]["board_clears"] == 1 and g["driver"]["recoveries"] == 0, g["driver"]
    # on the stepped clock: the clear goes out in the SYNC after the reset's tick, and the
    # board's status at once answers it before that tick's readings: inactive on it
    events = read_recording(d.out / "recording.mcap").events
    (asked,) = [ev for ev in events if ev["name"] == "clear_faults_sent"]
    period_s = 0.002
    print(f"cleared: {asked['detail']} at tick {round(asked['t_s'] / period_s)}; {reply}")
    assert "finger: cmd_out_of_range" in asked["detail"], asked
    assert round(asked["t_s"] / period_s) + 1 == reply["applied_tick"], (asked, reply)


def test_a_fault_the_boards_do_not_clear_is_still_refused(tmp_path: Path) -> None:
    """The arm board's amplifier faults for good (AMP_FAULT, 0.1 s of plant time in):
    reset sends CLEAR_FAULTS, the boards answer with the fault still there, and 0.5 s
    later the reset is refused with cause_present naming it; the rig stays in fault."""
    with rig_over_a_pty(tmp_path, RIG, "--board-fault", "amp_fault", "--board-fault-at", "0.1") as (
        _d,
        c,
        stats,
    ):
        st = wait_until(lambda: mode_is(c, "fault"), "the amplifier's fault")
        assert st["faults"] == ["board_fault"], st
        reply = c.call(RIG, "reset")
        assert reply["error"]["code"] == "cause_present", reply
        message = reply["error"]["message"]
        print(f"refused: {reply}")
        assert message.startswith("the boards were sent CLEAR_FAULTS, but 0.5 s later: "), message
        assert "board_fault (arm: amp_fault" in message, message
        st = c.call(RIG, "status")
        assert st["mode"] == "fault" and st["faults"] == ["board_fault"], st
    arm = stats["emulator"]["boards"]["arm"]
    assert "amp_fault" in arm["faults"], arm


#: test_overtemp_refused_while_hot_cleared_once_cool: the arm board hot from 0.1 s for
#: this long (plant time, which the stepped loop's 2 ms floor keeps from running ahead
#: of the wall clock): the client's first reset, sent as soon as it sees the fault, must
#: come within it, less the 0.5 s its refusal waits (a harness bound, like
#: api_helpers.REPLY_TIMEOUT_S: 5 s leaves a busy or slow host's client 4.5 s)
HOT_S = 5.0


def test_overtemp_refused_while_hot_cleared_once_cool(tmp_path: Path) -> None:
    """OVERTEMP latched on the arm board from 0.1 s for HOT_S (plant time): a reset while
    hot sends CLEAR_FAULTS, the board stays hot, and 0.5 s later the reset is refused
    naming it; once cool (the status's t_s past it), the next reset's clear clears the
    latch: inactive, and activate drives the boards again."""
    cool_s = 0.1 + HOT_S
    with rig_over_a_pty(
        tmp_path,
        RIG,
        *("--board-fault", "overtemp", "--board-fault-at", "0.1"),
        *("--board-fault-duration", f"{HOT_S:g}"),
    ) as (d, c, stats):
        st = wait_until(lambda: mode_is(c, "fault"), "the board's over-temperature")
        assert st["faults"] == ["board_fault"], st
        hot = c.call(RIG, "reset")
        print(f"while hot: {hot}")
        assert hot["error"]["code"] == "cause_present", f"the reset came once cool? {hot}"
        assert "board_fault (arm: overtemp" in hot["error"]["message"], hot
        assert c.call(RIG, "status")["mode"] == "fault"
        wait_until(lambda: c.call(RIG, "status")["t_s"] > cool_s, "the board cooled")
        cool = c.call(RIG, "reset")
        print(f"once cool: {cool}")
        assert cool["ok"] and cool["boards"] == "cleared" and cool["mode"] == "inactive", cool
        assert c.call(RIG, "activate")["mode"] == "active"
        assert c.call(RIG, "deactivate")["mode"] == "inactive"
    events = read_recording(d.out / "recording.mcap").events
    asked = [ev["t_s"] for ev in events if ev["name"] == "clear_faults_sent"]
    assert len(asked) == 2 and asked[0] < cool_s < asked[1], asked
    assert stats["gripd"]["driver"]["board_clears"] == 2, stats["gripd"]["driver"]
    arm = stats["emulator"]["boards"]["arm"]
    assert "overtemp" not in arm["faults"], arm


# --------------------------------------------------------------------------- in-process


def faulted_by_a_rejected_release(rig: SteppedRig) -> int:
    """Active, a release beyond the finger board's range: the tick it faults on."""
    rig.send("activate")
    rig.send("release", voltage_v=-0.2, duration_s=0.5)
    release = rig.k
    rig.until(lambda: rig.sup.mode is Mode.FAULT)
    # the command of the release's tick is rejected; its status precedes the next answer
    assert rig.k - 1 == release + 1 and rig.sup.faults.active == ["board_fault"]
    assert [r["ok"] for r in rig.replies] == [True, True]
    rig.replies.clear()
    return rig.k - 1


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_reset_clears_the_latch_with_estop_and_rearms_the_tick_after(pair: Any) -> None:
    with stepped_rig(pair, f"emulator.faults.finger_range_v={NARROW}") as rig:
        emu, sup = rig.emu, rig.sup
        faulted_by_a_rejected_release(rig)
        rig.tick(5)
        assert emu.finger.faults & _OUT_OF_RANGE and emu.finger.faults & _ESTOP_ACTIVE
        rig.send("reset")
        reset = rig.k
        rig.tick()  # the reset's tick: the clear is asked, not sent yet
        assert not rig.replies and sup.mode is Mode.FAULT
        assert emu.finger.faults & _OUT_OF_RANGE
        rig.tick()  # its SYNC: CLEAR_FAULTS with ESTOP; the status at once shows no fault
        (reply,) = rig.replies
        assert reply["ok"] and reply["boards"] == "cleared" and reply["mode"] == "inactive"
        assert reply["applied_tick"] == reset + 1
        assert not emu.finger.faults & _OUT_OF_RANGE
        assert emu.finger.faults & _ESTOP_ACTIVE  # still stopped: ESTOP came with the clear
        rig.tick()  # the first SYNC after the reset: CLEAR_FAULTS without ESTOP, the re-arm
        assert not emu.finger.faults & _ESTOP_ACTIVE
        rig.send("activate")
        rig.send("release", voltage_v=-0.05, duration_s=0.05)
        rig.tick(3)
        assert sup.mode is Mode.ACTIVE and emu.finger.applied_mv == -50
        assert emu.finger.out_of_range == 1 and emu.finger.watchdog_trips == 0
        h = rig.driver.health()
        assert h["board_clears"] == 1 and h["clear_waiting"] == []


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_a_status_received_before_the_clear_went_out_is_no_answer(pair: Any) -> None:
    """After the reset asked for the clear and before its SYNC, a status showing no
    fault arrives (one the board sent earlier): BOARD_FAULT holds.  The boards' AMP_FAULT
    does not clear, so no status answers the clear (no change of FAULTS, the status
    period is 10 s here) and the reset is refused 0.5 s later."""
    with stepped_rig(
        pair,
        "emulator.faults.board_fault=amp_fault",
        "emulator.faults.board_fault_board=finger",
        "emulator.faults.board_fault_at_s=0.1",
    ) as rig:
        sup, driver = rig.sup, rig.driver
        rig.until(lambda: sup.mode is Mode.FAULT)
        assert sup.faults.active == ["board_fault"] and rig.emu.finger.faults & BoardFault.AMP_FAULT
        rig.send("reset")
        rig.tick()  # the clear asked
        old = encode_arm_status(0, 0, 0, 0, PROTOCOL_VERSION, 0x0100)
        rig.peer.inject(driver, FINGER_STATUS_ID, old)
        assert driver.finger_board.faults == 0  # taken: it says nothing is wrong ...
        ticks = rig.until(lambda: bool(rig.replies), VERIFY_TICKS + 5)
        (reply,) = rig.replies  # ... and yet it answered nothing
        assert reply["error"]["code"] == "cause_present", reply
        assert reply["error"]["message"] == (
            "the boards were sent CLEAR_FAULTS, but 0.5 s later: "
            "board_fault (finger: no status since the clear)"
        )
        assert ticks == VERIFY_TICKS - 1 and sup.mode is Mode.FAULT
        assert sup.last_meas.status & _BOARD_FAULT
        assert driver.health()["clear_waiting"] == ["finger"]


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_overtemp_is_cleared_by_a_reset_once_cool(pair: Any) -> None:
    """OVERTEMP from 0.1 s for 0.05 s (plant time), latched: a reset while hot is refused
    0.5 s later (the clear changes nothing, so no status answers it); by then it is cool,
    and the next reset's clear clears it: inactive on the tick after."""
    with stepped_rig(
        pair,
        "emulator.faults.board_fault=overtemp",
        "emulator.faults.board_fault_at_s=0.1",
        "emulator.faults.board_fault_s=0.05",
    ) as rig:
        sup, emu = rig.sup, rig.emu
        rig.until(lambda: sup.mode is Mode.FAULT)
        assert emu.arm.cause and emu.arm.faults & BoardFault.OVERTEMP
        rig.send("reset")
        rig.until(lambda: bool(rig.replies), VERIFY_TICKS + 5)
        assert rig.replies[-1]["error"]["code"] == "cause_present", rig.replies
        assert (
            "board_fault (arm: overtemp, no status since the clear)"
            in (rig.replies[-1]["error"]["message"])
        )
        assert not emu.arm.cause and emu.arm.faults & BoardFault.OVERTEMP  # cool, latched
        rig.send("reset")
        reset = rig.k
        rig.tick(2)
        reply = rig.replies[-1]
        assert reply["ok"] and reply["boards"] == "cleared" and reply["applied_tick"] == reset + 1
        assert not emu.arm.faults & BoardFault.OVERTEMP and sup.faults.active == []


@pytest.mark.parametrize("pair", BOARD_PAIRS, ids=["can", "serial"])
def test_a_new_fault_while_the_clear_is_checked_is_not_cleared(pair: Any) -> None:
    with stepped_rig(pair, f"emulator.faults.finger_range_v={NARROW}") as rig:
        faulted_by_a_rejected_release(rig)
        rig.send("reset")
        rig.send("estop")  # on the same tick, after the reset
        rig.tick()
        assert rig.replies[0]["error"]["code"] == "faulted", rig.replies
        assert rig.replies[0]["error"]["message"] == (
            "reset aborted: estop raised after the boards were sent CLEAR_FAULTS"
        )
        rig.tick(3)
        assert rig.sup.mode is Mode.FAULT and "estop" in rig.sup.faults.active


def test_a_fault_whose_cause_goes_while_the_reset_waits_is_cleared() -> None:
    """AMP_FAULT from 0.1 s to 0.3 s of plant time: the reset's CLEAR_FAULTS does not
    clear it, but once its cause is gone the board says so at once (its FAULTS changed),
    within the reset's 0.5 s: the reset succeeds then."""
    with stepped_rig(
        can_pair,
        "emulator.faults.board_fault=amp_fault",
        "emulator.faults.board_fault_at_s=0.1",
        "emulator.faults.board_fault_s=0.2",
    ) as rig:
        emu = rig.emu
        rig.until(lambda: rig.sup.mode is Mode.FAULT)
        amp = int(BoardFault.AMP_FAULT)
        assert emu.arm.faults & amp and emu.arm.applied_mv == 0
        rig.send("reset")  # CLEAR_FAULTS while the amplifier's input is on: it stays
        rig.tick(2)
        assert emu.arm.faults & amp
        assert not rig.replies
        gone = rig.k + rig.until(lambda: not emu.arm.faults & amp)  # with its cause
        assert emu.rig.t_s == pytest.approx(0.3, abs=0.003)
        (reply,) = rig.replies  # on that tick: the status at once answered the clear
        assert reply["ok"] and reply["boards"] == "cleared", reply
        assert reply["applied_tick"] == gone - 1 and rig.sup.mode is Mode.INACTIVE


class Wire(BoardDriver[SerialDriverConfig]):
    """The board protocol on no link: what it sends is kept, what it receives is fed by
    the test; ``result`` is what each send returns."""

    kind = "test"
    config_type = SerialDriverConfig

    def __init__(self) -> None:
        super().__init__(load_cfg("driver.kind=serial", "driver.port=/dev/null"))
        self.sent: list[tuple[int, bytes]] = []
        self.inbox: list[tuple[int, bytes]] = []
        self.result = TX_OK

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _send(self, arbitration_id: int, data: bytes) -> int:
        if self.result == TX_OK:
            self.sent.append((arbitration_id, data))
        return self.result

    def _receive(self) -> None:
        for arbitration_id, data in self.inbox:
            self._on_frame(arbitration_id, data, 0.0)
        self.inbox.clear()

    def _wait_rx(self, timeout_s: float) -> None:
        pass

    def sync_flags(self) -> list[int]:
        """The flags of every SYNC sent."""
        return [decode_sync(data)[1] for i, data in self.sent if i == SYNC_ID]


def test_a_clear_refused_by_a_full_queue_goes_out_in_the_next_sync() -> None:
    """The SYNC that was to carry the clear is refused (a full transmit queue, then a
    tick backed off): the clear goes out in the next SYNC sent, and only a status after
    that one answers it."""
    d = Wire()
    d.open()
    faulted = encode_arm_status(0, _OUT_OF_RANGE, 0, 0, PROTOCOL_VERSION, 0x0100)
    clean = encode_arm_status(0, 0, 1, 0, PROTOCOL_VERSION, 0x0100)
    estop = Command(estop=True)
    d.sync(0)
    d.inbox.append((ARM_STATUS_ID, faulted))
    assert d.read().status & _BOARD_FAULT
    d.write(estop)
    assert d.clear_faults() is None
    d.result = TX_BUSY  # the next SYNC refused: the clear did not go out ...
    d.sync(1)
    d.inbox.append((ARM_STATUS_ID, clean))  # ... so this is no answer to it
    assert d.read().status & _BOARD_FAULT
    d.write(estop)
    d.result = TX_OK
    d.sync(2)  # backing off: skipped
    d.write(estop)
    assert d.health()["clear_waiting"] == ["arm"] and d.sync_flags() == [_CLEAR_SYNC]
    d.sync(3)  # the clear, with ESTOP
    assert d.sync_flags()[-1] == _CLEAR_SYNC | _ESTOP_SYNC
    assert d.read().status & _BOARD_FAULT  # no status since
    d.write(estop)
    d.sync(4)
    d.inbox.append((ARM_STATUS_ID, clean))
    assert not d.read().status & _BOARD_FAULT and d.health()["clear_waiting"] == []
    assert d.sync_flags()[-1] == _ESTOP_SYNC  # CLEAR_FAULTS once
