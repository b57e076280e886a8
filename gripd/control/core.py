"""The control core: both loops, their modes and saturation.  Pure code, no I/O.

Each tick the loop calls ``step(t_s, position_rad, torque_nm)``; the core
evaluates the references, runs the compensators and leaves the applied
(saturated) and desired voltages in attributes.  Mode changes (a controller
switched on, a new reference) are method calls made on the control thread
between ticks; a controller that starts is initialised on its first tick so
that the voltage does not jump (bumpless).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Final

from gripd.config import Config
from gripd.control.arm_model import arm_step
from gripd.control.compensator import Compensator
from gripd.control.design import (
    DiscreteCompensator,
    GpiGains,
    PidGains,
    antiwindup_polynomial,
    gpi_gains,
    pid_gains,
    pole_placement,
    tustin,
)
from gripd.control.references import Move

#: the breakaway ramp starts this far past the model's static level (detection slack)
_RAMP_MARGIN: Final = 1.05
#: holding this long after a move's end in the wrong count (not the one nearest the
#: reference), the arm is moved one count (s)
_RESEAT_AFTER_S: Final = 0.2


class ArmMode(IntEnum):
    OFF = 0
    TRACK = 1


class FingerMode(IntEnum):
    OFF = 0
    VOLTAGE = 1
    TORQUE = 2


# the modes step() tests every tick, as C globals when compiled (not a lookup by name)
_TRACK: Final = ArmMode.TRACK
_TORQUE: Final = FingerMode.TORQUE
_VOLTAGE: Final = FingerMode.VOLTAGE


@dataclass(frozen=True)
class LoopDesign:
    """Everything designed for one loop."""

    gains: GpiGains | PidGains
    discrete: DiscreteCompensator
    observer: tuple[float, float, float]


def design_loop(cfg: Config, loop: str) -> LoopDesign:
    """Design the arm ("arm") or finger ("finger") loop from the config."""
    ctl = cfg.controller
    lg = ctl.arm if loop == "arm" else ctl.finger
    if loop == "arm":
        rho1, rho2 = cfg.model.arm.a_rad_per_v_s2, cfg.model.arm.b_per_s
    else:
        rho1, rho2 = cfg.model.finger.a_nm_per_v_s2, cfg.model.finger.b_per_s
    return _design(
        ctl.kind,
        ctl.discretisation,
        rho1,
        rho2,
        lg.poles_rad_s,
        lg.antiwindup_poles_rad_s or 2.0 * lg.poles_rad_s,
        ctl.pid.derivative_filter_ratio,
        cfg.rig.period_s,
    )


@functools.lru_cache(maxsize=64)
def _design(
    kind: str,
    discretisation: str,
    rho1: float,
    rho2: float,
    poles_rad_s: float,
    antiwindup_rad_s: float,
    filter_ratio: float,
    period_s: float,
) -> LoopDesign:
    # memoised (the design is immutable): numpy's polynomials cost ~0.6 ms a loop, and a
    # batch of perturbed plants designs the same controllers trial after trial
    gains: GpiGains | PidGains
    if kind == "gpi":
        gains = gpi_gains(rho1, rho2, poles_rad_s)
        if discretisation == "pole_placement":
            discrete = pole_placement(rho1, rho2, poles_rad_s, period_s)
        else:
            num, lag = gains.continuous()
            discrete = tustin(num, lag, period_s)
    else:
        gains = pid_gains(rho1, rho2, poles_rad_s, filter_ratio)
        num, lag = gains.continuous()
        discrete = tustin(num, lag, period_s)
    return LoopDesign(gains, discrete, antiwindup_polynomial(antiwindup_rad_s, period_s))


def coupling_v_per_nm(cfg: Config) -> float:
    """1/(k n) of eq. (6): the voltage that cancels 1 N·m of coupling torque."""
    fh = cfg.hardware.finger
    return 1.0 / (fh.motor_torque_constant_nm_per_v * fh.gear_ratio)


class ControlCore:
    """Both loops.  Attributes after ``step``: references, desired and applied voltages."""

    def __init__(self, cfg: Config) -> None:
        self.period_s = cfg.rig.period_s
        self.arm_limit_v = cfg.limits.arm_voltage_v
        self.finger_limit_v = cfg.limits.finger_voltage_v
        self.arm_design = design_loop(cfg, "arm")
        self.finger_design = design_loop(cfg, "finger")
        self._arm = Compensator(self.arm_design.discrete, self.arm_design.observer)
        self._finger = Compensator(self.finger_design.discrete, self.finger_design.observer)
        ff = cfg.controller.feedforward
        ag, fg = self.arm_design.gains, self.finger_design.gains
        self._arm_ffa = ag.ff_acc if ff else 0.0
        self._arm_ffv = ag.ff_vel if ff else 0.0
        self._fin_ffa = fg.ff_acc if ff else 0.0
        self._fin_ffv = fg.ff_vel if ff else 0.0
        self._coupling = coupling_v_per_nm(cfg) if cfg.controller.coupling_compensation else 0.0
        self._init_arm_friction(cfg)
        self.arm_mode = ArmMode.OFF
        self.finger_mode = FingerMode.OFF
        self.arm_ref = Move.hold(0.0)
        self.torque_ref = Move.hold(0.0)
        self.finger_open_loop_v = 0.0
        self._arm_start = False
        self._finger_start = False
        self.arm_voltage_v = 0.0
        self.finger_voltage_v = 0.0
        self.arm_desired_v = 0.0
        self.finger_desired_v = 0.0

    def _init_arm_friction(self, cfg: Config) -> None:
        """Friction compensation and the count observer of the arm loop (docs/control.md 4b)."""
        fr = cfg.controller.arm_friction
        am = cfg.model.arm
        a2 = am.a_rad_per_v_s2
        #: the model's Coulomb and static friction in volts (0: compensation off)
        self._coulomb_v = am.coulomb_rad_s2 / a2 if fr.compensation else 0.0
        self._static_v = am.stiction_ratio * self._coulomb_v
        self._kinetic_share = 1.0 / am.stiction_ratio
        self._inv_smooth_s_per_rad = 1.0 / fr.smoothing_rad_s
        self._ramp_v = fr.breakaway_ramp_v_per_s * self.period_s
        self._half_count_rad = 0.5 * cfg.hardware.arm.encoder_resolution_rad
        self._leak = math.exp(-self.period_s / fr.hold_leak_s) if fr.hold_leak_s > 0.0 else 1.0
        #: a move from rest: its direction until the encoder shows the arm moving
        self._start_dir = 0.0
        self._start_rad = math.nan
        self._reseat = False
        #: the direction of the move the arm is seen making (0: none)
        self._moving_dir = 0.0
        # the observer: the model's arm, corrected into the measured count
        self._observer = fr.observer
        self._obs_gain_per_s = fr.observer_gain / self.period_s
        self._obs_a2 = a2
        self._obs_b2 = am.b_per_s
        self._obs_coulomb = am.coulomb_rad_s2
        self._obs_static = am.coulomb_rad_s2 * am.stiction_ratio
        self._obs_rad = math.nan
        self._obs_rad_s = 0.0
        self._obs_t_s = 0.0
        #: the observer's arm position on the last tick (NaN before its first)
        self.arm_estimate_rad = math.nan
        #: what the model's drive misses (rad/s²): friction or gain not as identified
        self._obs_bias = 0.0
        self._obs_bias_gain_per_s2 = fr.observer_bias_gain / self.period_s**2

    # ----------------------------------------------------------------- mode changes

    def arm_track(self, move: Move) -> None:
        """Track ``move``; the compensator starts bumplessly if the arm was off."""
        d = 0.0 if move.end == move.start else (1.0 if move.end > move.start else -1.0)
        if d != self._moving_dir:
            # a hold, a move from rest or a reversal: friction is static until the arm
            # is seen moving (a move the same way as the one under way just goes on)
            self._moving_dir = 0.0
            self._start_dir = d if self._coulomb_v else 0.0
            self._start_rad = math.nan
            self._reseat = False
        self.arm_ref = move
        if self.arm_mode is not ArmMode.TRACK:
            self.arm_mode = ArmMode.TRACK
            self._arm_start = True

    def arm_off(self) -> None:
        self.arm_mode = ArmMode.OFF
        self._start_dir = self._moving_dir = 0.0
        self._reseat = False

    def finger_voltage(self, voltage_v: float) -> None:
        """Open-loop finger voltage (approach, release)."""
        self.finger_mode = FingerMode.VOLTAGE
        self.finger_open_loop_v = voltage_v

    def finger_torque(self, move: Move) -> None:
        """Track the torque reference ``move``; bumpless from whatever was applied."""
        self.torque_ref = move
        if self.finger_mode is not FingerMode.TORQUE:
            self.finger_mode = FingerMode.TORQUE
            self._finger_start = True

    def finger_off(self) -> None:
        self.finger_mode = FingerMode.OFF

    def all_off(self) -> None:
        self.arm_off()
        self.finger_off()
        self.arm_voltage_v = self.finger_voltage_v = 0.0
        self.arm_desired_v = self.finger_desired_v = 0.0

    # ----------------------------------------------------------------- the arm's friction

    def _arm_friction(self, t_s: float, position_rad: float, error_rad: float) -> float:
        """This tick's friction feed-forward (V); may move the compensator's held output.

        ``position_rad`` is the measured position, ``error_rad`` what the loop sees.
        """
        ref = self.arm_ref
        rate = ref.rate
        d = self._start_dir
        if d:
            # a move from rest: static friction holds the arm until it breaks away
            if self._start_rad != self._start_rad:
                self._start_rad = position_rad
            s = rate * d * self._inv_smooth_s_per_rad
            ff = self._coulomb_v * d * (1.0 if s > 1.0 else (s if s > 0.0 else 0.0))
            arm = self._arm
            if (position_rad - self._start_rad) * d > self._half_count_rad:
                # the encoder shows it moving: the friction is kinetic now, the held
                # voltage that broke it away divided by the stiction ratio; from here the
                # Coulomb feed-forward carries the model's share of it (bumpless)
                self._start_dir = 0.0
                self._reseat = False
                self._moving_dir = d
                w = arm.state[0]
                arm.shift((ff + w) * self._kinetic_share - self._coulomb_v * d - w)
            else:
                if self._reseat:
                    arm.shift(self._ramp_v * d)
                elif (
                    self._ramp_v
                    and rate * d > 0.0
                    and arm.desired * d > self._static_v * _RAMP_MARGIN
                    and error_rad * d > 0.0
                ):
                    # past the model's breakaway, lagging, still not moving: the friction
                    # is higher than the model's, so climb to it instead of integrating
                    arm.shift(self._ramp_v * d)
                return ff
        m = self._moving_dir
        if not m:
            if rate == 0.0 and ref.accel == 0.0:
                h = self._half_count_rad
                e = ref.value - position_rad
                if (e > h or e < -h) and self._ramp_v and t_s - ref.end_s > _RESEAT_AFTER_S:
                    # held in a count that is not the nearest to the reference: break
                    # away toward it (ramp), and stop there (the handover leaves ~0 V)
                    self._start_dir = 1.0 if e > 0.0 else -1.0
                    self._start_rad = position_rad
                    self._reseat = True
                elif -h < error_rad < h:
                    self._arm.leak(self._leak)
            return 0.0
        if ref.done(t_s):
            self._moving_dir = 0.0
            return 0.0
        s = rate * m * self._inv_smooth_s_per_rad
        if s < 1.0 and ref.accel * m < 0.0:
            # the end of the move: the feed-forward fades out with the reference's speed
            return self._coulomb_v * m * (s if s > 0.0 else 0.0)
        return self._coulomb_v * m

    def _observe(self, t_s: float, position_rad: float, measured: bool) -> float:
        """The arm position the model expects, kept inside the measured encoder count."""
        x, w = self._obs_rad, self._obs_rad_s
        if x != x:  # first tick: the arm at rest at the count's centre
            x, w = position_rad, 0.0
            self._obs_bias = 0.0
        else:
            # since the last tick: more than a period when the loop skipped deadlines
            # (the amplifier held the voltage all along)
            dt = t_s - self._obs_t_s
            x, w = arm_step(
                x,
                w,
                self._obs_a2 * self.arm_voltage_v + self._obs_bias,
                self._obs_b2,
                self._obs_coulomb,
                self._obs_static,
                dt if dt > 0.0 else self.period_s,
            )
        self._obs_t_s = t_s
        if not measured:
            # no reading this tick: the model's prediction is the best guess there is
            self._obs_rad, self._obs_rad_s = x, w
            self.arm_estimate_rad = x
            return x
        h = self._half_count_rad
        edge = position_rad - h if x < position_rad - h else position_rad + h
        if x < position_rad - h or x > position_rad + h:
            c = edge - x
            if -16.0 * h < c < 16.0 * h:
                # the model is off: part of the correction goes into velocity and bias
                w += c * self._obs_gain_per_s
                self._obs_bias += c * self._obs_bias_gain_per_s2
            # (more than eight counts is a jump of the reading, an old or lost sample,
            # not the model's error: the estimate just follows it)
            x = edge
        self._obs_rad, self._obs_rad_s = x, w
        self.arm_estimate_rad = x
        return x

    # ----------------------------------------------------------------- the tick

    def step(
        self, t_s: float, position_rad: float, torque_nm: float, position_measured: bool = True
    ) -> None:
        """Compute both voltages for this tick from the measurements.

        ``position_measured`` false: ``position_rad`` is a guess (a lost or old reading),
        which the arm's observer does not correct itself with.
        """
        # both references run in every mode: the record shows Γ* from the start (Fig. 8d)
        self.arm_ref.update(t_s)
        self.torque_ref.update(t_s)
        if self.arm_mode is _TRACK:
            ref = self.arm_ref
            offset = self._arm_ffa * ref.accel + self._arm_ffv * ref.rate
            if self._arm_start:
                self._arm.reset(self.arm_voltage_v - offset)
                self._arm_start = False
                self._obs_rad = math.nan
            err = ref.value - (
                self._observe(t_s, position_rad, position_measured)
                if self._observer
                else position_rad
            )
            if self._coulomb_v:
                offset += self._arm_friction(t_s, position_rad, err)
            self.arm_voltage_v = self._arm.step(err, offset, self.arm_limit_v)
            self.arm_desired_v = self._arm.desired
        else:
            self.arm_voltage_v = self.arm_desired_v = 0.0

        mode = self.finger_mode
        if mode is _TORQUE:
            ref = self.torque_ref
            offset = (
                self._fin_ffa * ref.accel + self._fin_ffv * ref.rate + self._coupling * torque_nm
            )
            if self._finger_start:
                self._finger.reset(self.finger_voltage_v - offset)
                self._finger_start = False
            self.finger_voltage_v = self._finger.step(
                ref.value - torque_nm, offset, self.finger_limit_v
            )
            self.finger_desired_v = self._finger.desired
        elif mode is _VOLTAGE:
            v = self.finger_open_loop_v
            lim = self.finger_limit_v
            self.finger_desired_v = v
            self.finger_voltage_v = lim if v > lim else (-lim if v < -lim else v)
        else:
            self.finger_voltage_v = self.finger_desired_v = 0.0
