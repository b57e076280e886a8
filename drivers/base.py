"""The driver interface: one abstract base, thin backends, typed errors.

A driver owns the I/O with the rig (or the simulated rig) and the conversion
of raw sensor values into physical units (its calibration).  The control
loop calls, once per tick and from one thread:

    meas = driver.read()     # non-blocking; the newest sample and its freshness
    driver.write(command)    # both voltages, clamped again to the limits here

``read`` returns the driver's own preallocated :class:`Measurement`, valid until
the next ``read``: nothing is allocated per tick.  ``close`` is idempotent and
writes zero volts first.  Drivers that poll their boards with a SYNC frame
do it in ``sync`` which the loop calls ``sync_lead_s`` before each deadline.
On the stepped clock (``loop.clock: stepped``, test rigs) the loop calls ``sync``
and then ``wait_tick`` until the rig has answered the whole tick.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntFlag
from types import TracebackType
from typing import Any, ClassVar

from mypy_extensions import mypyc_attr

from gripd.config import Config
from gripd.drivers.calibration import Calibration
from gripd.errors import DriverIOError


class SensorStatus(IntFlag):
    """Status bits a driver reports with each measurement."""

    OK = 0
    ENCODER_ERROR = 1 << 0
    BRIDGE_OPEN = 1 << 1
    BRIDGE_SHORT = 1 << 2
    BRIDGE_SATURATED = 1 << 3
    BOARD_WATCHDOG = 1 << 4  # a board zeroed its outputs: no valid command in time
    BUS_ERROR = 1 << 5  # bus-off, error passive, or a link that is down
    BOARD_FAULT = 1 << 6


@dataclass(slots=True)
class Measurement:
    """One tick's sensor readings in physical units."""

    arm_position_rad: float = math.nan
    finger_torque_nm: float = math.nan
    #: when each value was sampled (driver clock, s)
    arm_stamp_s: float = 0.0
    finger_stamp_s: float = 0.0
    #: a new sample arrived for this tick (a repeated or stale counter is not fresh)
    arm_fresh: bool = False
    finger_fresh: bool = False
    #: SensorStatus bits, as a plain int (cheap on the hot path)
    status: int = 0
    #: the arm's encoder has seen its index since power-up (the last ENCODER frame's
    #: NOT_HOMED clear; the simulated rig: always).  Not a status bit: a rig that is not
    #: homed runs, positions counting from the power-up position (the not_homed warning)
    arm_homed: bool = False
    encoder_counts: int = 0
    adc_code: int = 0
    #: control ticks between the sample and the tick it is read in: > 0 when the loop
    #: skipped deadlines after polling the boards (the sample is that much older)
    age_ticks: int = 0


@dataclass(slots=True)
class Command:
    """Both amplifier voltages for one tick."""

    arm_voltage_v: float = 0.0
    finger_voltage_v: float = 0.0
    enable: bool = False
    #: the supervisor is faulted or e-stopped: boards are to hold their outputs off
    #: (SYNC.ESTOP in every SYNC while it is set; the first SYNC after it, CLEAR_FAULTS)
    estop: bool = False


# compiled, the board drivers and the tests subclass it in Python
@mypyc_attr(allow_interpreted_subclasses=True)
class Driver(ABC):
    """Base of every driver; subclasses implement ``_open``, ``_read``, ``_write``, ``_close``."""

    #: the config's driver.kind this class serves
    kind: ClassVar[str] = ""
    #: how long before each deadline ``sync`` must run (0: no sync needed)
    sync_lead_s: float = 0.0

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self._arm_limit = cfg.limits.arm_voltage_v
        self._finger_limit = cfg.limits.finger_voltage_v
        self._meas = Measurement()
        self._zero = Command()
        self.calibration = Calibration(cfg)
        self._opened = False
        self._closed = False
        #: commands whose voltages were outside the limits (clamped here)
        self.clamped_writes = 0
        #: the last voltages handed to the device (V)
        self.last_arm_voltage_v = 0.0
        self.last_finger_voltage_v = 0.0

    # ------------------------------------------------------------------ template methods

    def open(self) -> None:
        """Open the device; raises DriverOpenError with the reason when it cannot."""
        if self._opened:
            return
        self.calibration.load()
        self._open()
        self._opened = True
        self._closed = False

    def read(self) -> Measurement:
        """The newest measurement (non-blocking)."""
        self._read(self._meas)
        return self._meas

    def sync(self, tick: int) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Ask the boards for the samples of ``tick`` (drivers with a SYNC frame)."""

    def wait_tick(self, tick: int, timeout_s: float) -> bool:
        """Stepped clock: wait up to ``timeout_s`` until the rig has answered ``tick``.

        True once it has.  A driver without a wire (the simulated rig answers in
        ``read``) is always ready.
        """
        return True

    def skipped(self, periods: int) -> None:  # noqa: B027 - optional hook
        """The loop skipped ``periods`` deadlines (an overrun); a real rig needs nothing."""

    def write(self, command: Command) -> None:
        """Apply both voltages, clamped to the configured limits (the last line of defence)."""
        a = command.arm_voltage_v
        f = command.finger_voltage_v
        la, lf = self._arm_limit, self._finger_limit
        if not (-la <= a <= la) or not (-lf <= f <= lf):
            # NaN fails both comparisons and lands here too: it becomes 0 V
            self.clamped_writes += 1
            a = 0.0 if a != a else (la if a > la else (-la if a < -la else a))
            f = 0.0 if f != f else (lf if f > lf else (-lf if f < -lf else f))
            command = Command(a, f, command.enable, command.estop)
        self._write(command)
        self.last_arm_voltage_v = command.arm_voltage_v
        self.last_finger_voltage_v = command.finger_voltage_v

    def close(self) -> None:
        """Write zero volts, then release the device.  Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        if self._opened:
            try:
                self._write(self._zero)
                self.last_arm_voltage_v = self.last_finger_voltage_v = 0.0
            except DriverIOError:
                pass  # the device is gone: nothing more can be written
            finally:
                self._opened = False
                self._close()

    def recover(self) -> str | None:
        """Reopen the link after a link fault (``bus_error``: a latched bus-off, a port
        that vanished); None once it is open again, else why not.  ``reset`` calls it in
        FAULT only (outputs zero), and the readings that follow decide whether the rig
        comes back (docs/lifecycle.md).  A driver without a link has nothing to reopen."""
        return f"the {self.kind} driver has no link to reopen"

    def clear_faults(self) -> str | None:
        """Ask the boards to clear their latched faults whose cause is gone (``board_fault``:
        CLEAR_FAULTS in the next SYNC, with ESTOP while the commands say estop); None once
        asked, else why not.  ``reset`` calls it in FAULT only.  Until a board that showed
        a fault has sent a status after that SYNC went out, the readings still say
        BOARD_FAULT (a status from before the clear is no answer to it).  A driver without
        boards has nothing to clear."""
        return f"the {self.kind} driver has no boards to clear"

    def board_faults(self) -> str:
        """What the boards report that faults the rig (``board_fault``), e.g. ``arm:
        amp_fault``, for a refused reset's message; empty when nothing."""
        return ""

    def counters(self) -> tuple[int, int, int]:
        """Running totals for the health warnings (gripd.health), read once a second:
        (link errors, board status frames that confirmed our latest commands, frames
        that did not).  A driver without a link has none."""
        return (0, 0, 0)

    def health(self) -> dict[str, Any]:
        """Counters about the link (frames, errors, ...) for the state and the stats."""
        return {
            "clamped_writes": self.clamped_writes,
            "last_arm_voltage_v": self.last_arm_voltage_v,
            "last_finger_voltage_v": self.last_finger_voltage_v,
        }

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ hooks

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _read(self, meas: Measurement) -> None: ...

    @abstractmethod
    def _write(self, command: Command) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...
