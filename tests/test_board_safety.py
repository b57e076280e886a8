"""Board-side safety that does not trust the host (docs/protocol.md, "Board safety").

Over the wire, with no VM: the emulator (the boards' reference behaviour) on a
python-can virtual channel and on a real pty, and on the other end a raw host
written from docs/protocol.md (``wire_helpers.RawHost``) that misbehaves on
purpose; the emulator is served by hand on an injected clock, so every bound is
exact, in plant ticks or fake seconds.  Then gripd's own driver and supervisor
against the emulator: ESTOP in every SYNC while faulted, and the re-arm on reset.
"""

from __future__ import annotations

import can
import pytest
from cobs import cobs  # type: ignore[import-untyped, unused-ignore]

from gripd.commands import Request
from gripd.drivers.boards import BoardDriver
from gripd.drivers.framing import crc16
from gripd.drivers.protocol import (
    ENCODER_ID,
    FINGER_STATUS_ID,
    SYNC_ID,
    TICK_DONE_ID,
    BoardFault,
    EncoderStatus,
    SyncFlags,
    decode_arm_status,
    decode_encoder,
    encode_sync,
)
from gripd.sim.rig import SimRig
from gripd.supervisor import Mode
from tests.wire_helpers import (
    EmulatorPeer,
    RawHost,
    SerialHost,
    SteppedRig,
    arm_status,
    by_id,
    can_pair,
    serial_pair,
    served_emulator,
)

LINKS = ["can", "serial"]
_CLEAR = int(SyncFlags.CLEAR_FAULTS)
_ESTOP = int(SyncFlags.ESTOP)
#: the emulator's default watchdog, 20 ms: 10 periods of 2 ms
WATCHDOG_TICKS = 10


def drive(host: RawHost, first: int, n: int, arm_mv: int = 1000, finger_mv: int = 100) -> int:
    """Re-arm at tick ``first`` (CLEAR_FAULTS, ENABLE=0), then ``n`` ticks driving; the
    next tick."""
    host.sync(first, _CLEAR)
    host.command(0, 0, enable=False)
    for k in range(first + 1, first + 1 + n):
        host.tick(k, arm_mv, finger_mv)
    return first + 1 + n


# --------------------------------------------------------------------------- commands without SYNC


@pytest.mark.parametrize("link", LINKS)
def test_lockstep_commands_without_sync_are_zeroed_after_watchdog_many(link: str) -> None:
    """The host's SYNC path dies, its command path lives: every 2 ms ARM_CMD and FINGER_CMD
    with the last SYNC's counter.  Only the first command per SYNC is valid, the others
    feed nothing; in lock-step (plant time stands still without SYNC) each ignored
    command counts as a period: the 10th zeroes the outputs."""
    with served_emulator(mode="lockstep", link=link) as (emu, host, _clock):
        k = drive(host, 0, 3)
        assert emu.applied_v() == (1.0, 0.1)
        ticks = emu.rig.ticks
        held = []
        for _ in range(50):
            host.command(1000, 100, True, counter=k - 1)  # the last SYNC's counter
            held.append(emu.applied_v() != (0.0, 0.0))
        assert held == [True] * (WATCHDOG_TICKS - 1) + [False] * (50 - WATCHDOG_TICKS + 1)
        assert emu.rig.ticks == ticks  # no SYNC, no plant time
        for board in (emu.arm, emu.finger):
            assert board.repeated == 50 and board.watchdog_trips == 1
        trip = emu.watchdog_trip_log[0]
        assert trip["clock"] == "commands" and trip["stray_commands"] == WATCHDOG_TICKS
        assert trip["applied_mv_before"] == 1000
        st = arm_status(host.frames())  # the trip's status, at once
        assert st is not None and st[0] == 0 and st[1] & BoardFault.WATCHDOG_TRIPPED


@pytest.mark.parametrize("link", LINKS)
def test_wall_clock_commands_without_sync_are_zeroed_at_the_watchdog(link: str) -> None:
    """The same host on the wall clock: the ignored commands do not feed the watchdog, so
    the outputs go to zero 20 ms (fake clock) after the last valid command, and stay
    there for the second the host goes on."""
    with served_emulator(mode="wall_clock", link=link) as (emu, host, clock):
        emu.serve_once()
        k = drive(host, 0, 3)
        t0 = clock.t_s  # the last valid command
        last = k - 1
        for i in range(1, WATCHDOG_TICKS):  # 2 .. 18 ms: held
            clock.t_s = t0 + i * 0.002
            host.command(1000, 100, True, counter=last)
            assert emu.applied_v() == (1.0, 0.1), i
        clock.t_s = t0 + 0.020 - 1e-6
        host.command(1000, 100, True, counter=last)
        assert emu.applied_v() == (1.0, 0.1)
        clock.t_s = t0 + 0.020
        host.command(1000, 100, True, counter=last)
        assert emu.applied_v() == (0.0, 0.0)
        trip = emu.watchdog_trip_log[0]
        assert trip["clock"] == "wall" and trip["since_last_cmd_s"] == pytest.approx(0.020)
        for i in range(11, 500):  # a second of it: nothing drives again
            clock.t_s = t0 + i * 0.002
            host.command(1000, 100, True, counter=last)
            assert emu.applied_v() == (0.0, 0.0)
        assert emu.arm.watchdog_trips == 1 and emu.arm.valid == 4  # the re-arm and 3 ticks


@pytest.mark.parametrize("link", LINKS)
def test_a_repeated_or_old_counter_command_is_ignored_and_counted(link: str) -> None:
    with served_emulator(link=link) as (emu, host, _clock):
        k = drive(host, 0, 1)
        host.sync(k)
        host.command(2000, 200, True)
        host.command(3000, 300, True)  # a second one for the same SYNC
        assert emu.applied_v() == (2.0, 0.2)
        host.sync(k)  # the same SYNC again opens no new command
        host.command(3000, 300, True)
        host.sync(k + 1)
        host.command(3000, 300, True, counter=k)  # the previous SYNC's
        assert emu.applied_v() == (2.0, 0.2)
        host.command(2500, 250, True)
        assert emu.applied_v() == (2.5, 0.25)
        arm = emu.stats()["boards"]["arm"]
        assert (arm["commands_repeated"], arm["commands_bad_counter"]) == (2, 1)
        assert arm["commands_valid"] == 4 and arm["last_cmd_counter"] == k + 1


@pytest.mark.parametrize("link", LINKS)
def test_a_host_that_repeats_its_sync_is_tripped_by_the_watchdog(link: str) -> None:
    """SYNC(k) and its command, over and over: one valid command in all, so the watchdog
    trips after 10 of the host's periods (lock-step: each ignored command is one)."""
    with served_emulator(link=link) as (emu, host, _clock):
        k = drive(host, 0, 2)
        host.tick(k)
        for _ in range(WATCHDOG_TICKS):
            host.tick(k)
        assert emu.applied_v() == (0.0, 0.0) and emu.arm.watchdog_trips == 1
        assert emu.sync_repeats == WATCHDOG_TICKS


# --------------------------------------------------------------------------- ESTOP


@pytest.mark.parametrize("link", LINKS)
def test_estop_latches_the_outputs_off_until_clear_faults(link: str) -> None:
    with served_emulator(link=link) as (emu, host, _clock):
        k = drive(host, 0, 2)
        frames = host.sync(k, _ESTOP)
        st = arm_status(frames)  # at once, before the sensor frames
        assert st is not None and st[0] == 0 and st[1] & BoardFault.ESTOP_ACTIVE
        assert emu.applied_v() == (0.0, 0.0)
        host.command(1000, 100, True)
        assert emu.applied_v() == (0.0, 0.0)
        # ESTOP gone, the host passes through ENABLE=0 and drives: still latched
        for i in range(1, 4):
            host.tick(k + i, 0, 0, enable=False)
        host.tick(k + 4, 1000, 100)
        host.sync(k + 5, _ESTOP | _CLEAR)  # CLEAR_FAULTS with ESTOP set: still latched
        host.command(1000, 100, True)
        assert emu.applied_v() == (0.0, 0.0) and emu.arm.faults & BoardFault.ESTOP_ACTIVE
        assert emu.arm.watchdog_trips == 0  # a stopped board has no watchdog to trip
        frames = host.sync(k + 6, _CLEAR)  # the re-arm
        st = arm_status(frames)
        assert st is not None and not st[1] & BoardFault.ESTOP_ACTIVE
        host.command(1000, 100, True)
        assert emu.applied_v() == (1.0, 0.1) and emu.arm.rearms == 2  # at boot, and now


@pytest.mark.parametrize("pair", [can_pair, serial_pair], ids=["can", "serial"])
def test_gripd_sends_estop_in_every_sync_while_faulted_and_rearms_on_reset(pair: object) -> None:
    """gripd's driver and supervisor against the emulator (lock-step, in a thread)."""
    with pair() as (driver, peer):  # type: ignore[operator]
        assert isinstance(driver, BoardDriver) and isinstance(peer, EmulatorPeer)
        rig = SteppedRig(driver, peer)
        emu, sup = rig.emu, rig.sup
        rig.until(lambda: sup.mode is Mode.INACTIVE)
        sup.commands.put(Request("activate"))
        sup.commands.put(Request("move", {"position_rad": 0.3, "duration_s": 0.5}))
        rig.tick(40)
        assert sup.mode is Mode.ACTIVE and emu.arm.applied_mv != 0
        syncs = emu.syncs
        sup.fault("estop", "test")
        rig.tick(20)
        for board in (emu.arm, emu.finger):
            assert board.faults & BoardFault.ESTOP_ACTIVE and board.applied_mv == 0
        assert driver.health()["estop"] and emu.syncs == syncs + 20
        rig.send("reset")
        rig.tick()  # the reset: its command goes out without ESTOP ...
        assert rig.replies and sup.mode is Mode.INACTIVE
        assert emu.arm.faults & BoardFault.ESTOP_ACTIVE
        rig.tick()  # ... and the next SYNC carries CLEAR_FAULTS: re-armed
        assert not emu.arm.faults & BoardFault.ESTOP_ACTIVE and not driver.health()["estop"]
        sup.commands.put(Request("activate"))
        sup.commands.put(Request("move", {"position_rad": 0.0, "duration_s": 0.5}))
        rig.tick(10)
        assert emu.arm.applied_mv != 0 and emu.arm.watchdog_trips == 0


# --------------------------------------------------------------------------- board faults


def finger_status(frames: list[can.Message]) -> tuple[int, int, int, int, int, int] | None:
    """The last FINGER_STATUS among ``frames``, decoded (the layout of ARM_STATUS)."""
    st = by_id(frames, FINGER_STATUS_ID)
    return decode_arm_status(st[-1].data) if st else None


@pytest.mark.parametrize("link", LINKS)
def test_a_command_beyond_a_narrowed_range_latches_until_clear_faults(link: str) -> None:
    """emulator.faults.finger_range_v: the finger board takes 0.1 V at most.  A 0.15 V
    command is rejected (0 V, CMD_OUT_OF_RANGE in a status at once); commands inside the
    range drive again, the bit stays until CLEAR_FAULTS, which with ESTOP clears it and
    leaves the board stopped; the re-arm (without ESTOP) lets it drive."""
    with served_emulator("emulator.faults.finger_range_v=0.1", link=link) as (emu, host, _c):
        k = drive(host, 0, 2, 0, 100)
        assert emu.applied_v() == (0.0, 0.1)
        host.sync(k)
        host.command(0, 150, True)
        st = finger_status(host.frames())
        assert st is not None and st[0] == 0 and st[1] & BoardFault.CMD_OUT_OF_RANGE
        assert emu.finger.out_of_range == 1 and emu.applied_v() == (0.0, 0.0)
        host.tick(k + 1, 0, -100)
        assert emu.applied_v() == (0.0, -0.1) and emu.finger.faults & BoardFault.CMD_OUT_OF_RANGE
        st = finger_status(host.sync(k + 2, _CLEAR | _ESTOP))  # FAULTS changed: at once
        assert st is not None and st[1] == BoardFault.ESTOP_ACTIVE
        host.command(0, 100, True)
        assert emu.applied_v() == (0.0, 0.0)
        host.sync(k + 3, _CLEAR)
        host.command(0, 100, True)
        assert emu.applied_v() == (0.0, 0.1) and emu.finger.faults == 0


@pytest.mark.parametrize("link", LINKS)
def test_overtemp_latches_until_a_clear_faults_once_cool(link: str) -> None:
    """emulator.faults.board_fault=overtemp, from plant tick 5 to tick 10 (0.009 s for
    0.01 s, lock-step): output 0 V; a CLEAR_FAULTS while hot changes nothing; cool, the
    bit stays (no status: no change) until the next CLEAR_FAULTS clears it."""
    knobs = (
        "emulator.faults.board_fault=overtemp",
        "emulator.faults.board_fault_at_s=0.009",
        "emulator.faults.board_fault_s=0.01",
    )
    with served_emulator(*knobs, link=link) as (emu, host, _clock):
        drive(host, 0, 4)
        assert emu.applied_v() == (1.0, 0.1)
        st = arm_status(host.tick(5, 1000, 100))  # hot: a status at once, before the answer
        assert st is not None and st[0] == 0 and st[1] == BoardFault.OVERTEMP
        assert emu.applied_v() == (0.0, 0.1)  # the arm board's; the finger's drives on
        assert arm_status(host.sync(6, _CLEAR)) is None and emu.arm.faults == BoardFault.OVERTEMP
        host.command(1000, 100, True)
        assert emu.applied_v() == (0.0, 0.1)
        for k in range(7, 12):
            assert arm_status(host.tick(k, 1000, 100)) is None  # cool from 10 on: latched
        assert not emu.arm.cause and emu.arm.faults == BoardFault.OVERTEMP
        st = arm_status(host.sync(12, _CLEAR))
        assert st is not None and st[1] == 0
        host.command(1000, 100, True)
        assert emu.applied_v() == (1.0, 0.1)


@pytest.mark.parametrize("link", LINKS)
def test_amp_fault_shows_while_its_cause_lasts_whatever_clear_faults_says(link: str) -> None:
    knobs = (
        "emulator.faults.board_fault=amp_fault",
        "emulator.faults.board_fault_board=finger",
        "emulator.faults.board_fault_at_s=0.009",
        "emulator.faults.board_fault_s=0.01",
    )
    with served_emulator(*knobs, link=link) as (emu, host, _clock):
        drive(host, 0, 4)
        st = finger_status(host.tick(5, 1000, 100))
        assert st is not None and st[0] == 0 and st[1] == BoardFault.AMP_FAULT
        for k in range(6, 10):
            assert finger_status(host.sync(k, _CLEAR)) is None  # not cleared: no change
            host.command(1000, 100, True)
            assert emu.applied_v() == (1.0, 0.0)
        st = finger_status(host.tick(10, 1000, 100))  # the cause gone: the fault with it
        assert st is not None and st[1] == 0
        assert emu.applied_v() == (1.0, 0.1)


# --------------------------------------------------------------------------- NOT_HOMED


@pytest.mark.parametrize("link", LINKS)
def test_not_homed_until_the_arm_reaches_the_index(link: str) -> None:
    index_rad = 0.002
    with served_emulator(f"emulator.index_rad={index_rad}", link=link) as (emu, host, _clock):
        ref = SimRig(emu.cfg)  # the same plant, driven by hand
        host.sync(0, _CLEAR)
        host.command(0, 0, enable=False)
        flags = []
        first_past = None
        for k in range(1, 200):
            frames = host.sync(k)
            ref.advance(0.0 if k == 1 else 3.0, 0.0)
            if first_past is None and ref.arm_position_rad >= index_rad:
                first_past = k
            (enc,) = by_id(frames, ENCODER_ID)
            assert decode_encoder(enc.data)[1] == k
            flags.append(bool(decode_encoder(enc.data)[2] & EncoderStatus.NOT_HOMED))
            host.command(3000 if k < 100 else -3000, 0, True)  # there, and back past it
        assert first_past is not None
        assert flags == [True] * (first_past - 1) + [False] * (199 - first_past + 1)
        assert emu.stats()["encoder"]["homed_at_tick"] == first_past


def test_at_the_index_from_the_start_is_homed() -> None:
    with served_emulator("emulator.index_rad=0.0") as (emu, host, _clock):
        (enc,) = by_id(host.sync(0, _CLEAR), ENCODER_ID)
        assert not decode_encoder(enc.data)[2] & EncoderStatus.NOT_HOMED
        assert emu.homed_at_tick == 0


# --------------------------------------------------------------------------- framing drops


def _framed(body: bytes, crc: int) -> bytes:
    """``body`` (id LE, dlc, data) and ``crc`` as a COBS frame with its delimiter."""
    return bytes(cobs.encode(body + crc.to_bytes(2, "big"))) + b"\x00"


def test_serial_framing_drops_are_counted_and_the_stream_recovers() -> None:
    with served_emulator(link="serial") as (emu, host, _clock):
        assert isinstance(host, SerialHost)
        sync = bytes((SYNC_ID & 0xFF, SYNC_ID >> 8, 2)) + encode_sync(0)
        short = bytes((SYNC_ID & 0xFF, SYNC_ID >> 8, 3)) + encode_sync(0)
        garbage = [
            _framed(sync, crc16(sync) ^ 0x0001),  # a bad CRC
            _framed(short, crc16(short)),  # the CRC right, dlc 3 for 2 data bytes
            bytes(range(1, 21)) + b"\x00",  # 20 bytes without a delimiter
            b"\x05\x01\x00",  # a COBS block that promises 4 bytes and has 1
        ]
        for raw in garbage:
            host.send_raw(raw)
        frames = host.sync(0)  # the first good frame after the garbage: answered
        assert by_id(frames, ENCODER_ID) and frames[-1].arbitration_id == TICK_DONE_ID
        drops = emu.stats()["frames"]["framing_drops"]
        assert drops == {
            "frames_ok": 1,
            "crc_errors": 1,
            "cobs_errors": 1,
            "malformed": 1,
            "oversize": 1,
            "bytes_dropped": sum(len(raw) - 1 for raw in garbage),  # all but the delimiters
        }


def test_can_stats_have_no_framing_drops() -> None:
    with served_emulator(link="can") as (emu, _host, _clock):
        assert emu.stats()["frames"]["framing_drops"] is None
