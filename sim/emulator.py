"""The rig emulator: the simulated rig behind the wire protocol, as the I/O boards are.

`gripd emulate` runs this in front of :class:`~gripd.sim.rig.SimRig`, on a CAN
bus (python-can: a SocketCAN channel, or ``virtual`` in-process) or on a serial
link (COBS + CRC frames), and behaves like the arm and finger boards of
docs/protocol.md:

* each SYNC is answered at once with ENCODER and STRAIN carrying its counter;
* ARM_CMD / FINGER_CMD are applied on reception when valid: right DLC, the
  counter of the newest SYNC and the first command for it (a second one, or one
  for an older SYNC, is ignored and counted: only an ENABLE=0 is still obeyed,
  as a stop), voltage inside the board's range (else the output goes to 0 V and
  ``CMD_OUT_OF_RANGE`` latches until ``CLEAR_FAULTS``; ``arm_range_v`` and
  ``finger_range_v`` narrow a board's range);
* each board has its own command watchdog, fed only by a SYNC followed by its
  valid command: none for ``watchdog_s`` -> output 0 V, ``WATCHDOG_TRIPPED`` (in
  *_STATUS at once and in every sensor frame), latched until a valid ``ENABLE=0``
  command.  A board boots stopped (``ESTOP_ACTIVE``) and ``SYNC.ESTOP`` stops it
  the same way, latched until a SYNC with ``CLEAR_FAULTS`` and without ``ESTOP``;
* ENCODER carries ``NOT_HOMED`` until the arm has reached the encoder's index
  (``emulator.index_rad``);
* *_STATUS every ``status_period_s``, and at once when FAULTS change, carrying
  the applied voltage (a test can read it back from the bus).

Timing modes (every knob's time is on the emulator's clock: plant time in
lock-step, real time in wall-clock mode):

* **lock-step**: the plant advances only on SYNC, by the counter's increment
  (one period per tick; a tick the host's loop skipped advances too, as
  :class:`~gripd.drivers.sim.SimDriver` does), and so does everything else:
  the status period, the watchdog, delays, a bus-off's silence are counted in
  SYNC periods.  Nothing is sent before the first SYNC, and each SYNC's answer
  ends with the test rig's TICK_DONE mark (docs/protocol.md, "Lock-step"), so a
  host on the stepped clock gets the same frames on the same ticks on any
  machine: what the HIL suite runs.  A command that is not valid (old or
  repeated counter) counts as a period for the watchdog too: a host that goes on
  commanding without SYNC is stopped after ``watchdog_s`` / period commands.
  ``wall_watchdog_s`` is the watchdog in real time, only a backstop for a host
  that went silent (plant time stands still then), counted in the time the
  emulator was awake for: a pause of the whole machine is not a dead host;
* **wall-clock**: the plant advances every period of real time; SYNC samples
  its current state; the watchdog, the status period and delays are real time.

Fault knobs (``emulator.faults``, :class:`~gripd.config.EmulatorFaults`) drop,
delay or damage sensor frames (each drawn from one seeded generator, frame by
frame), freeze a sensor (its last frame is repeated with its old counter), stop
answering, make a board report a fault of its own (``board_fault``: OVERTEMP, latched
until a ``CLEAR_FAULTS`` once its cause is gone; SUPPLY_FAULT or AMP_FAULT, shown while
their cause lasts), and on CAN send error frames and a bus-off.  ``stats()``
(``--stats-json`` at exit) reports what was applied, every watchdog trip with
its latency, and every counter.  ``serve_once`` runs one service round, for
tests that drive the emulator on an injected clock.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import math
import os
import select
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Final

import can
import numpy as np

from gripd.config import Config, EmulatorFaults
from gripd.drivers.boards import TX_OK
from gripd.drivers.framing import StreamDecoder, encode_frame
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ARM_STATUS_ID,
    ARM_VOLTAGE_LIMIT_MV,
    BOARD_OUTPUT_INHIBIT,
    ENCODER_ID,
    FINGER_CMD_ID,
    FINGER_STATUS_ID,
    FINGER_VOLTAGE_LIMIT_MV,
    PROTOCOL_VERSION,
    STRAIN_ID,
    SYNC_ID,
    TICK_DONE_ID,
    BoardFault,
    EncoderStatus,
    StrainStatus,
    SyncFlags,
    decode_arm_cmd,
    decode_sync,
    encode_arm_status,
    encode_encoder,
    encode_strain,
    encode_tick_done,
)
from gripd.drivers.socketcan import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, RawCan, open_bus
from gripd.errors import ConfigError
from gripd.sim.rig import SimRig

__all__ = ["CanLink", "Emulator", "Link", "SerialLink"]

#: the emulated firmware's version (major.minor in the high/low byte)
FIRMWARE_VERSION: Final = 0x0100
#: the service loop waits at most this long for a frame when no timer is due sooner
#: (how fast it notices a stop request); each idle wake-up costs CPU on a slow host
MAX_POLL_S: Final = 0.05
#: a SYNC counter jump larger than this is a new host session, not skipped ticks
MAX_SYNC_GAP: Final = 50
#: lock-step: the real-time watchdog's default, a backstop for a host that died (no
#: SYNC: plant time stands still, so an output held meanwhile moves nothing); generous, so
#: that a slow host's pauses never trip it: 2 s did, for a gripd whose control thread a
#: loaded VM (load 30, Python 30x slower) held for seconds at a cycle's end
LOCKSTEP_WALL_WATCHDOG_S: Final = 30.0
#: lock-step: a service round counts at most this much towards that watchdog, so that
#: a pause of the whole machine (a VM whose host stalls it for seconds: seen) is not
#: taken for a dead host; a dead host leaves the emulator awake, a round every MAX_POLL_S
STALL_CREDIT_S: Final = 4 * MAX_POLL_S
_STALL_CREDIT_NS: Final = round(STALL_CREDIT_S * 1e9)
#: error frame classes (linux/can/error.h)
CAN_ERR_PROT_BUSERROR: Final = 0x008 | 0x080
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_RESTARTED: Final = 0x100
#: data of a protocol-violation error frame: CAN_ERR_PROT_FORM, in the data field
_PROT_ERROR_DATA: Final = bytes((0, 0, 0x02, 0x0A, 0, 0, 0, 0))

# plain ints: IntFlag arithmetic costs microseconds per frame
_WATCHDOG: Final = int(BoardFault.WATCHDOG_TRIPPED)
_ESTOP_ACTIVE: Final = int(BoardFault.ESTOP_ACTIVE)
_OUT_OF_RANGE: Final = int(BoardFault.CMD_OUT_OF_RANGE)
_SYNC_ESTOP: Final = int(SyncFlags.ESTOP)
_SYNC_CLEAR: Final = int(SyncFlags.CLEAR_FAULTS)
_DISARMED: Final = int(BoardFault.WATCHDOG_TRIPPED | BoardFault.ESTOP_ACTIVE)
_INHIBIT: Final = int(BOARD_OUTPUT_INHIBIT)
#: what CLEAR_FAULTS clears (OVERTEMP only once its cause is gone); ESTOP_ACTIVE too when
#: the same SYNC has no ESTOP (the re-arm)
_CLEARABLE: Final = int(
    BoardFault.CMD_OUT_OF_RANGE | BoardFault.RESET_OCCURRED | BoardFault.OVERTEMP
)
#: faults shown while their cause lasts, whatever CLEAR_FAULTS says
_LIVE: Final = int(BoardFault.SUPPLY_FAULT | BoardFault.AMP_FAULT)
#: emulator.faults.board_fault -> its bit
_BOARD_FAULT_BITS: Final = {
    "overtemp": int(BoardFault.OVERTEMP),
    "supply_fault": int(BoardFault.SUPPLY_FAULT),
    "amp_fault": int(BoardFault.AMP_FAULT),
}
_ENC_WATCHDOG: Final = int(EncoderStatus.WATCHDOG_TRIPPED)
_ENC_NOT_HOMED: Final = int(EncoderStatus.NOT_HOMED)
_STR_WATCHDOG: Final = int(StrainStatus.WATCHDOG_TRIPPED)
_STR_SATURATED: Final = int(StrainStatus.ADC_SATURATED)
_BRIDGE_BITS: Final = {
    "open": int(StrainStatus.BRIDGE_OPEN),
    "short": int(StrainStatus.BRIDGE_SHORT),
}
_MAX_TRIPS_KEPT: Final = 200
#: entries kept in the log of lost and delayed sensor frames
_MAX_LOST_KEPT: Final = 5000
_SENSOR_NAMES: Final = {ENCODER_ID: "encoder", STRAIN_ID: "strain"}

Frame = tuple[int, bytes]


# --------------------------------------------------------------------------- links


class Link(ABC):
    """The boards' end of the wire: frames in, frames out, never blocking for long."""

    #: can it send CAN error frames (the error-frame and bus-off knobs need it)
    supports_error_frames = False

    def __init__(self, name: str) -> None:
        self.name = name
        self.tx_frames = 0
        self.tx_failed = 0
        self.rx_ignored = 0

    @abstractmethod
    def receive(self, timeout_s: float) -> list[Frame]:
        """Frames that arrive within ``timeout_s`` (all that are waiting, once one is)."""

    @abstractmethod
    def _send(self, arbitration_id: int, data: bytes) -> bool: ...

    @abstractmethod
    def send_damaged(self, arbitration_id: int, data: bytes, pick: float) -> bool:
        """Send the frame damaged (``pick`` in [0, 1) chooses how)."""

    def send(self, arbitration_id: int, data: bytes) -> bool:
        return self._counted(self._send(arbitration_id, data))

    def _counted(self, ok: bool) -> bool:
        if ok:
            self.tx_frames += 1
        else:
            self.tx_failed += 1
        return ok

    def send_error_frame(self, error_class: int, data: bytes) -> bool:
        raise NotImplementedError(f"{self.name}: no error frames on this link")

    def send_raw(self, raw: bytes) -> bool:
        raise NotImplementedError(f"{self.name}: raw bytes need a serial link")

    def framing_drops(self) -> dict[str, int] | None:
        """A byte stream's framing counters (docs/protocol.md, "Serial framing"); None on CAN."""
        return None

    @abstractmethod
    def close(self) -> None: ...


class CanLink(Link):
    """A python-can bus (SocketCAN channel, or ``virtual`` for in-process tests).

    On SocketCAN the frames go through the bus's kernel socket directly
    (:class:`~gripd.drivers.socketcan.RawCan`, as gripd's driver does): a slow host
    pays for every python-can call.
    """

    supports_error_frames = True
    _RX_IDS: Final = (SYNC_ID, ARM_CMD_ID, FINGER_CMD_ID)

    def __init__(self, bus: can.BusABC, name: str) -> None:
        super().__init__(name)
        self.bus = bus
        self.raw = RawCan.of(bus)
        self._tx: dict[int, can.Message] = {}

    @classmethod
    def open(cls, interface: str, channel: str, bitrate: int = 1_000_000) -> CanLink:
        """Open the bus (DriverOpenError with the reason when it cannot)."""
        bus = open_bus(
            interface, channel, bitrate=bitrate, receive_ids=cls._RX_IDS, error_frames=False
        )
        return cls(bus, f"CAN {channel} ({interface})")

    def receive(self, timeout_s: float) -> list[Frame]:
        if self.raw is not None:
            return self._receive_raw(self.raw, timeout_s)
        out: list[Frame] = []
        try:
            msg = self.bus.recv(timeout_s)
            while msg is not None:
                if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
                    self.rx_ignored += 1
                else:
                    out.append((msg.arbitration_id, bytes(msg.data)))
                if len(out) >= 256:
                    break
                msg = self.bus.recv(0.0)
        except can.CanError:
            self.rx_ignored += 1
        return out

    def _receive_raw(self, raw: RawCan, timeout_s: float) -> list[Frame]:
        out: list[Frame] = []
        try:
            ready, _, _ = select.select([raw.fd], [], [], timeout_s)
            if not ready:
                return out
            got = raw.recv()
            while got is not None:
                can_id, data, _stamp = got
                if can_id & (CAN_ERR_FLAG | CAN_EFF_FLAG | CAN_RTR_FLAG):
                    self.rx_ignored += 1
                else:
                    out.append((can_id, data))
                if len(out) >= 256:
                    break
                got = raw.recv()
        except OSError:
            self.rx_ignored += 1
        return out

    def _message(self, arbitration_id: int, data: bytes, error: bool = False) -> can.Message:
        return can.Message(
            arbitration_id=arbitration_id,
            data=data,
            dlc=len(data),
            is_extended_id=False,
            is_error_frame=error,
        )

    def _send(self, arbitration_id: int, data: bytes) -> bool:
        if self.raw is not None:
            return self.raw.send(arbitration_id, data) == TX_OK
        msg = self._tx.get(arbitration_id)
        if msg is None:
            msg = self._tx[arbitration_id] = self._message(arbitration_id, data)
        else:  # reuse: a slow host pays for every object
            msg.data = data  # type: ignore[assignment]
            msg.dlc = len(data)
        try:
            self.bus.send(msg)
        except can.CanError:
            return False
        return True

    def send_damaged(self, arbitration_id: int, data: bytes, pick: float) -> bool:
        """A wrong DLC: one byte short, or padded to 8."""
        bad = data[:-1] if (pick < 0.5 or len(data) == 8) else (data + bytes(8))[:8]
        return self.send(arbitration_id, bad)

    def send_error_frame(self, error_class: int, data: bytes) -> bool:
        if self.raw is not None:
            ok = self.raw.send(error_class | CAN_ERR_FLAG, data) == TX_OK
        else:
            try:
                self.bus.send(self._message(error_class, data, error=True))
                ok = True
            except can.CanError:
                ok = False
        return self._counted(ok)

    def close(self) -> None:
        self.bus.shutdown()


class SerialLink(Link):
    """A byte stream (a serial port's or a pty master's descriptor), COBS + CRC framed."""

    def __init__(self, fd: int, name: str, closer: Callable[[], None] | None = None) -> None:
        super().__init__(name)
        self.fd = fd
        self._closer = closer
        self.decoder = StreamDecoder()
        self.tx_bytes = 0
        self._hangup = False
        os.set_blocking(fd, False)

    def receive(self, timeout_s: float) -> list[Frame]:
        if self._hangup:
            # the other end is closed: a pty master then reads EIO at once, forever;
            # wait out the timeout and look again (a new process may open it)
            time.sleep(timeout_s)
        try:
            ready, _, _ = select.select([self.fd], [], [], 0.0 if self._hangup else timeout_s)
            if not ready:
                return []
            chunk = os.read(self.fd, 4096)
        except BlockingIOError:
            return []
        except OSError:
            self._hangup = True
            return []
        self._hangup = False
        return self.decoder.feed(chunk)

    def _write(self, raw: bytes) -> bool:
        try:
            n = os.write(self.fd, raw)
        except OSError:  # full (nobody reading) or gone
            return False
        self.tx_bytes += n
        return n == len(raw)

    def _send(self, arbitration_id: int, data: bytes) -> bool:
        return self._write(encode_frame(arbitration_id, data))

    def send_damaged(self, arbitration_id: int, data: bytes, pick: float) -> bool:
        """One byte of the frame changed (never the delimiter)."""
        raw = bytearray(encode_frame(arbitration_id, data))
        i = int(pick * (len(raw) - 1))
        raw[i] ^= 0x5A if raw[i] != 0x5A else 0xA5
        return self.send_raw(bytes(raw))

    def send_raw(self, raw: bytes) -> bool:
        return self._counted(self._write(raw))

    def framing_drops(self) -> dict[str, int]:
        return dataclasses.asdict(self.decoder.stats())

    def close(self) -> None:
        if self._closer is not None:
            self._closer()
            self._closer = None


# --------------------------------------------------------------------------- boards


class _Board:
    """One I/O board's command side: what it applies, its faults, its watchdog."""

    __slots__ = (
        "applied_mv",
        "bad_counter",
        "bad_dlc",
        "cause",
        "faults",
        "heartbeat",
        "last_cmd_counter",
        "last_valid_awake_ns",
        "last_valid_tick",
        "last_valid_wall_s",
        "limit_mv",
        "max_abs_applied_mv",
        "name",
        "out_of_range",
        "rearms",
        "repeated",
        "status_id",
        "stop_obeyed",
        "strays",
        "taken",
        "valid",
        "watchdog_trips",
    )

    def __init__(self, name: str, status_id: int, limit_mv: int) -> None:
        self.name = name
        self.status_id = status_id
        self.limit_mv = limit_mv
        self.applied_mv = 0
        # boots with its output off and disarmed: gripd must send ENABLE=0 first
        self.faults = int(BoardFault.RESET_OCCURRED | BoardFault.ESTOP_ACTIVE)
        #: the faults whose cause is present now (emulator.faults.board_fault)
        self.cause = 0
        self.heartbeat = 0
        self.last_cmd_counter = 0
        #: when the watchdog was last fed (a valid command, or a re-arm): plant tick, s, ns
        self.last_valid_tick = 0
        self.last_valid_wall_s = -math.inf
        self.last_valid_awake_ns = -(1 << 62)
        #: a command (valid or out of range) was taken for the newest SYNC
        self.taken = False
        #: commands ignored for their counter since the watchdog was last fed
        self.strays = 0
        self.max_abs_applied_mv = 0
        self.valid = 0
        self.bad_dlc = 0
        self.bad_counter = 0
        self.repeated = 0
        self.stop_obeyed = 0
        self.out_of_range = 0
        self.rearms = 0
        self.watchdog_trips = 0

    @property
    def armed(self) -> bool:
        return not self.faults & _DISARMED

    def feed(self, tick: int, wall_s: float, awake_ns: int) -> None:
        """Feed the watchdog (a valid command, or a re-arm: the host has watchdog_s again)."""
        self.last_valid_tick = tick
        self.last_valid_wall_s = wall_s
        self.last_valid_awake_ns = awake_ns
        self.strays = 0

    def plant_silence(self, tick: int) -> int:
        """Lock-step: the host's periods without a valid command (SYNCs and stray commands)."""
        return tick - self.last_valid_tick + self.strays

    def as_dict(self) -> dict[str, Any]:
        return {
            "applied_mv": self.applied_mv,
            "applied_v": self.applied_mv / 1000.0,
            "max_abs_applied_mv": self.max_abs_applied_mv,
            "armed": self.armed,
            "faults": [m.name.lower() for m in BoardFault if self.faults & m.value and m.name],
            "commands_valid": self.valid,
            "commands_bad_dlc": self.bad_dlc,
            "commands_bad_counter": self.bad_counter,
            "commands_repeated": self.repeated,
            "stops_obeyed_from_ignored": self.stop_obeyed,
            "commands_out_of_range": self.out_of_range,
            "rearms": self.rearms,
            "watchdog_trips": self.watchdog_trips,
            "last_cmd_counter": self.last_cmd_counter,
        }


# --------------------------------------------------------------------------- emulator


class Emulator:
    """Both boards and the plant behind one link; ``run`` serves until ``stop``."""

    def __init__(
        self,
        cfg: Config,
        link: Link,
        *,
        mode: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        e = cfg.emulator
        self.cfg = cfg
        self.link = link
        self.mode = mode or e.mode
        if self.mode not in ("lockstep", "wall_clock"):
            raise ConfigError([f"emulator.mode: unknown mode {self.mode!r}"])
        self.lockstep = self.mode == "lockstep"
        self.clock = clock
        self.rig = SimRig(cfg)
        self.period_s = cfg.rig.period_s
        self.watchdog_ticks = max(1, round(e.watchdog_s / self.period_s))
        self.wall_watchdog_s = (
            (e.wall_watchdog_s or LOCKSTEP_WALL_WATCHDOG_S) if self.lockstep else e.watchdog_s
        )
        self.status_period_s = e.status_period_s
        self.status_period_ticks = max(1, round(e.status_period_s / self.period_s))
        self.knobs: EmulatorFaults = e.faults
        self._check_knobs(self.knobs)
        self.arm = _Board("arm", ARM_STATUS_ID, ARM_VOLTAGE_LIMIT_MV)
        self.finger = _Board("finger", FINGER_STATUS_ID, FINGER_VOLTAGE_LIMIT_MV)
        self._boards = (self.arm, self.finger)
        self._set_ranges()
        self._rng = np.random.default_rng(self.knobs.seed)
        #: the counter of the newest SYNC the boards received: the only one a command may carry
        self._sync_counter = -1
        self._last_sync: int | None = None
        #: the encoder's index (arm angle): NOT_HOMED until the arm has been there
        self.index_rad = e.index_rad
        self._seen_lo_rad = self._seen_hi_rad = self.rig.arm_position_rad
        self.homed_at_tick: int | None = None
        self._check_index()
        #: (release time: s on the wall clock, plant ticks in lock-step), id, data, damaged
        self._delayed: collections.deque[tuple[float, int, bytes, bool]] = collections.deque()
        self._inject: collections.deque[tuple[int, bytes] | bytes] = collections.deque()
        self._last_enc: bytes | None = None
        self._last_strain: bytes | None = None
        self._frozen_enc: bytes | None = None
        self._frozen_strain: bytes | None = None
        self._burst_left: int | None = None
        self._error_frames_done = False
        self._bus_off_done = False
        self._bus_off_until = 0.0  # wall-clock mode (s)
        self._bus_off_until_tick = -1  # lock-step (plant ticks)
        self._next_status = math.inf  # wall-clock mode (s); lock-step: _next_status_tick
        self._next_status_tick = 0
        self._next_advance = 0.0
        self._begun = False
        #: lock-step: the time this emulator has been awake for (see STALL_CREDIT_S), in
        #: integer ns so that the sum is exact
        self._awake_ns = 0
        self.wall_watchdog_ns = round(self.wall_watchdog_s * 1e9)
        self._last_round_s = math.nan
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._waiters = 0
        self._thread: threading.Thread | None = None
        self.started_wall_s = 0.0
        self.stopped_at_s: float | None = None
        self.watchdog_trip_log: list[dict[str, Any]] = []
        #: [plant tick, "encoder" | "strain", "dropped" | "delayed"] of the first frames the
        #: knobs lost or delayed (tests compare it with gripd's recording tick by tick)
        self.lost_log: list[tuple[int, str, str]] = []
        #: counter of the last SYNC answered (tests wait on it)
        self.answered = -1
        self.injected = 0
        self.injected_sent = 0
        #: SYNC frames / all frames fully handled: tests wait on them
        self.syncs_done = 0
        self.frames_done = 0
        self.syncs = 0
        self.answers = 0
        self.sync_repeats = 0
        self.sync_gaps = 0
        self.resyncs = 0
        self.sync_bad = 0
        self.rx_frames = 0
        self.rx_unknown = 0
        self.rx_while_dead = 0
        self.plant_catchups = 0
        self.dropped = 0
        #: command frames lost on their way to the boards (command_drop_probability)
        self.commands_dropped = 0
        self.delayed = 0
        self.corrupted = 0
        self.frozen_repeats = 0
        self.error_frames_sent = 0
        self.bus_off_sent = 0
        self.status_sent = 0
        self.marks_sent = 0

    def _check_knobs(self, k: EmulatorFaults) -> None:
        if (k.error_frames_at_s is not None or k.bus_off_at_s is not None) and (
            not self.link.supports_error_frames
        ):
            raise ConfigError(
                ["emulator.faults: error frames and bus-off need a CAN link, not " + self.link.name]
            )

    # ------------------------------------------------------------------ running

    def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` (or ``duration_s`` of real time)."""
        if threading.current_thread() is threading.main_thread():
            # what is loaded now lives forever: keep it out of the collector's passes
            # (a full collection over scipy & co. is a long pause on a slow host)
            gc.collect()
            gc.freeze()
        clock = self.clock
        start = self._begin()
        end = start + duration_s if duration_s is not None else math.inf
        stop = self._stop
        while not stop.is_set():
            now = clock()
            if now >= end:
                break
            self._serve(self.link.receive(self._poll_timeout(now, end)))

    def _begin(self) -> float:
        """Start the emulator's clocks (once); returns the start time."""
        start = self.clock()
        if not self._begun:
            self._begun = True
            self.started_wall_s = start
            if not self.lockstep:
                self._next_status = start  # lock-step: the first status answers the first SYNC
            self._next_advance = start + self.period_s
        return start

    def serve_once(self, timeout_s: float = 0.0) -> None:
        """One service round: the frames that arrive within ``timeout_s`` (real time), then
        the timers on ``clock``.  For tests on an injected clock, instead of ``run``."""
        self._begin()
        self._serve(self.link.receive(timeout_s))

    def start(self) -> None:
        """Run in a background thread (in-process tests)."""
        self._thread = threading.Thread(target=self.run, name="gripd-emulator", daemon=True)
        self._thread.start()

    def request_stop(self) -> None:
        """End ``run`` within MAX_POLL_S (safe from a signal handler)."""
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def wait_for(self, predicate: Callable[[Emulator], bool], timeout_s: float = 5.0) -> bool:
        """Wait until ``predicate(self)`` holds (checked after every service round)."""
        with self._cond:
            self._waiters += 1
            try:
                return self._cond.wait_for(lambda: predicate(self), timeout_s)
            finally:
                self._waiters -= 1

    def inject(self, arbitration_id: int, data: bytes) -> None:
        """Send an arbitrary frame from the emulator's thread (tests: bad frames)."""
        self._inject.append((arbitration_id, bytes(data)))
        self.injected += 1

    def inject_raw(self, raw: bytes) -> None:
        """Send raw bytes on a serial link (tests: garbage on the line)."""
        self._inject.append(bytes(raw))
        self.injected += 1

    def set_knobs(self, **changes: Any) -> None:
        """Change fault knobs while running (validated like the config)."""
        knobs = EmulatorFaults.model_validate({**self.knobs.model_dump(), **changes})
        self._check_knobs(knobs)
        self.knobs = knobs
        self._set_ranges()

    def _set_ranges(self) -> None:
        """Each board's command range: the protocol's, or the knob's narrower one."""
        k = self.knobs
        self.arm.limit_mv = ARM_VOLTAGE_LIMIT_MV
        self.finger.limit_mv = FINGER_VOLTAGE_LIMIT_MV
        if k.arm_range_v is not None:
            self.arm.limit_mv = round(k.arm_range_v * 1000.0)
        if k.finger_range_v is not None:
            self.finger.limit_mv = round(k.finger_range_v * 1000.0)

    def applied_v(self) -> tuple[float, float]:
        """The voltages the amplifiers are driven to now (arm, finger)."""
        return self.arm.applied_mv / 1000.0, self.finger.applied_mv / 1000.0

    # ------------------------------------------------------------------ one round

    def _serve(self, frames: list[Frame]) -> None:
        now = self.clock()
        since = now - self._last_round_s
        self._last_round_s = now
        if since > 0.0:  # (NaN the first time)
            self._awake_ns += min(round(since * 1e9), _STALL_CREDIT_NS)
        for arbitration_id, data in frames:
            self._on_frame(arbitration_id, data, now)
        self._timers(self.clock())
        if self._waiters:
            with self._cond:
                self._cond.notify_all()

    def _poll_timeout(self, now: float, end: float) -> float:
        if self._inject:
            return 0.0
        due = min(end, now + MAX_POLL_S)
        if not self.lockstep:  # in lock-step these wait for SYNC, not for time
            due = min(due, self._next_advance, self._next_status)
            if self._delayed:
                due = min(due, self._delayed[0][0])
            if self._bus_off_until:
                due = min(due, self._bus_off_until)
        if not self.lockstep:  # in lock-step: awake time, looked at every MAX_POLL_S
            for b in self._boards:
                if b.armed:
                    due = min(due, b.last_valid_wall_s + self.wall_watchdog_s)
        return max(0.0, due - now)

    def _dead(self, now: float) -> bool:
        """The boards neither send nor take frames (stopped, or in a bus-off)."""
        if self.stopped_at_s is not None:
            return True
        if self.lockstep:
            return self.rig.ticks < self._bus_off_until_tick
        return self._bus_off_until > 0.0 and now < self._bus_off_until

    def _on_frame(self, arbitration_id: int, data: bytes, now: float) -> None:
        try:
            self._dispatch(arbitration_id, data, now)
        finally:
            self.frames_done += 1

    def _dispatch(self, arbitration_id: int, data: bytes, now: float) -> None:
        self.rx_frames += 1
        if arbitration_id == SYNC_ID:
            self._on_sync(data, now)  # in lock-step the plant's clock, boards dead or alive
        elif self._dead(now):
            self.rx_while_dead += 1
        elif arbitration_id not in (ARM_CMD_ID, FINGER_CMD_ID):
            self.rx_unknown += 1
        elif (p := self.knobs.command_drop_probability) and self._rng.random() < p:
            self.commands_dropped += 1  # lost on the way: the board never sees it
        else:
            self._on_command(self.arm if arbitration_id == ARM_CMD_ID else self.finger, data, now)

    def _on_sync(self, data: bytes, now: float) -> None:
        try:
            self._handle_sync(data, now)
        finally:
            self.syncs_done += 1

    def _handle_sync(self, data: bytes, now: float) -> None:
        if len(data) != 2:
            self.sync_bad += 1
            return
        counter, flags = decode_sync(data)
        self.syncs += 1
        last = self._last_sync
        if self.lockstep and last is not None:
            steps = (counter - last) & 0xFF
            if steps == 0:
                self.sync_repeats += 1
            elif steps > MAX_SYNC_GAP:
                self.resyncs += 1
                steps = 1
            elif steps > 1:
                self.sync_gaps += 1
            for _ in range(steps):
                self._advance()
        self._last_sync = counter
        if not self.lockstep:
            if self._dead(now):
                self.rx_while_dead += 1
            else:
                self._board_sync(counter, flags, now)
            return
        if self._bus_off_until_tick >= 0 and self.rig.ticks >= self._bus_off_until_tick:
            self._bus_off_until_tick = -1  # the controller is back on the bus
            self.link.send_error_frame(CAN_ERR_RESTARTED, bytes(8))
        if self._dead(now):
            self.rx_while_dead += 1
            if self.stopped_at_s is None:  # in a bus-off the boards still count plant time
                self._plant_watchdog(now)
            delayed = self._delayed
            while delayed and delayed[0][0] <= self.rig.ticks:
                delayed.popleft()  # due while the boards cannot send: lost
        else:
            self._board_sync(counter, flags, now)
        self._send_mark(counter)

    def _board_sync(self, counter: int, flags: int, now: float) -> None:
        """What the boards do on a SYNC they receive."""
        new_tick = counter != self._sync_counter  # a repeated SYNC opens no new command
        self._sync_counter = counter
        estop = flags & _SYNC_ESTOP
        k = self.knobs
        struck: _Board | None = None
        cause = 0
        if k.board_fault is not None:  # the board's own fault, while its cause lasts
            struck = self.arm if k.board_fault_board == "arm" else self.finger
            t, since = self.rig.t_s, k.board_fault_at_s
            if t >= since and (k.board_fault_s is None or t < since + k.board_fault_s):
                cause = _BOARD_FAULT_BITS[k.board_fault]
        for b in self._boards:
            if new_tick:
                b.taken = False
            before = b.faults
            if b is struck:
                b.cause = cause
                b.faults = (b.faults & ~_LIVE) | cause
                if cause:
                    b.applied_mv = 0
            if estop:
                b.faults |= _ESTOP_ACTIVE
                b.applied_mv = 0
            if flags & _SYNC_CLEAR:
                # the re-arm after ESTOP (and at boot): CLEAR_FAULTS in a SYNC without ESTOP
                clearable = _CLEARABLE & ~b.cause
                b.faults &= ~clearable if estop else ~(clearable | _ESTOP_ACTIVE)
                if b.armed and before & _DISARMED:
                    self._rearmed(b, now)
            if b.faults != before:
                self._send_status(b)
        if self.lockstep:
            self._plant_watchdog(now)
        if not self._scheduled_faults(now):
            return
        self._answer(counter, now)
        if self.lockstep:
            ticks = self.rig.ticks
            delayed = self._delayed
            while delayed and delayed[0][0] <= ticks:
                _, arbitration_id, data, damaged = delayed.popleft()
                self._transmit(arbitration_id, data, damaged)
            if ticks >= self._next_status_tick:
                self._next_status_tick = ticks + self.status_period_ticks
                for b in self._boards:
                    self._send_status(b)

    def _plant_watchdog(self, now: float) -> None:
        ticks = self.rig.ticks
        for b in self._boards:
            if b.armed and b.plant_silence(ticks) >= self.watchdog_ticks:
                self._trip(b, now, "plant")

    def _rearmed(self, b: _Board, now: float) -> None:
        """``b`` may drive again: its watchdog starts afresh."""
        b.rearms += 1
        b.feed(self.rig.ticks, now, self._awake_ns)

    def _send_mark(self, counter: int) -> None:
        """Lock-step: the answer to SYNC(counter) is complete (sent while the boards are
        silent too: the mark is the test rig's, not a board's)."""
        if self.link.send(TICK_DONE_ID, encode_tick_done(counter)):
            self.marks_sent += 1

    def _scheduled_faults(self, now: float) -> bool:
        """Faults due at this SYNC (emulator time); False when the boards go quiet."""
        k = self.knobs
        t = self.rig.t_s
        if k.stop_after_s is not None and t >= k.stop_after_s:
            self.stopped_at_s = t
            for b in self._boards:
                b.applied_mv = 0  # a dead board drives nothing
            return False
        link = self.link
        if (
            k.error_frames_at_s is not None
            and not self._error_frames_done
            and t >= k.error_frames_at_s
        ):
            self._error_frames_done = True
            for _ in range(k.error_frame_count):
                if link.send_error_frame(CAN_ERR_PROT_BUSERROR, _PROT_ERROR_DATA):
                    self.error_frames_sent += 1
        if k.bus_off_at_s is not None and not self._bus_off_done and t >= k.bus_off_at_s:
            self._bus_off_done = True
            link.send_error_frame(CAN_ERR_BUSOFF, bytes(8))
            self.bus_off_sent += 1
            if self.lockstep:
                silent_ticks = round(k.bus_off_s / self.period_s)
                if silent_ticks > 0:
                    self._bus_off_until_tick = self.rig.ticks + silent_ticks
                    return False
            elif k.bus_off_s > 0.0:
                self._bus_off_until = now + k.bus_off_s
                return False
            link.send_error_frame(CAN_ERR_RESTARTED, bytes(8))
        return True

    def _answer(self, counter: int, now: float) -> None:
        rig = self.rig
        k = self.knobs
        t = rig.t_s
        counts = rig.encoder_counts()
        code, saturated = rig.adc_code()
        enc_status = _ENC_WATCHDOG if self.arm.faults & _WATCHDOG else 0
        if self.homed_at_tick is None:
            enc_status |= _ENC_NOT_HOMED
        enc = encode_encoder(counts, counter, enc_status)
        status = _STR_SATURATED if saturated else 0
        if rig.bridge_fault in _BRIDGE_BITS:
            status |= _BRIDGE_BITS[rig.bridge_fault]
        if self.finger.faults & _WATCHDOG:
            status |= _STR_WATCHDOG
        strain = encode_strain(code, counter, status)
        if k.freeze_arm_after_s is not None and t >= k.freeze_arm_after_s:
            if self._frozen_enc is None:
                self._frozen_enc = self._last_enc or enc
            enc = self._frozen_enc
            self.frozen_repeats += 1
        if k.freeze_finger_after_s is not None and t >= k.freeze_finger_after_s:
            if self._frozen_strain is None:
                self._frozen_strain = self._last_strain or strain
            strain = self._frozen_strain
            self.frozen_repeats += 1
        self._last_enc, self._last_strain = enc, strain
        burst = False
        if k.drop_burst_at_s is not None and t >= k.drop_burst_at_s:
            if self._burst_left is None:
                self._burst_left = k.drop_burst_ticks
            if self._burst_left > 0:
                self._burst_left -= 1
                burst = True
        self._emit(ENCODER_ID, enc, now, burst)
        self._emit(STRAIN_ID, strain, now, burst)
        self.answered = counter
        self.answers += 1

    def _emit(self, arbitration_id: int, data: bytes, now: float, drop: bool) -> None:
        k = self.knobs
        rng = self._rng
        if drop or (k.drop_probability and rng.random() < k.drop_probability):
            self.dropped += 1
            self._log_lost(arbitration_id, "dropped")
            return
        damaged = bool(k.corrupt_probability) and rng.random() < k.corrupt_probability
        if k.delay_s > 0.0 and (k.delay_probability >= 1.0 or rng.random() < k.delay_probability):
            if self.lockstep:  # sent in the answer of a later SYNC, before its mark
                release = float(self.rig.ticks + max(1, round(k.delay_s / self.period_s)))
            else:
                release = now + k.delay_s
            self._delayed.append((release, arbitration_id, data, damaged))
            self.delayed += 1
            self._log_lost(arbitration_id, "delayed")
            return
        self._transmit(arbitration_id, data, damaged)

    def _log_lost(self, arbitration_id: int, how: str) -> None:
        if len(self.lost_log) < _MAX_LOST_KEPT:
            self.lost_log.append((self.rig.ticks, _SENSOR_NAMES[arbitration_id], how))

    def _transmit(self, arbitration_id: int, data: bytes, damaged: bool) -> None:
        if damaged:
            self.corrupted += 1
            self.link.send_damaged(arbitration_id, data, float(self._rng.random()))
        else:
            self.link.send(arbitration_id, data)

    def _on_command(self, b: _Board, data: bytes, now: float) -> None:
        if len(data) != 4:
            b.bad_dlc += 1
            return
        mv, enable, counter = decode_arm_cmd(data)  # both commands share one layout
        if counter != self._sync_counter or b.taken:
            self._ignored(b, enable, counter, now)
            return
        b.taken = True
        before = b.faults
        if not -b.limit_mv <= mv <= b.limit_mv:
            b.out_of_range += 1
            b.faults |= _OUT_OF_RANGE
            b.applied_mv = 0
        else:
            b.valid += 1
            b.feed(self.rig.ticks, now, self._awake_ns)
            b.last_cmd_counter = counter
            if not enable:
                if b.faults & _WATCHDOG:
                    b.faults &= ~_WATCHDOG
                    if b.armed:
                        b.rearms += 1
                b.applied_mv = 0
            elif b.faults & _INHIBIT:
                b.applied_mv = 0
            else:
                b.applied_mv = mv
                if abs(mv) > b.max_abs_applied_mv:
                    b.max_abs_applied_mv = abs(mv)
        if b.faults != before:
            self._send_status(b)

    def _ignored(self, b: _Board, enable: bool, counter: int, now: float) -> None:
        """A command for an older SYNC, or a second one for the newest: not valid, so it
        neither drives nor feeds the watchdog nor re-arms; an ENABLE=0 still stops."""
        if counter != self._sync_counter:
            b.bad_counter += 1
        else:
            b.repeated += 1
        b.strays += 1
        if not enable and b.applied_mv:
            b.applied_mv = 0
            b.stop_obeyed += 1
        # lock-step: the host's commands are its periods when it sends no SYNC
        if self.lockstep and b.armed and b.plant_silence(self.rig.ticks) >= self.watchdog_ticks:
            self._trip(b, now, "commands")

    def _trip(self, b: _Board, now: float, clock_name: str) -> None:
        """The command watchdog of board ``b`` fires: output 0 V, latched."""
        b.watchdog_trips += 1
        if len(self.watchdog_trip_log) < _MAX_TRIPS_KEPT:
            self.watchdog_trip_log.append(
                {
                    "board": b.name,
                    "clock": clock_name,
                    "since_last_cmd_s": now - b.last_valid_wall_s,
                    "awake_since_last_cmd_s": (self._awake_ns - b.last_valid_awake_ns) * 1e-9,
                    "plant_since_last_cmd_s": (self.rig.ticks - b.last_valid_tick) * self.period_s,
                    "stray_commands": b.strays,
                    "plant_t_s": self.rig.t_s,
                    "applied_mv_before": b.applied_mv,
                }
            )
        b.faults |= _WATCHDOG
        b.applied_mv = 0
        self._send_status(b)

    def _advance(self) -> None:
        self.rig.advance(self.arm.applied_mv / 1000.0, self.finger.applied_mv / 1000.0)
        if self.homed_at_tick is None:
            self._check_index()

    def _check_index(self) -> None:
        """Homed once the arm's positions since power-up reach the index (on or across it)."""
        p = self.rig.arm_position_rad
        if p < self._seen_lo_rad:
            self._seen_lo_rad = p
        elif p > self._seen_hi_rad:
            self._seen_hi_rad = p
        if self._seen_lo_rad <= self.index_rad <= self._seen_hi_rad:
            self.homed_at_tick = self.rig.ticks

    def _timers(self, now: float) -> None:
        if not self.lockstep:
            behind = 0
            while now >= self._next_advance:
                self._advance()
                self._next_advance += self.period_s
                behind += 1
                if behind > MAX_SYNC_GAP:  # the host stalled us: do not run away
                    self._next_advance = now + self.period_s
                    self.plant_catchups += 1
                    break
        if self.stopped_at_s is None:  # a board in a bus-off still watches its commands
            for b in self._boards:
                if not b.armed:
                    continue
                if self.lockstep:
                    silent = self._awake_ns - b.last_valid_awake_ns >= self.wall_watchdog_ns
                else:
                    silent = now - b.last_valid_wall_s >= self.wall_watchdog_s
                if silent:
                    self._trip(b, now, "wall")
        dead = self._dead(now)
        if not self.lockstep:  # in lock-step these are counted in SYNCs (_handle_sync)
            if self._bus_off_until and now >= self._bus_off_until:
                self._bus_off_until = 0.0
                self.link.send_error_frame(CAN_ERR_RESTARTED, bytes(8))
                dead = self._dead(now)
            delayed = self._delayed
            while delayed and delayed[0][0] <= now:
                _, arbitration_id, data, damaged = delayed.popleft()
                if not dead:
                    self._transmit(arbitration_id, data, damaged)
        inject = self._inject
        while inject:
            item = inject.popleft()
            if isinstance(item, bytes):
                self.link.send_raw(item)
            else:
                self.link.send(*item)
            self.injected_sent += 1
        if now >= self._next_status:
            self._next_status += self.status_period_s
            if self._next_status <= now:
                self._next_status = now + self.status_period_s
            if not dead:
                for b in self._boards:
                    self._send_status(b)

    def _send_status(self, b: _Board) -> None:
        if self._dead(self.clock()):
            return
        data = encode_arm_status(
            b.applied_mv,
            b.faults,
            b.heartbeat,
            b.last_cmd_counter,
            PROTOCOL_VERSION,
            FIRMWARE_VERSION,
        )
        b.heartbeat = (b.heartbeat + 1) & 0xFF
        if self.link.send(b.status_id, data):
            self.status_sent += 1

    # ------------------------------------------------------------------ results

    def stats(self) -> dict[str, Any]:
        rig = self.rig
        link = self.link
        return {
            "mode": self.mode,
            "link": link.name,
            "watchdog": {
                "plant_ticks": self.watchdog_ticks if self.lockstep else None,
                "wall_s": self.wall_watchdog_s,
            },
            "status_period": {
                "plant_ticks": self.status_period_ticks if self.lockstep else None,
                "wall_s": None if self.lockstep else self.status_period_s,
            },
            "plant": {
                "ticks": rig.ticks,
                "t_s": rig.t_s,
                "arm_position_rad": rig.arm_position_rad,
                "finger_torque_nm": rig.torque_nm,
                "in_contact": rig.in_contact,
            },
            "applied": {
                "arm_v": self.arm.applied_mv / 1000.0,
                "finger_v": self.finger.applied_mv / 1000.0,
            },
            "boards": {b.name: b.as_dict() for b in self._boards},
            "encoder": {"index_rad": self.index_rad, "homed_at_tick": self.homed_at_tick},
            "watchdog_trips": list(self.watchdog_trip_log),
            "syncs": {
                "received": self.syncs,
                "answered": self.answers,
                "last_answered_counter": self.answered,
                "repeats": self.sync_repeats,
                "gaps": self.sync_gaps,
                "resyncs": self.resyncs,
                "bad": self.sync_bad,
            },
            "frames": {
                "rx": self.rx_frames,
                "rx_unknown": self.rx_unknown,
                "rx_ignored_by_link": link.rx_ignored,
                # serial: every frame the decoder dropped, by cause (None on CAN)
                "framing_drops": link.framing_drops(),
                "rx_while_dead": self.rx_while_dead,
                "tx": link.tx_frames,
                "tx_failed": link.tx_failed,
                "status_sent": self.status_sent,
                "marks_sent": self.marks_sent,
            },
            "faults_injected": {
                "dropped": self.dropped,
                "commands_dropped": self.commands_dropped,
                "delayed": self.delayed,
                "corrupted": self.corrupted,
                "frozen_repeats": self.frozen_repeats,
                "error_frames": self.error_frames_sent,
                "bus_off": self.bus_off_sent,
                "stopped_at_s": self.stopped_at_s,
                "lost_log": [list(entry) for entry in self.lost_log],
            },
            "plant_catchups": self.plant_catchups,
            # the process's CPU time (all threads; `gripd emulate`: the emulator's own)
            "process_cpu_s": time.process_time(),
        }
