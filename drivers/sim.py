"""The simulated driver: the ``sim`` rig behind the driver interface.

The plant advances exactly one period per ``read`` (with the voltages of the
last ``write`` held), both in real time (the loop paces the ticks) and in
lock-step virtual time (`gripd simulate`).  When the real-time loop skips
deadlines (an overrun) the plant also advances through the skipped periods,
as a real one would.  Raw readings (encoder counts, ADC codes) go through the
same :class:`Calibration` as the real drivers.

Fault knobs (``driver.faults`` in the config, or ``driver.faults`` at run
time for in-process tests) freeze a sensor, drop readings, emit NaN or
out-of-range values, add latency, open/short/saturate the bridge, make
``write`` fail, or stall ``read`` (a hung bus).
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, fields
from typing import Final

import numpy as np
from mypy_extensions import mypyc_attr

from gripd.config import Config, SimFaults
from gripd.drivers.base import Command, Driver, Measurement, SensorStatus
from gripd.errors import DriverIOError
from gripd.sim.rig import SimRig


@mypyc_attr(native_class=False)  # its __setattr__ keeps `idle`: a plain Python class
@dataclass
class FaultKnobs:
    """Mutable copy of :class:`gripd.config.SimFaults` (same fields)."""

    freeze_arm_after_s: float | None = None
    freeze_finger_after_s: float | None = None
    drop_probability: float = 0.0
    nan_after_s: float | None = None
    out_of_range_after_s: float | None = None
    latency_ticks: int = 0
    bridge_fault: str | None = None
    bridge_fault_after_s: float = 0.0
    write_fail_after_s: float | None = None
    stall_after_s: float | None = None
    stall_s: float = 2.0
    crash_after_s: float | None = None
    #: no knob set (maintained by __setattr__)
    idle: bool = True

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        if name != "idle" and "stall_s" in self.__dict__:
            self._update_idle()

    def __post_init__(self) -> None:
        self._update_idle()

    def _update_idle(self) -> None:
        # recomputed on every change so that the hot path tests one bool
        object.__setattr__(
            self,
            "idle",
            (
                self.freeze_arm_after_s is None
                and self.freeze_finger_after_s is None
                and not self.drop_probability
                and self.nan_after_s is None
                and self.out_of_range_after_s is None
                and not self.latency_ticks
                and self.bridge_fault is None
                and self.stall_after_s is None
                and self.crash_after_s is None
            ),
        )

    @classmethod
    def from_config(cls, f: SimFaults) -> FaultKnobs:
        return cls(**{fl.name: getattr(f, fl.name) for fl in fields(cls) if fl.name != "idle"})


_SATURATED: Final = int(SensorStatus.BRIDGE_SATURATED)


def _after(t_s: float, at: float | None) -> bool:
    return at is not None and t_s >= at


class SimDriver(Driver):
    kind = "sim"

    def __init__(self, cfg: Config) -> None:
        super().__init__(cfg)
        self.rig = SimRig(cfg)
        faults = cfg.driver.faults if cfg.driver.kind == "sim" else SimFaults()
        self.faults = FaultKnobs.from_config(faults)
        self._rng = np.random.default_rng(cfg.sim.seed + 1)
        self._cmd_arm = 0.0
        self._cmd_finger = 0.0
        self._started = False
        self._delay: collections.deque[tuple[int, int, bool, float]] = collections.deque()
        self._stalled = False
        self.writes = 0

    def _open(self) -> None:
        # the simulated rig knows its absolute position: homed from the first reading
        self._meas.arm_homed = True

    def _close(self) -> None:
        pass

    def _read(self, meas: Measurement) -> None:
        rig = self.rig
        if self._started:
            rig.advance(self._cmd_arm, self._cmd_finger)
        self._started = True
        if self.faults.idle:
            # the hot path: no fault knob set (one cleared at run time may leave the bridge)
            if rig.bridge_fault is not None:
                rig.bridge_fault = None
            counts = rig.encoder_counts()
            code, saturated = rig.adc_code()
            cal = self.calibration
            t = rig.t_s
            meas.status = _SATURATED if saturated else 0
            meas.arm_fresh = meas.finger_fresh = True
            meas.encoder_counts = counts
            meas.arm_position_rad = counts * cal.resolution_rad
            meas.arm_stamp_s = meas.finger_stamp_s = t
            meas.adc_code = code
            meas.finger_torque_nm = (code - cal.offset_counts) * cal.gain_nm_per_count
            return
        self._read_with_faults(meas)

    def _read_with_faults(self, meas: Measurement) -> None:
        rig = self.rig
        t = rig.t_s
        k = self.faults
        if _after(t, k.crash_after_s):
            raise RuntimeError("simulated crash (driver.faults.crash_after_s)")
        if k.stall_after_s is not None and t >= k.stall_after_s and not self._stalled:
            self._stalled = True
            time.sleep(k.stall_s)  # deliberately blocking: this knob simulates a hung bus
        rig.bridge_fault = (
            k.bridge_fault if (k.bridge_fault and t >= k.bridge_fault_after_s) else None
        )
        counts = rig.encoder_counts()
        code, saturated = rig.adc_code()
        stamp = t
        if k.latency_ticks:
            self._delay.append((counts, code, saturated, t))
            if len(self._delay) <= k.latency_ticks:
                meas.arm_fresh = meas.finger_fresh = False
                return
            counts, code, saturated, stamp = self._delay.popleft()
        arm_fresh = not _after(t, k.freeze_arm_after_s)
        finger_fresh = not _after(t, k.freeze_finger_after_s)
        if k.drop_probability and self._rng.random() < k.drop_probability:
            arm_fresh = finger_fresh = False
        status = 0
        if rig.bridge_fault == "open":
            status |= SensorStatus.BRIDGE_OPEN
        elif rig.bridge_fault == "short":
            status |= SensorStatus.BRIDGE_SHORT
        if saturated:
            status |= SensorStatus.BRIDGE_SATURATED
        meas.status = int(status)
        meas.arm_fresh = arm_fresh
        meas.finger_fresh = finger_fresh
        cal = self.calibration
        if arm_fresh:
            meas.encoder_counts = counts
            meas.arm_position_rad = cal.position_rad(counts)
            meas.arm_stamp_s = stamp
        if finger_fresh:
            meas.adc_code = code
            meas.finger_torque_nm = cal.torque_nm(code)
            meas.finger_stamp_s = stamp
        if _after(t, k.out_of_range_after_s):
            meas.arm_position_rad = 1.0e6
        if _after(t, k.nan_after_s):
            meas.arm_position_rad = meas.finger_torque_nm = math.nan

    def skipped(self, periods: int) -> None:
        """The real plant would have kept moving on the held voltages: so does this one."""
        for _ in range(periods):
            self.rig.advance(self._cmd_arm, self._cmd_finger)

    def _write(self, command: Command) -> None:
        if _after(self.rig.t_s, self.faults.write_fail_after_s):
            raise DriverIOError("simulated write failure (driver.faults.write_fail_after_s)")
        self._cmd_arm = command.arm_voltage_v
        self._cmd_finger = command.finger_voltage_v
        self.writes += 1

    def health(self) -> dict[str, object]:
        h = super().health()
        h.update(sim_t_s=self.rig.t_s, event_substep_ticks=self.rig.event_substep_ticks)
        return h
