"""Safety: per-tick plausibility and limit checks (the fault registry: gripd.faults).

Every fault goes through one path (``Supervisor.fault``): latched, outputs
zero on the same tick, reason kept.  This module decides *whether* a tick's
measurement is a fault; it never touches outputs itself.
"""

from __future__ import annotations

import math

from gripd.config import Config
from gripd.drivers.base import Measurement, SensorStatus
from gripd.faults import CODE_TABLE

#: fault codes whose cause the measurement shows (checked again before a reset)
SENSOR_FAULTS = frozenset(c.code for c in CODE_TABLE if c.cause_in_measurement)


_STATUS_FAULTS = (
    (SensorStatus.BRIDGE_OPEN, "bridge_open", "strain-gauge bridge open (broken wire)"),
    (SensorStatus.BRIDGE_SHORT, "bridge_short", "strain-gauge bridge shorted"),
    (SensorStatus.BRIDGE_SATURATED, "bridge_saturated", "strain-gauge ADC saturated"),
    (SensorStatus.ENCODER_ERROR, "encoder_error", "the encoder reports an error"),
    (SensorStatus.BOARD_WATCHDOG, "board_watchdog", "a board's command watchdog tripped"),
    (SensorStatus.BUS_ERROR, "bus_error", "the bus is down (bus-off or link lost)"),
    (SensorStatus.BOARD_FAULT, "board_fault", "an I/O board reports a fault"),
)


def _finite(x: float) -> bool:
    """``math.isfinite``, in arithmetic: x - x is 0.0 for every finite x, NaN for ±inf and NaN.

    Compiled, ``math.isfinite`` is a call through the math module with a boxed float.
    """
    return x - x == 0.0


class SafetyMonitor:
    """Checks one measurement per tick; ``check`` returns (code, message) or None."""

    def __init__(self, cfg: Config) -> None:
        lim = cfg.limits
        self.period_s = cfg.rig.period_s
        self.stale_ticks = cfg.safety.stale_ticks
        self.max_step_rad = cfg.safety.max_encoder_step_rad
        self.pos_min = lim.arm_position_min_rad
        self.pos_max = lim.arm_position_max_rad
        self.vel_max = lim.arm_velocity_max_rad_s
        self.torque_max = lim.finger_torque_max_nm
        #: readings that were not fresh, since start (the health warnings' figure)
        self.arm_lost = 0
        self.finger_lost = 0
        self.reset()

    def reset(self) -> None:
        self.arm_stale = 0
        self.finger_stale = 0
        self._last_pos = math.nan
        self._last_tick = 0
        self.velocity_rad_s = 0.0

    def check(self, m: Measurement, tick: int = 0) -> tuple[str, str] | None:
        """Problems of this tick's measurement (``tick``: the control tick), worst first."""
        if m.status:
            for bit, code, msg in _STATUS_FAULTS:
                if m.status & bit:
                    return code, msg
        if m.arm_fresh:
            self.arm_stale = 0
            pos = m.arm_position_rad
            if not _finite(pos):
                return "arm_implausible", f"arm position is {pos}"
            last = self._last_pos
            if last == last:  # not NaN
                # control periods since the previous reading: more than one after skipped
                # deadlines or lost frames, so neither the jump limit nor the velocity is
                # overstated (counted in ticks: driver stamps may be wall-clock times)
                n = tick - self._last_tick
                if n < 1:
                    n = 1
                step = pos - last
                limit = self.max_step_rad * n
                if step > limit or step < -limit:
                    return "arm_implausible", (
                        f"encoder jumped {step:+.4g} rad in {n} tick(s) "
                        f"(max {self.max_step_rad:g} per tick)"
                    )
                self.velocity_rad_s = step / (n * self.period_s)
            self._last_pos = pos
            self._last_tick = tick
        else:
            self.arm_stale += 1
            self.arm_lost += 1
            if self.arm_stale >= self.stale_ticks:
                return "arm_stale", f"no fresh encoder reading for {self.arm_stale} ticks"
        if m.finger_fresh:
            self.finger_stale = 0
            if not _finite(m.finger_torque_nm):
                return "finger_implausible", f"finger torque is {m.finger_torque_nm}"
        else:
            self.finger_stale += 1
            self.finger_lost += 1
            if self.finger_stale >= self.stale_ticks:
                return (
                    "finger_stale",
                    f"no fresh strain-gauge reading for {self.finger_stale} ticks",
                )
        pos = m.arm_position_rad
        if pos < self.pos_min or pos > self.pos_max:
            return "arm_position_limit", (
                f"arm at {pos:.4f} rad, outside [{self.pos_min:g}, {self.pos_max:g}]"
            )
        v = self.velocity_rad_s
        if v > self.vel_max or v < -self.vel_max:
            return "arm_velocity_limit", f"arm moving at {v:+.3f} rad/s (max {self.vel_max:g})"
        tq = m.finger_torque_nm
        if tq > self.torque_max or tq < -self.torque_max:
            return "torque_limit", f"finger torque {tq:+.4f} N·m (max {self.torque_max:g})"
        return None

    def predicted_position_rad(self, tick: int) -> float:
        """The arm position at ``tick`` extrapolated from the last fresh reading."""
        return self._last_pos + self.velocity_rad_s * (tick - self._last_tick) * self.period_s

    def cause_present(self, code: str, m: Measurement) -> bool:
        """Whether the cause of ``code`` still shows in the latest measurement."""
        if code not in SENSOR_FAULTS:
            return False
        if code in ("arm_stale", "arm_implausible"):
            return not m.arm_fresh or not _finite(m.arm_position_rad)
        if code in ("finger_stale", "finger_implausible"):
            return not m.finger_fresh or not _finite(m.finger_torque_nm)
        for bit, c, _ in _STATUS_FAULTS:
            if c == code:
                return bool(m.status & bit)
        if code == "arm_position_limit":
            return not (self.pos_min <= m.arm_position_rad <= self.pos_max)
        if code == "torque_limit":
            return not (-self.torque_max <= m.finger_torque_nm <= self.torque_max)
        return False
