"""One driver test class, run against every backend (python-can style).

:class:`DriverContract` holds the tests; each ``Test*`` subclass provides the
``make_pair`` fixture: a factory of (driver, peer) pairs for its backend:

* ``sim``: the simulated driver (its peer is its own rig);
* ``socketcan``: the CAN driver on python-can's ``virtual`` interface, with the
  rig emulator (lock-step, in a thread) on the same channel;
* ``serial``: the serial driver on a pty's slave end, the emulator on its master.

Tests about frames on a wire skip the ``sim`` backend; CRC and garbage tests are
for the byte stream.  Backend-only behaviour (ENOBUFS, error frames, bus-off,
low-latency mode, a lost tty) follows in the subclasses.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack
from typing import Any

import can
import pytest

from gripd.drivers import create_driver
from gripd.drivers.base import Command, Driver, SensorStatus
from gripd.drivers.framing import encode_frame
from gripd.drivers.protocol import (
    ENCODER_ID,
    STRAIN_ID,
    encode_encoder,
    encode_strain,
)
from gripd.drivers.serial import SerialDriver
from gripd.drivers.socketcan import SocketCanDriver
from gripd.errors import DriverOpenError
from gripd.sim.emulator import Emulator, SerialLink
from tests.wire_helpers import (
    EmulatorPeer,
    Peer,
    can_pair,
    load_cfg,
    serial_pair,
    sim_pair,
)

Pair = tuple[Driver, Peer]
MakePair = Callable[..., Pair]

ARM_ON = Command(0.0, 0.0, False)  # ENABLE=0 arms a board (docs/protocol.md)


def blind_tick(d: Driver, k: int) -> None:
    """One loop tick that does not wait for any answer (as the loop does)."""
    d.sync(k)
    d.read()
    d.write(ARM_ON)


class DriverContract:
    """What every driver must do; subclasses provide ``make_pair`` and ``missing_overrides``."""

    #: config overrides naming a device that does not exist (None: no device to miss)
    missing_overrides: tuple[str, ...] | None = None
    missing_name = ""

    def open_pair(self, factory: Callable[..., AbstractContextManager[Any]]) -> Iterator[MakePair]:
        with ExitStack() as stack:

            def make(*overrides: str) -> Pair:
                return stack.enter_context(factory(*overrides))  # type: ignore[no-any-return]

            yield make

    @pytest.fixture
    def pair(self, make_pair: MakePair) -> Pair:
        return make_pair()

    # ------------------------------------------------------------------ lifecycle

    def test_open_close_idempotent_and_close_writes_zero(self, pair: Pair) -> None:
        d, peer = pair
        d.open()
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.exchange(d, 1, Command(2.0, 0.1, True))
        assert peer.wait_applied((2.0, 0.1))
        d.close()
        assert peer.wait_applied((0.0, 0.0)), f"close left {peer.applied_v()} applied"
        d.close()
        if isinstance(peer, EmulatorPeer):
            # zeroed by the command close() wrote, not by the board's watchdog
            assert peer.emu.watchdog_trip_log == []

    def test_context_manager_opens_and_closes(self, pair: Pair) -> None:
        d, peer = pair
        with d:
            peer.exchange(d, 0, ARM_ON)
            peer.exchange(d, 1, Command(-1.0, -0.05, True))
            assert peer.wait_applied((-1.0, -0.05))
        assert peer.wait_applied((0.0, 0.0))

    # ------------------------------------------------------------------ reading

    def test_read_after_sync_is_fresh(self, pair: Pair) -> None:
        d, peer = pair
        d.open()
        stamps = []
        for k in range(5):
            m = peer.exchange(d, k, ARM_ON)
            assert m.arm_fresh and m.finger_fresh, f"tick {k}: {m}"
            assert math.isfinite(m.arm_position_rad) and math.isfinite(m.finger_torque_nm)
            assert m.status == 0, SensorStatus(m.status)
            stamps.append(m.arm_stamp_s)
        assert stamps == sorted(stamps) and stamps[-1] > stamps[0] >= 0.0

    def test_reading_follows_the_plant(self, pair: Pair) -> None:
        d, peer = pair
        d.open()
        peer.exchange(d, 0, ARM_ON)
        first = peer.exchange(d, 1, Command(5.0, 0.0, True)).arm_position_rad
        last = first
        for k in range(2, 40):
            last = peer.exchange(d, k, Command(5.0, 0.0, True)).arm_position_rad
        assert last > first + 0.01, (first, last)  # 5 V accelerates the arm

    def test_stale_counter_is_not_fresh(self, pair: Pair) -> None:
        d, peer = pair
        d.open()
        for k in range(3):
            assert peer.exchange(d, k, ARM_ON).arm_fresh
        before = d.health().get("rx", {}).get("wrong_counter", 0)
        peer.freeze()  # the board repeats its last frame, with its old counter
        for k in range(3, 6):
            m = peer.exchange(d, k, ARM_ON)
            assert not m.arm_fresh and not m.finger_fresh, f"tick {k}: {m}"
        if peer.wire:
            assert d.health()["rx"]["wrong_counter"] >= before + 6

    # ------------------------------------------------------------------ writing

    def test_voltage_limits_enforced_in_write(self, pair: Pair) -> None:
        d, peer = pair
        d.open()
        peer.exchange(d, 0, ARM_ON)
        lim = d.cfg.limits
        peer.exchange(d, 1, Command(50.0, -5.0, True))
        assert peer.wait_applied((lim.arm_voltage_v, -lim.finger_voltage_v))
        peer.exchange(d, 2, Command(math.nan, math.nan, True))
        assert peer.wait_applied((0.0, 0.0))
        assert d.clamped_writes == 2

    def test_lower_limit_in_config_is_enforced(self, make_pair: MakePair) -> None:
        d, peer = make_pair("limits.arm_voltage_v=4.0", "limits.finger_voltage_v=0.2")
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.exchange(d, 1, Command(9.0, 0.25, True))
        assert peer.wait_applied((4.0, 0.2))

    # ------------------------------------------------------------------ bad frames

    def _wire_only(self, peer: Peer, serial: bool = False) -> Emulator:
        if not isinstance(peer, EmulatorPeer):
            pytest.skip("the sim backend has no wire")
        if serial and not peer.serial:
            pytest.skip("a CAN controller drops CRC-failing frames itself")
        return peer.emu

    def test_bad_frames_are_counted_and_ignored(self, pair: Pair) -> None:
        d, peer = pair
        emu = self._wire_only(peer)
        d.open()
        counts = peer.exchange(d, 0, ARM_ON).encoder_counts
        h0 = d.health()["rx"]
        emu.set_knobs(drop_probability=1.0)  # tick 1 gets only the bogus frames below
        assert not peer.exchange(d, 1).arm_fresh
        bogus = [
            (0x123, bytes(8)),  # unknown ID
            (ENCODER_ID, encode_encoder(999_999, 1)[:4]),  # truncated
            (STRAIN_ID, encode_strain(1234, 1) + b"\x00\x00"),  # oversized
            (ENCODER_ID, encode_encoder(999_999, 77)),  # wrong counter
        ]
        for arbitration_id, data in bogus:
            peer.inject(d, arbitration_id, data)
        m = d.read()
        assert not m.arm_fresh and not m.finger_fresh
        assert m.encoder_counts == counts  # nothing taken from them
        h = d.health()["rx"]
        assert h["unknown_id"] == h0["unknown_id"] + 1
        assert h["truncated"] == h0["truncated"] + 1
        assert h["oversized"] == h0["oversized"] + 1
        assert h["wrong_counter"] == h0["wrong_counter"] + 1
        d.write(ARM_ON)
        emu.set_knobs(drop_probability=0.0)
        for k in (2, 3):  # the driver carries on
            m = peer.exchange(d, k, ARM_ON)
            assert m.arm_fresh and m.finger_fresh

    def test_duplicate_answer_is_ignored(self, pair: Pair) -> None:
        d, peer = pair
        self._wire_only(peer)
        d.open()
        m = peer.exchange(d, 0)  # still in tick 0 (no write yet)
        peer.inject(d, ENCODER_ID, encode_encoder(m.encoder_counts + 5000, 0))
        m2 = d.read()
        assert m2.arm_fresh and m2.encoder_counts == m.encoder_counts
        assert d.health()["rx"]["duplicate"] == 1

    def test_crc_failing_frame_is_counted_and_ignored(self, pair: Pair) -> None:
        d, peer = pair
        emu = self._wire_only(peer, serial=True)
        assert isinstance(d, SerialDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        emu.set_knobs(drop_probability=1.0)
        peer.exchange(d, 1)
        bad = bytearray(encode_frame(ENCODER_ID, encode_encoder(424_242, 1)))
        bad[-2] ^= 0x01  # the last CRC byte (never the delimiter)
        peer.inject_raw(d, bytes(bad))
        m = d.read()
        assert d.decoder.crc_errors == 1
        assert d.counters()[0] == 1  # a link error for the bus_errors warning (gripd.health)
        assert not m.arm_fresh and m.encoder_counts != 424_242
        d.write(ARM_ON)
        emu.set_knobs(drop_probability=0.0)
        assert peer.exchange(d, 2, ARM_ON).arm_fresh

    def test_garbage_on_the_line_resyncs_within_one_frame(self, pair: Pair) -> None:
        d, peer = pair
        self._wire_only(peer, serial=True)
        assert isinstance(d, SerialDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.inject_raw(d, bytes(range(1, 200)))  # no 0x00: glued to whatever comes next
        dec = d.decoder
        assert dec.cobs_errors + dec.crc_errors + dec.oversize >= 1
        m1 = peer.exchange(d, 1, ARM_ON)
        m2 = peer.exchange(d, 2, ARM_ON)
        lost = (not m1.arm_fresh) + (not m1.finger_fresh)
        assert lost <= 1, "the garbage cost more than the one frame it ran into"
        assert m2.arm_fresh and m2.finger_fresh

    # ------------------------------------------------------------------ open failures

    def test_missing_device_fails_at_open_with_a_clear_message(self) -> None:
        if self.missing_overrides is None:
            pytest.skip("no device to miss")
        d = create_driver(load_cfg(*self.missing_overrides))
        with pytest.raises(DriverOpenError) as info:
            d.open()
        message = str(info.value)
        assert self.missing_name in message
        assert "Traceback" not in message and "\n" not in message
        d.close()  # closing a driver that never opened is harmless


# --------------------------------------------------------------------------- backends


class TestSimDriver(DriverContract):
    @pytest.fixture
    def make_pair(self) -> Iterator[MakePair]:
        yield from self.open_pair(sim_pair)


class TestSocketCanVirtual(DriverContract):
    missing_overrides = (
        "driver.kind=socketcan",
        "driver.interface=socketcan",
        "driver.channel=can9",
    )
    missing_name = "can9"

    @pytest.fixture
    def make_pair(self) -> Iterator[MakePair]:
        yield from self.open_pair(can_pair)

    def test_enobufs_backs_off_without_blocking(
        self, pair: Pair, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        d, peer = pair
        assert isinstance(d, SocketCanDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        real_send = d.bus.send  # type: ignore[union-attr]
        refusals = [0]

        def full(msg: can.Message, timeout: float | None = None) -> None:
            refusals[0] += 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)

        monkeypatch.setattr(d.bus, "send", full)
        sent = []
        for k in range(1, 40):
            before = refusals[0]
            blind_tick(d, k)
            sent.append(refusals[0] - before)
        h = d.health()["tx"]
        # attempts at ticks 1, 3, 6, 11, 20, 29, 38: back-off 1, 2, 4, 8, 8, ...
        attempted = [k for k, n in zip(range(1, 40), sent, strict=True) if n]
        assert attempted[:5] == [1, 3, 6, 11, 20]
        assert all(n == 1 for n in sent if n)  # the rest of a refused tick is skipped too
        assert h["busy"] == len(attempted) and h["backoff_ticks"] == 8
        assert h["skipped"] > 0
        monkeypatch.setattr(d.bus, "send", real_send)
        for k in range(40, 60):
            blind_tick(d, k)
        assert d.health()["tx"]["backoff_ticks"] == 0 and not d.health()["tx"]["link_down"]

    def test_other_send_errors_report_a_bus_error(
        self, pair: Pair, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        d, peer = pair
        assert isinstance(d, SocketCanDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)

        def down(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Failed to transmit: Network is down", 100)

        monkeypatch.setattr(d.bus, "send", down)
        d.sync(1)
        assert d.read().status & SensorStatus.BUS_ERROR
        assert d.health()["tx"]["errors"] == 1

    def test_error_frames_are_counted_and_do_not_fault(self, pair: Pair) -> None:
        d, peer = pair
        assert isinstance(peer, EmulatorPeer)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.emu.set_knobs(error_frames_at_s=0.0, error_frame_count=7)
        m = peer.exchange(d, 1, ARM_ON)
        assert m.arm_fresh and m.status == 0
        bus = d.health()["bus"]
        assert bus["error_frames"] == 7
        assert d.counters()[0] == 7  # link errors for the bus_errors warning (gripd.health)
        assert bus["error_classes"] == {"protocol": 7, "bus_error": 7}

    def test_bus_off_recover_policy_reports_only_while_off(self, make_pair: MakePair) -> None:
        d, peer = make_pair("driver.bus_off_policy=recover")
        assert isinstance(peer, EmulatorPeer)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        # a bus-off and the controller's restart before the answers: never seen as off
        peer.emu.set_knobs(bus_off_at_s=0.0, bus_off_s=0.0)
        m = peer.exchange(d, 1, ARM_ON)
        assert m.arm_fresh and m.status == 0
        bus = d.health()["bus"]
        assert (bus["bus_off_events"], bus["bus_off_recoveries"], bus["state"]) == (1, 1, "active")

    def test_bus_off_recover_policy_with_silence(self, make_pair: MakePair) -> None:
        d, peer = make_pair("driver.bus_off_policy=recover")
        assert isinstance(peer, EmulatorPeer) and isinstance(d, SocketCanDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        # lock-step: two ticks of silence (only the rig's TICK_DONE), then the restart
        peer.emu.set_knobs(bus_off_at_s=0.0, bus_off_s=0.004)
        for k in (1, 2):
            m = peer.exchange(d, k, ARM_ON)
            assert m.status & SensorStatus.BUS_ERROR and not m.arm_fresh, f"tick {k}"
            assert d.bus_off and d.health()["bus"]["bus_off_recoveries"] == 0
        # the emulator restarts after its silence; the driver recovers without a reopen
        m = peer.exchange(d, 3, ARM_ON)
        assert m.arm_fresh and not m.status & SensorStatus.BUS_ERROR
        assert d.health()["bus"]["bus_off_recoveries"] == 1

    def test_bus_off_fault_policy_latches(self, make_pair: MakePair) -> None:
        d, peer = make_pair("driver.bus_off_policy=fault")
        assert isinstance(peer, EmulatorPeer)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.emu.set_knobs(bus_off_at_s=0.0, bus_off_s=0.0)
        for k in range(1, 5):
            m = peer.exchange(d, k, ARM_ON)
            assert m.status & SensorStatus.BUS_ERROR, f"tick {k}"
        assert d.health()["bus"]["bus_error_latched"]
        d.close()
        d.open()  # a reopen clears the latch
        assert not peer.exchange(d, 5, ARM_ON).status & SensorStatus.BUS_ERROR

    def test_bus_off_fault_policy_latch_is_cleared_by_recover(self, make_pair: MakePair) -> None:
        """What `reset` does for a latched bus-off (handlers.reset: Driver.recover)."""
        d, peer = make_pair("driver.bus_off_policy=fault")
        assert isinstance(peer, EmulatorPeer)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.emu.set_knobs(bus_off_at_s=0.0, bus_off_s=0.0)
        assert peer.exchange(d, 1, ARM_ON).status & SensorStatus.BUS_ERROR
        assert d.recover() is None  # the bus shut down and opened again
        m = peer.exchange(d, 2, ARM_ON)
        assert m.arm_fresh and not m.status & SensorStatus.BUS_ERROR
        h = d.health()
        assert not h["bus"]["bus_error_latched"]
        assert (h["recoveries"], h["recover_failures"]) == (1, 0)

    def test_kernel_filters_requested_only_on_socketcan(self, pair: Pair) -> None:
        d, _ = pair
        d.open()
        assert d.health()["kernel_filters"] is False  # virtual: the driver filters itself


class TestSerialPty(DriverContract):
    missing_overrides = ("driver.kind=serial", "driver.port=/dev/ttyGRIPD-missing")
    missing_name = "/dev/ttyGRIPD-missing"

    @pytest.fixture
    def make_pair(self) -> Iterator[MakePair]:
        yield from self.open_pair(serial_pair)

    def test_low_latency_refusal_is_reported_not_fatal(self, pair: Pair) -> None:
        d, _ = pair
        d.open()
        assert d.health()["low_latency"].startswith("unavailable")  # a pty has no serial_struct

    def test_lost_link_reports_a_bus_error(self, pair: Pair) -> None:
        d, peer = pair
        assert isinstance(peer, EmulatorPeer) and isinstance(d, SerialDriver)
        d.open()
        peer.exchange(d, 0, ARM_ON)
        peer.emu.stop()
        link = peer.emu.link
        assert isinstance(link, SerialLink)
        os.close(link.fd)  # the far end is gone: the tty hangs up
        d.sync(1)
        m = d.read()
        assert m.status & SensorStatus.BUS_ERROR and not m.arm_fresh
        assert d.health()["link"]["rx_errors"] >= 1
