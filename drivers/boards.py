"""gripd's side of the board protocol (docs/protocol.md), shared by every link.

The CAN and serial drivers carry the same frames, so everything that is not
moving bytes lives here, in :class:`BoardDriver`:

* the tick: ``sync(tick)`` sends SYNC with counter ``tick & 0xFF``; ``read``
  drains the link and takes, per sensor, the first frame of the right length
  whose echoed counter is the current one.  Anything else is counted and
  ignored: a wrong length (truncated or oversized), another counter (late or
  repeated: never fresh), a second frame for the same counter, a STRAIN flagged
  STALE, an unknown ID.  A sensor stays fresh for the rest of its tick;
* status: the sensor bits, the board faults and watchdog flags of the last
  frames, and the link's own state (bus-off, link down) -> :class:`SensorStatus`;
* commands: both voltages in mV with the tick's counter and ENABLE, once per
  SYNC (a board takes one command per SYNC, docs/protocol.md);
* the stop: while the commands say ``estop`` (the supervisor is faulted or
  e-stopped) every SYNC carries ESTOP, and the first SYNC after it CLEAR_FAULTS,
  the boards' re-arm;
* a board's latched fault: ``clear_faults()`` (a reset) puts CLEAR_FAULTS in the next
  SYNC (ESTOP with it while faulted), and BOARD_FAULT holds until each board that
  showed a fault has sent a status received after that SYNC went out;
* the stepped clock (test rigs): ``wait_tick(tick)`` takes frames until the
  rig's TICK_DONE mark for the tick's counter has come (docs/protocol.md,
  "Lock-step"); on the wall clock a mark is counted and ignored;
* transmit back-off: a send refused because the queue is full (ENOBUFS) skips
  the sends of the next 1, 2, 4, ... ticks, at most ``tx_backoff_max_ticks``;
  nothing ever waits for the link;
* ``health()``: every counter.

A transport implements ``_open``/``_close``, ``_send(id, data)`` returning
``TX_OK``/``TX_BUSY``/``TX_ERROR`` (never raising), and ``_receive()``, which
takes whatever has arrived without waiting and calls ``_on_frame(id, data,
stamp_s)`` for each frame, and ``_wait_rx(timeout_s)``, which waits (at most that
long) until there is something to take.  It reports its own trouble in ``_link_bits``
(BUS_ERROR while the link is unusable) and ``_latched_bits`` (kept until the
driver is reopened).
"""

from __future__ import annotations

import time
from abc import abstractmethod
from typing import Any, Final, Generic, TypeVar

from gripd.config import Config, SerialDriverConfig, SocketCanDriverConfig
from gripd.drivers.base import Command, Driver, Measurement, SensorStatus
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ARM_STATUS,
    ARM_STATUS_ID,
    ENCODER,
    ENCODER_ID,
    FINGER_CMD_ID,
    FINGER_STATUS_ID,
    PROTOCOL_VERSION,
    STRAIN,
    STRAIN_ID,
    SYNC_ID,
    TICK_DONE,
    TICK_DONE_ID,
    BoardFault,
    EncoderStatus,
    StrainStatus,
    SyncFlags,
    decode_arm_status,
    decode_encoder,
    decode_strain,
    encode_arm_cmd,
    encode_finger_cmd,
    encode_sync,
)
from gripd.errors import ConfigError, GripdError

__all__ = ["TX_BUSY", "TX_ERROR", "TX_OK", "BoardDriver", "BoardState", "status_names"]

#: the driver section a link driver reads
LinkConfig = TypeVar("LinkConfig", SocketCanDriverConfig, SerialDriverConfig)

#: results of a transport's ``_send``
TX_OK: Final = 0
TX_BUSY: Final = 1  #: transmit queue full: back off, try again in a few ticks
TX_ERROR: Final = 2  #: the link refused the frame (down, gone): BUS_ERROR until a send works

_ENCODER_DLC: Final = ENCODER.dlc
_STRAIN_DLC: Final = STRAIN.dlc
_STATUS_DLC: Final = ARM_STATUS.dlc
_TICK_DONE_DLC: Final = TICK_DONE.dlc

# plain ints: IntFlag arithmetic costs microseconds on the hot path
_ENC_ERROR: Final = int(EncoderStatus.ENCODER_ERROR | EncoderStatus.INDEX_LOST)
_ENC_WATCHDOG: Final = int(EncoderStatus.WATCHDOG_TRIPPED)
_ENC_NOT_HOMED: Final = int(EncoderStatus.NOT_HOMED)
_STR_OPEN: Final = int(StrainStatus.BRIDGE_OPEN)
_STR_SHORT: Final = int(StrainStatus.BRIDGE_SHORT)
_STR_SATURATED: Final = int(StrainStatus.ADC_SATURATED)
_STR_STALE: Final = int(StrainStatus.STALE)
_STR_WATCHDOG: Final = int(StrainStatus.WATCHDOG_TRIPPED)
_BOARD_WATCHDOG_FLAG: Final = int(BoardFault.WATCHDOG_TRIPPED)
#: board faults that fault the rig; ESTOP_ACTIVE ("not yet re-armed", gripd's own
#: e-stop) and RESET_OCCURRED are reported in health() only
_BOARD_FAULT_FLAGS: Final = int(
    BoardFault.CMD_OUT_OF_RANGE
    | BoardFault.OVERTEMP
    | BoardFault.SUPPLY_FAULT
    | BoardFault.AMP_FAULT
)
_S_ENCODER_ERROR: Final = int(SensorStatus.ENCODER_ERROR)
_S_OPEN: Final = int(SensorStatus.BRIDGE_OPEN)
_S_SHORT: Final = int(SensorStatus.BRIDGE_SHORT)
_S_SATURATED: Final = int(SensorStatus.BRIDGE_SATURATED)
_S_WATCHDOG: Final = int(SensorStatus.BOARD_WATCHDOG)
_S_BUS_ERROR: Final = int(SensorStatus.BUS_ERROR)
_S_BOARD_FAULT: Final = int(SensorStatus.BOARD_FAULT)
_CLEAR_FAULTS: Final = int(SyncFlags.CLEAR_FAULTS)
_ESTOP: Final = int(SyncFlags.ESTOP)
#: a status frame confirms our commands when its LAST_CMD_COUNTER is at most this many
#: ticks behind ours (it is sent while the next tick's SYNC may already be out)
_CMD_LAG_OK: Final = 3
#: the boards as bits of a mask (which ones a clear waits for)
_ARM: Final = 1
_FINGER: Final = 2


def status_names(bits: int) -> list[str]:
    """``SensorStatus`` bits as a list of names (for health and stats)."""
    return [m.name.lower() for m in SensorStatus if m.value and bits & m.value and m.name]


class BoardState:
    """What the last *_STATUS frame of one board said, and how the heartbeat went."""

    __slots__ = (
        "applied_mv",
        "faults",
        "firmware_version",
        "frames",
        "heartbeat",
        "heartbeat_gaps",
        "last_cmd_counter",
        "protocol_version",
    )

    def __init__(self) -> None:
        self.frames = 0
        self.applied_mv = 0
        self.faults = 0
        self.heartbeat = -1
        self.heartbeat_gaps = 0
        self.last_cmd_counter = 0
        self.protocol_version = PROTOCOL_VERSION
        self.firmware_version = 0

    def update(self, data: bytes | bytearray | memoryview) -> None:
        applied, faults, heartbeat, last, version, firmware = decode_arm_status(data)
        if self.heartbeat >= 0 and heartbeat != (self.heartbeat + 1) & 0xFF:
            self.heartbeat_gaps += 1
        self.frames += 1
        self.applied_mv = applied
        self.faults = faults
        self.heartbeat = heartbeat
        self.last_cmd_counter = last
        self.protocol_version = version
        self.firmware_version = firmware

    def as_dict(self) -> dict[str, Any]:
        return {
            "status_frames": self.frames,
            "applied_mv": self.applied_mv,
            "faults": [m.name.lower() for m in BoardFault if self.faults & m.value and m.name],
            "heartbeat_gaps": self.heartbeat_gaps,
            "last_cmd_counter": self.last_cmd_counter,
            "protocol_version": self.protocol_version,
            "firmware_version": f"{self.firmware_version >> 8}.{self.firmware_version & 0xFF}",
        }


class BoardDriver(Driver, Generic[LinkConfig]):
    """The board protocol over an abstract link; subclasses only move frames."""

    #: the driver config section this link reads (``dcfg``)
    config_type: type[LinkConfig]

    def __init__(self, cfg: Config) -> None:
        super().__init__(cfg)
        d = cfg.driver
        if not isinstance(d, self.config_type):
            raise ConfigError([f"driver.kind: {type(self).__name__} needs driver.kind {self.kind}"])
        self.dcfg: LinkConfig = d
        self.sync_lead_s = d.sync_lead_s
        self._backoff_max = d.tx_backoff_max_ticks
        self._resolution_rad = self.calibration.resolution_rad
        #: recover() calls, and those that could not reopen the link (kept across them)
        self.recoveries = 0
        self.recover_failures = 0
        #: clear_faults() calls (kept across reopens)
        self.board_clears = 0
        self._reset_state()

    def _reset_state(self) -> None:
        """Per-open state and counters (a reopened driver starts from scratch)."""
        self._counter = 0  # SYNC counter of the current tick
        self._age_ticks = 0  # see skipped()
        self._prev_counter = -1
        self._synced = False  # a SYNC went out since the last write
        self._arm_got = self._finger_got = False
        self._marked = False  # the rig's TICK_DONE for the current counter came
        self._enc_status = 0
        self._str_status = 0
        self._board_bits = 0
        #: boards asked to clear their faults: the clear not yet sent, sent and not yet
        #: answered by a status (masks of _ARM, _FINGER); BOARD_FAULT holds meanwhile
        self._clear_asked = 0
        self._clear_waiting = 0
        self._sync_flags = _CLEAR_FAULTS  # the first SYNC acknowledges the boards' reset
        self._estop = False  # the last command's estop: ESTOP in every SYNC
        self._link_bits = 0
        self._latched_bits = 0
        self._tx_down = False
        self._tx_hold = 0  # ticks whose sends are still to be skipped
        self._tx_backoff = 0  # length of the last back-off (ticks)
        self._skip_tick = False
        self.arm_board = BoardState()
        self.finger_board = BoardState()
        self.syncs = 0
        self.commands = 0
        self.tx_frames = 0
        self.tx_busy = 0
        self.tx_skipped = 0
        self.tx_errors = 0
        self.rx_frames = 0  # every frame the link delivered, good or bad
        self.rx_encoder = 0
        self.rx_strain = 0
        self.rx_status = 0
        self.unknown_id = 0
        self.truncated = 0
        self.oversized = 0
        self.wrong_counter = 0
        self.late = 0
        self.duplicate = 0
        self.strain_stale = 0
        self.arm_missed = 0
        self.finger_missed = 0
        #: board status frames whose LAST_CMD_COUNTER is (or is not) one of our last few
        self.cmd_confirmed = 0
        self.cmd_unconfirmed = 0
        self.marks = 0
        self.marks_stale = 0

    # ------------------------------------------------------------------ the tick

    def open(self) -> None:
        if not self._opened:
            self._reset_state()
        super().open()

    def recover(self) -> str | None:
        """Close the link and open it again (serial: the port; socketcan: the bus), from
        scratch: a latched BUS_ERROR, the decoder and the counters start anew, and the
        first SYNC asks the boards to clear their latched faults.  The calibration stays
        (it is not read again).  Not reopened: the link stays closed, every send fails
        (BUS_ERROR) and the next ``reset`` tries again.

        It runs within a tick (the reset's handler, before the read): that tick's SYNC
        went out on the old link and its mark may have come, so the tick's counter stays
        (its command goes out with it, the boards take it) and no SYNC is sent again; the
        readings that came before the reopen are dropped (the first fresh ones are the
        reopened link's).  A board that showed a fault before it is waited for as after
        ``clear_faults`` (that first SYNC's CLEAR_FAULTS is the clear)."""
        self.recoveries += 1
        try:
            self._close()
        except (OSError, GripdError):
            pass  # what was left of the old link
        tick = (self._counter, self._prev_counter, self._synced, self._marked)
        faulted = self._faulted_boards() | self._clear_asked | self._clear_waiting
        self._reset_state()
        self._counter, self._prev_counter, self._synced, self._marked = tick
        self._clear_asked = faulted
        self._board_bits = self._board_status_bits()
        try:
            self._open()
        except GripdError as exc:
            self.recover_failures += 1
            return str(exc)
        return None

    def clear_faults(self) -> str | None:
        """CLEAR_FAULTS in the next SYNC (with ESTOP while the commands say estop); the
        boards that show a fault now are waited for: BOARD_FAULT holds until a status of
        each is received after that SYNC went out.  Always asked (None)."""
        self.board_clears += 1
        self._clear_asked |= self._faulted_boards() | self._clear_waiting
        self._clear_waiting = 0
        self._sync_flags |= _CLEAR_FAULTS
        self._board_bits = self._board_status_bits()
        return None

    def board_faults(self) -> str:
        waiting = self._clear_asked | self._clear_waiting
        out = []
        for bit, name, b in ((_ARM, "arm", self.arm_board), (_FINGER, "finger", self.finger_board)):
            what = [
                m.name.lower()
                for m in BoardFault
                if m.name and b.faults & m.value & _BOARD_FAULT_FLAGS
            ]
            if b.protocol_version != PROTOCOL_VERSION:
                what.append(f"protocol version {b.protocol_version}")
            if waiting & bit:
                what.append("no status since the clear")
            if what:
                out.append(f"{name}: {', '.join(what)}")
        return "; ".join(out)

    def sync(self, tick: int) -> None:
        """Start tick ``tick``: SYNC with counter ``tick & 0xFF``."""
        if self.syncs:
            if not self._arm_got:
                self.arm_missed += 1
            if not self._finger_got:
                self.finger_missed += 1
        self.syncs += 1
        counter = tick & 0xFF
        self._prev_counter = self._counter
        self._counter = counter
        self._arm_got = self._finger_got = self._marked = False
        self._synced = True
        if self._tx_hold:
            self._tx_hold -= 1
            self._skip_tick = True
        else:
            self._skip_tick = False
        flags = self._sync_flags
        if self._estop:
            flags |= _ESTOP
        sent = self._tx(SYNC_ID, encode_sync(counter, flags))
        self._sync_flags = 0
        if self._clear_asked:
            if sent:  # from now on a status answers the clear
                self._clear_waiting |= self._clear_asked
                self._clear_asked = 0
            else:
                self._sync_flags = _CLEAR_FAULTS  # not out: the next SYNC carries it

    def wait_tick(self, tick: int, timeout_s: float) -> bool:
        """Take frames until the rig's TICK_DONE for ``tick`` has come (at most ``timeout_s``)."""
        if self._marked or tick & 0xFF != self._counter:
            return self._marked
        end = time.monotonic() + timeout_s
        while True:
            self._wait_rx(end - time.monotonic())
            self._receive()
            if self._marked:
                return True
            if time.monotonic() >= end:
                return False

    def skipped(self, periods: int) -> None:
        """Deadlines skipped after this tick's SYNC: its samples are that many ticks old."""
        self._age_ticks = periods

    def _read(self, meas: Measurement) -> None:
        meas.age_ticks = self._age_ticks
        self._age_ticks = 0
        if not self._synced:
            # the loop did not call sync (sync_lead_s 0?): poll now; the answers come late
            self.sync(self._counter + 1)
        if not self._marked:  # after the rig's TICK_DONE nothing more belongs to this tick
            self._receive()
        meas.arm_fresh = self._arm_got
        meas.finger_fresh = self._finger_got
        s = self._link_bits | self._latched_bits | self._board_bits
        if self._tx_down:
            s |= _S_BUS_ERROR
        e = self._enc_status
        g = self._str_status
        if e or g:
            if e & _ENC_ERROR:
                s |= _S_ENCODER_ERROR
            if g & _STR_OPEN:
                s |= _S_OPEN
            if g & _STR_SHORT:
                s |= _S_SHORT
            if g & _STR_SATURATED:
                s |= _S_SATURATED
            if e & _ENC_WATCHDOG or g & _STR_WATCHDOG:
                s |= _S_WATCHDOG
        meas.status = s

    def _write(self, command: Command) -> None:
        if self._closed:
            self._skip_tick = False  # the zero written by close() ignores the back-off
        counter = self._counter
        enable = command.enable
        if command.estop != self._estop:
            self._estop = command.estop
            if not command.estop:
                self._sync_flags = _CLEAR_FAULTS  # the boards' re-arm (docs/protocol.md)
        self._tx(ARM_CMD_ID, encode_arm_cmd(round(command.arm_voltage_v * 1000.0), enable, counter))
        self._tx(
            FINGER_CMD_ID,
            encode_finger_cmd(round(command.finger_voltage_v * 1000.0), enable, counter),
        )
        self.commands += 1
        self._synced = False

    # ------------------------------------------------------------------ frames in

    def _on_frame(self, arbitration_id: int, data: bytes | bytearray, stamp_s: float) -> None:
        """Dispatch one received frame (called by the transport's ``_receive``)."""
        self.rx_frames += 1
        n = len(data)
        if arbitration_id == ENCODER_ID:
            if n != _ENCODER_DLC:
                self._bad_length(n, _ENCODER_DLC)
                return
            counts, counter, status = decode_encoder(data)
            if counter != self._counter:
                self._stale(counter)
                return
            if self._arm_got:
                self.duplicate += 1
                return
            self._arm_got = True
            self.rx_encoder += 1
            m = self._meas
            m.encoder_counts = counts
            m.arm_position_rad = counts * self._resolution_rad
            m.arm_stamp_s = stamp_s
            m.arm_homed = (status & _ENC_NOT_HOMED) == 0
            self._enc_status = status
        elif arbitration_id == STRAIN_ID:
            if n != _STRAIN_DLC:
                self._bad_length(n, _STRAIN_DLC)
                return
            code, counter, status = decode_strain(data)
            if counter != self._counter:
                self._stale(counter)
                return
            if self._finger_got:
                self.duplicate += 1
                return
            self._str_status = status
            if status & _STR_STALE:
                self.strain_stale += 1  # the board says: no new conversion, code repeated
                return
            self._finger_got = True
            self.rx_strain += 1
            m = self._meas
            m.adc_code = code
            m.finger_torque_nm = self.calibration.torque_nm(code)
            m.finger_stamp_s = stamp_s
        elif arbitration_id in (ARM_STATUS_ID, FINGER_STATUS_ID):
            if n != _STATUS_DLC:
                self._bad_length(n, _STATUS_DLC)
                return
            self.rx_status += 1
            if arbitration_id == ARM_STATUS_ID:
                board, bit = self.arm_board, _ARM
            else:
                board, bit = self.finger_board, _FINGER
            board.update(data)
            if self._clear_waiting & bit:
                self._clear_waiting &= ~bit  # its answer to the clear
            self._board_bits = self._board_status_bits()
            if self.commands:
                # the board's last valid command: this tick's or one of the last few
                if (self._counter - board.last_cmd_counter) & 0xFF <= _CMD_LAG_OK:
                    self.cmd_confirmed += 1
                else:
                    self.cmd_unconfirmed += 1
        elif arbitration_id == TICK_DONE_ID:
            if n != _TICK_DONE_DLC:
                self._bad_length(n, _TICK_DONE_DLC)
            elif data[0] == self._counter:
                self._marked = True
                self.marks += 1
            else:
                self.marks_stale += 1  # the mark of a tick the loop gave up waiting for
        else:
            self.unknown_id += 1

    def _bad_length(self, n: int, dlc: int) -> None:
        if n < dlc:
            self.truncated += 1
        else:
            self.oversized += 1

    def _stale(self, counter: int) -> None:
        self.wrong_counter += 1
        if counter == self._prev_counter:
            self.late += 1

    def _board_status_bits(self) -> int:
        bits = 0
        if (self.arm_board.faults | self.finger_board.faults) & _BOARD_WATCHDOG_FLAG:
            bits |= _S_WATCHDOG
        if self._faulted_boards() or self._clear_asked or self._clear_waiting:
            bits |= _S_BOARD_FAULT
        return bits

    def _faulted_boards(self) -> int:
        """The boards whose last status shows a fault (or another protocol version: their
        frames cannot be trusted), as a mask."""
        mask = 0
        a, f = self.arm_board, self.finger_board
        if a.faults & _BOARD_FAULT_FLAGS or a.protocol_version != PROTOCOL_VERSION:
            mask |= _ARM
        if f.faults & _BOARD_FAULT_FLAGS or f.protocol_version != PROTOCOL_VERSION:
            mask |= _FINGER
        return mask

    # ------------------------------------------------------------------ frames out

    def _tx(self, arbitration_id: int, data: bytes) -> bool:
        """Send one frame unless backing off; whether it went out."""
        if self._skip_tick:
            self.tx_skipped += 1
            return False
        result = self._send(arbitration_id, data)
        if result == TX_OK:
            self.tx_frames += 1
            self._tx_backoff = 0
            self._tx_down = False
            return True
        if result == TX_BUSY:
            self.tx_busy += 1
            b = self._tx_backoff
            b = 1 if b == 0 else min(2 * b, self._backoff_max)
            self._tx_backoff = self._tx_hold = b
            self._skip_tick = True  # the rest of this tick too: the queue is full
        else:
            self.tx_errors += 1
            self._tx_down = True
        return False

    # ------------------------------------------------------------------ state

    def counters(self) -> tuple[int, int, int]:
        errors = self.tx_errors + self.tx_busy + self.truncated + self.oversized
        return (errors + self.link_errors(), self.cmd_confirmed, self.cmd_unconfirmed)

    def link_errors(self) -> int:
        """The transport's own error count, for counters(): CAN error frames and read
        errors; serial frames failing CRC or COBS, malformed or oversized, and read errors."""
        return 0

    def health(self) -> dict[str, Any]:
        h = super().health()
        h.update(
            kind=self.kind,
            counter=self._counter,
            recoveries=self.recoveries,
            recover_failures=self.recover_failures,
            board_clears=self.board_clears,
            clear_waiting=[
                name
                for bit, name in ((_ARM, "arm"), (_FINGER, "finger"))
                if (self._clear_asked | self._clear_waiting) & bit
            ],
            syncs=self.syncs,
            commands=self.commands,
            estop=self._estop,
            tx={
                "frames": self.tx_frames,
                "busy": self.tx_busy,
                "skipped": self.tx_skipped,
                "errors": self.tx_errors,
                "backoff_ticks": self._tx_backoff,
                "link_down": self._tx_down,
            },
            rx={
                "frames": self.rx_frames,
                "encoder": self.rx_encoder,
                "strain": self.rx_strain,
                "status": self.rx_status,
                "unknown_id": self.unknown_id,
                "truncated": self.truncated,
                "oversized": self.oversized,
                "wrong_counter": self.wrong_counter,
                "late": self.late,
                "duplicate": self.duplicate,
                "strain_stale": self.strain_stale,
            },
            missed={"arm": self.arm_missed, "finger": self.finger_missed},
            commands_confirmed={"yes": self.cmd_confirmed, "no": self.cmd_unconfirmed},
            marks={"received": self.marks, "stale": self.marks_stale},
            boards={"arm": self.arm_board.as_dict(), "finger": self.finger_board.as_dict()},
            status=status_names(self._meas.status),
        )
        return h

    # ------------------------------------------------------------------ transport hooks

    @abstractmethod
    def _send(self, arbitration_id: int, data: bytes) -> int:
        """Queue one frame without waiting; TX_OK, TX_BUSY or TX_ERROR (never raises)."""

    @abstractmethod
    def _receive(self) -> None:
        """Take what has arrived, without waiting; ``_on_frame`` for each frame."""

    @abstractmethod
    def _wait_rx(self, timeout_s: float) -> None:
        """Wait at most ``timeout_s`` for something to receive (may take it already)."""
