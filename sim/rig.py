"""The simulated rig: arm, flexible finger, object, encoder and strain-gauge bridge.

Physics (paper section 2, NOTES.md):

* Arm, eq. (19): θ'' = A2 u - B2 θ' - ξ2 sgn, with Coulomb friction per (5)
  and stiction (at rest the arm stays put while |A2 u| <= stiction_ratio ξ2).
  With u held over a period (zero-order hold) and the friction sign fixed the
  motion has a closed form, so the arm is integrated *exactly*: a zero
  crossing of the velocity is found analytically, the stiction test applied
  there, and the rest of the step integrated in the new regime.
* Finger, eq. (4)/(7) in output coordinates: the motor θm with gain A1,
  damping B1, Coulomb friction ξ0 (with stiction) and the beam's coupling
  torque Γ seen through the gear (Γ/(J n²) = κ Γ with κ = A1/(k n)); the beam
  as a massless rotational spring c = 3EI/l with structural damping and a
  lumped tip mass M = m_eq l² (m_eq = 33/140 of the strip's mass plus any tip
  mass); the object as a one-sided spring-dashpot (Ke, Ce) at tip angle θe,
  eqs. (8)-(15).  The strain gauges measure Γ = c (θm - θt) at the root.
* Integration of the finger: a fixed sub-step h chosen from the stiffest
  mode, h <= 0.25 / ω_contact with ω_contact = sqrt((Ke + c)/M), so contact
  onset and loss and friction stick/slip are resolved to a quarter of a
  contact oscillation.  Within one mode (contact on/off, motor sliding or
  stuck) the dynamics are linear with constant inputs, so each sub-step uses
  the exact (matrix-exponential) transition.  N identical linear sub-steps
  compose to one period map; a tick that cannot change mode is advanced by
  that composite map in one go (the same result as N sub-steps), and a tick
  near an event (tip close to the surface, motor velocity near zero) is
  walked sub-step by sub-step.
* Sensors: the encoder quantises θ to its resolution (counts); the bridge
  turns Γ into root strain ε = 6Γ/(E b h²), a half bridge with two active
  gauges gives V = Vex·GF·ε/2, the amplifier multiplies by its gain and adds
  offset and white noise, and the ADC quantises and clips (saturation flag).
  Converting counts back to physical units is the driver's calibration.

Deterministic: all noise comes from one seeded numpy generator.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy.linalg import expm

from gripd.config import Config
from gripd.control.arm_model import arm_step

#: Rayleigh's equivalent tip mass of a cantilever, as a fraction of the strip's mass
_CANTILEVER_MASS_FRACTION = 33.0 / 140.0
_NOISE_BLOCK: Final = 4096
#: the paper's ξ1 (N·m/s²): the finger's default friction is ξ0 = ξ1 / c
_PAPER_XI1_NM_S2 = 2.02


@dataclass(frozen=True)
class FingerPhysics:
    """Derived constants of the finger (SI units)."""

    stiffness_nm_per_rad: float  # c = 3EI/l (after stiffness_scale)
    nominal_stiffness_nm_per_rad: float
    tip_inertia_kg_m2: float  # M
    beam_damping_nm_s_per_rad: float
    motor_gain_rad_per_v_s2: float  # A1
    motor_coulomb_rad_s2: float  # ξ0 = ξ1 / c
    coupling_rad_s2_per_nm: float  # κ = A1 / (k n)
    torque_per_strain_nm: float  # E b h² / 6
    contact_rad_s: float  # sqrt((Ke + c)/M)


def finger_physics(cfg: Config) -> FingerPhysics:
    beam = cfg.hardware.finger.beam
    inertia_area = beam.width_m * beam.thickness_m**3 / 12.0
    c_nominal = 3.0 * beam.youngs_modulus_pa * inertia_area / beam.length_m
    c = c_nominal * cfg.sim.finger.stiffness_scale
    strip_mass = beam.density_kg_m3 * beam.width_m * beam.thickness_m * beam.length_m
    m_eq = _CANTILEVER_MASS_FRACTION * strip_mass + beam.tip_mass_kg
    tip_inertia = m_eq * beam.length_m**2
    a1 = cfg.sim.finger.motor_gain_rad_per_v_s2 or cfg.model.finger.a_nm_per_v_s2 / c_nominal
    kn = cfg.hardware.finger.motor_torque_constant_nm_per_v * cfg.hardware.finger.gear_ratio
    ke = cfg.sim.object.stiffness_nm_per_rad if cfg.sim.object.present else 0.0
    xi0 = cfg.sim.finger.coulomb_rad_s2
    if xi0 is None:
        xi0 = _PAPER_XI1_NM_S2 / c_nominal
    return FingerPhysics(
        stiffness_nm_per_rad=c,
        nominal_stiffness_nm_per_rad=c_nominal,
        tip_inertia_kg_m2=tip_inertia,
        beam_damping_nm_s_per_rad=2.0 * beam.damping_ratio * math.sqrt(c * tip_inertia),
        motor_gain_rad_per_v_s2=a1,
        motor_coulomb_rad_s2=xi0,
        coupling_rad_s2_per_nm=a1 / kn,
        torque_per_strain_nm=beam.youngs_modulus_pa * beam.width_m * beam.thickness_m**2 / 6.0,
        contact_rad_s=math.sqrt((ke + c) / tip_inertia),
    )


def substep_s(cfg: Config) -> float:
    """The finger's integration sub-step: a whole number of them fills one period."""
    period = cfg.rig.period_s
    h = 0.25 / finger_physics(cfg).contact_rad_s
    if cfg.sim.max_substep_s is not None:
        h = min(h, cfg.sim.max_substep_s)
    return period / math.ceil(period / h - 1e-9)


def _affine_map(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of x' = A x + B w with w constant over dt."""
    n, m = a.shape[0], b.shape[1]
    phi, gam = _expm_block(a.tobytes(), b.tobytes(), n, m, dt)
    return np.frombuffer(phi).reshape(n, n), np.frombuffer(gam).reshape(n, m)


@functools.lru_cache(maxsize=256)
def _expm_block(a: bytes, b: bytes, n: int, m: int, dt: float) -> tuple[bytes, bytes]:
    # memoised: scipy's expm costs ~10 ms a call, and a batch of cycles (or a test
    # suite) builds the same plant again and again
    big = np.zeros((n + m, n + m))
    big[:n, :n] = np.frombuffer(a).reshape(n, n)
    big[:n, n:] = np.frombuffer(b).reshape(n, m)
    e = expm(big * dt)
    return np.ascontiguousarray(e[:n, :n]).tobytes(), np.ascontiguousarray(e[:n, n:]).tobytes()


class _LinearStep:
    """x <- Φ x + Γ w for one mode, unrolled into plain floats for speed.

    Up to four states (the stuck motor's mode uses the top-left 2 x 2 of Φ, two rows
    of Γ); one float attribute per coefficient, so the compiled plant reads them
    unboxed (a tuple of tuples costs a boxed float per coefficient and tick).
    """

    def __init__(self, phi: np.ndarray, gam: np.ndarray, gd: np.ndarray) -> None:
        p = np.zeros((4, 4))
        g = np.zeros((4, 3))
        d = np.zeros(4)
        n = phi.shape[0]
        p[:n, :n] = phi
        g[:n] = gam
        #: the response to the object's surface moved by 1 rad (sim.object.slide_*);
        #: its own map, so the others stay bit for bit what they were without it
        d[:n] = gd[:, 0]
        pl: list[list[float]] = p.tolist()
        gl: list[list[float]] = g.tolist()
        self.p00, self.p01, self.p02, self.p03 = pl[0]
        self.p10, self.p11, self.p12, self.p13 = pl[1]
        self.p20, self.p21, self.p22, self.p23 = pl[2]
        self.p30, self.p31, self.p32, self.p33 = pl[3]
        self.g00, self.g01, self.g02 = gl[0]
        self.g10, self.g11, self.g12 = gl[1]
        self.g20, self.g21, self.g22 = gl[2]
        self.g30, self.g31, self.g32 = gl[3]
        dl: list[float] = d.tolist()
        self.d0, self.d1, self.d2, self.d3 = dl


class SimRig:
    """The whole plant.  ``advance`` moves it one period; ``sample`` reads the sensors."""

    def __init__(self, cfg: Config) -> None:
        s = cfg.sim
        self.period_s = cfg.rig.period_s
        self.phys = fp = finger_physics(cfg)
        # arm
        self._a2 = s.arm.a_rad_per_v_s2
        self._b2 = s.arm.b_per_s
        self._xi2 = s.arm.coulomb_rad_s2
        self._xi2_static = s.arm.coulomb_rad_s2 * s.arm.stiction_ratio
        self._arm_vmax = cfg.limits.arm_voltage_v
        self._fin_vmax = cfg.limits.finger_voltage_v
        self._enc_res = cfg.hardware.arm.encoder_resolution_rad
        # finger
        c, m, cb = fp.stiffness_nm_per_rad, fp.tip_inertia_kg_m2, fp.beam_damping_nm_s_per_rad
        self._c = c
        self._cb = cb
        self._a1 = fp.motor_gain_rad_per_v_s2
        self._b1 = s.finger.motor_damping_per_s
        self._xi0 = fp.motor_coulomb_rad_s2
        self._xi0_static = self._xi0 * s.finger.stiction_ratio
        self._kappa = fp.coupling_rad_s2_per_nm
        self.object_present = s.object.present
        self._theta_e = s.object.angle_rad
        #: the object's surface moved from angle_rad by this much (sim.object.slide_*)
        self._dte = 0.0
        o = s.object
        self._removed_at_s = o.removed_at_s
        self._slide_at_s = o.slide_at_s
        self._slide_rad = o.slide_rad
        self._slide_s = o.slide_s
        ke = s.object.stiffness_nm_per_rad
        ce = s.object.damping_nm_s_per_rad
        self.substep_s = h = substep_s(cfg)
        self.substeps = round(self.period_s / h)
        self._h = h
        # linear modes: [contact][stuck]; free state (θm, ωm, θt, ωt), stuck state (θt, ωt)
        # inputs w = (u, σ, 1): u volts, σ friction sign, 1 carries the constant terms
        self._free_h: list[_LinearStep] = []
        self._free_t: list[_LinearStep] = []
        self._stuck_h: list[_LinearStep] = []
        self._stuck_t: list[_LinearStep] = []
        kap = self._kappa
        for contact in (0, 1):
            kc = ke * contact
            cc = ce * contact
            a = np.array(
                [
                    [0.0, 1.0, 0.0, 0.0],
                    [-kap * c, -self._b1 - kap * cb, kap * c, kap * cb],
                    [0.0, 0.0, 0.0, 1.0],
                    [c / m, cb / m, -(c + kc) / m, -(cb + cc) / m],
                ]
            )
            b = np.array(
                [
                    [0.0, 0.0, 0.0],
                    [self._a1, -self._xi0, 0.0],
                    [0.0, 0.0, 0.0],
                    [0.0, 0.0, kc * self._theta_e / m],
                ]
            )
            d = np.array([[0.0], [0.0], [0.0], [kc / m]])
            for dt, steps in ((h, self._free_h), (self.period_s, self._free_t)):
                steps.append(_LinearStep(*_affine_map(a, b, dt), _affine_map(a, d, dt)[1]))
            # stuck motor: inputs (θm, unused, 1)
            a_s = np.array([[0.0, 1.0], [-(c + kc) / m, -(cb + cc) / m]])
            b_s = np.array([[0.0, 0.0, 0.0], [c / m, 0.0, kc * self._theta_e / m]])
            d_s = np.array([[0.0], [kc / m]])
            for dt, steps in ((h, self._stuck_h), (self.period_s, self._stuck_t)):
                steps.append(_LinearStep(*_affine_map(a_s, b_s, dt), _affine_map(a_s, d_s, dt)[1]))
        # sensors
        br = cfg.hardware.bridge
        self._adc_max = (1 << (br.adc_bits - 1)) - 1
        self._adc_min = -(1 << (br.adc_bits - 1))
        self._v_per_code = br.adc_full_scale_v / (1 << (br.adc_bits - 1))
        # Γ -> amplifier volts: ε = Γ / (E b h²/6); V = G Vex GF ε / 2
        self._amp_v_per_nm = (
            br.amplifier_gain * br.excitation_v * br.gauge_factor / 2.0 / fp.torque_per_strain_nm
        )
        self._noise_v = s.bridge.noise_v
        self._offset_v = s.bridge.offset_v
        self._rng = np.random.default_rng(s.seed)
        #: typed: compiled, the noise sample and the ADC arithmetic stay native floats
        self._noise: list[float] = self._rng.standard_normal(_NOISE_BLOCK).tolist()
        self._noise_i = 0
        #: fault injection for the bridge: None, "open", "short" or "saturate"
        self.bridge_fault: str | None = None
        # state
        self.t_s = 0.0
        self.ticks = 0
        self.arm_position_rad = s.arm.initial_position_rad
        self.arm_velocity_rad_s = 0.0
        self.motor_rad = 0.0
        self.motor_rad_s = 0.0
        self.tip_rad = 0.0
        self.tip_rad_s = 0.0
        self.motor_stuck = True
        self.in_contact = False
        #: time of the first contact with the object (resolved to a sub-step), or None
        self.first_contact_s: float | None = None
        self.first_contact_tick: int | None = None
        self.event_substep_ticks = 0
        #: take the one-map path when no event can happen in a tick (False: walk every one)
        self.fast_path = True
        self.arm_voltage_v = 0.0
        self.finger_voltage_v = 0.0

    # ------------------------------------------------------------------ truth

    @property
    def torque_nm(self) -> float:
        """The true coupling torque at the beam root."""
        return self._c * (self.motor_rad - self.tip_rad)

    # ------------------------------------------------------------------ dynamics

    def advance(self, arm_voltage_v: float, finger_voltage_v: float) -> None:
        """Hold both voltages for one period (the amplifiers saturate them)."""
        am, fm = self._arm_vmax, self._fin_vmax
        va = (
            arm_voltage_v
            if -am <= arm_voltage_v <= am
            else (0.0 if arm_voltage_v != arm_voltage_v else (am if arm_voltage_v > 0.0 else -am))
        )
        vf = (
            finger_voltage_v
            if -fm <= finger_voltage_v <= fm
            else (
                0.0
                if finger_voltage_v != finger_voltage_v
                else (fm if finger_voltage_v > 0.0 else -fm)
            )
        )
        self.arm_voltage_v = va
        self.finger_voltage_v = vf
        if self._removed_at_s is not None or self._slide_at_s is not None:
            self._move_object()
        self._advance_arm(va, self.period_s)
        if not (self.fast_path and self._try_whole_tick(vf)):
            self.event_substep_ticks += 1
            self._walk_substeps(vf)
        self.ticks += 1
        self.t_s = self.ticks * self.period_s

    def _move_object(self) -> None:
        """The object's knobs for this tick (held over it): taken away, or sliding."""
        t = self.t_s
        if self._removed_at_s is not None and t >= self._removed_at_s:
            self.object_present = False
        at = self._slide_at_s
        if at is not None and t >= at:
            d = self._slide_rad * min(1.0, (t + self.period_s - at) / self._slide_s)
            self._theta_e += d - self._dte
            self._dte = d

    def _advance_arm(self, u: float, dt: float) -> None:
        self.arm_position_rad, self.arm_velocity_rad_s = arm_step(
            self.arm_position_rad,
            self.arm_velocity_rad_s,
            self._a2 * u,
            self._b2,
            self._xi2,
            self._xi2_static,
            dt,
        )

    def _motor_drive(self, u: float, tip: float, tip_rate: float) -> float:
        """Acceleration the stuck motor would see without friction."""
        gamma = self._c * (self.motor_rad - tip) + self._cb * (0.0 - tip_rate)
        return self._a1 * u - self._kappa * gamma

    def _try_whole_tick(self, u: float) -> bool:
        """Advance one period in one map when no event can happen in it; else change nothing.

        No event: the tip is farther from the object's surface than twice what it
        travels in a period at its present speed (before and after), the contact
        state is unchanged, and the motor stays stuck or keeps sliding one way.
        """
        tip, tip_rate = self.tip_rad, self.tip_rad_s
        te = self._theta_e
        present = self.object_present
        reach = 2.0 * self.period_s
        if present and abs(tip - te) <= reach * abs(tip_rate) + 1e-6:
            return False
        contact = 1 if (present and tip > te) else 0
        if self.motor_stuck:
            # the motor stays stuck while the drive (voltage and coupling torque) is inside
            # the static friction band, at the start and at the end of the period
            static = self._xi0_static
            a1u = self._a1 * u
            kc, kcb, thm = self._kappa * self._c, self._kappa * self._cb, self.motor_rad
            drive = a1u - kc * (thm - tip) + kcb * tip_rate
            if drive > static or drive < -static:
                return False
            th, wt = self._apply_stuck(self._stuck_t[contact], tip, tip_rate)
            drive = a1u - kc * (thm - th) + kcb * wt
            if drive > static or drive < -static:
                return False
            if present and (abs(th - te) <= reach * abs(wt) + 1e-6 or (th > te) != bool(contact)):
                return False
            self.tip_rad, self.tip_rad_s = th, wt
            return True
        sgn = 1.0 if self.motor_rad_s > 0.0 else -1.0
        x = self._apply_free(self._free_t[contact], u, sgn)
        if x[1] * sgn <= 1e-3:
            return False
        if present and (abs(x[2] - te) <= reach * abs(x[3]) + 1e-6 or (x[2] > te) != bool(contact)):
            return False
        self.motor_rad, self.motor_rad_s, self.tip_rad, self.tip_rad_s = x
        return True

    def _apply_free(
        self,
        step: _LinearStep,
        u: float,
        sgn: float,
    ) -> tuple[float, float, float, float]:
        s = step
        x0, x1, x2, x3 = self.motor_rad, self.motor_rad_s, self.tip_rad, self.tip_rad_s
        y0 = s.p00 * x0 + s.p01 * x1 + s.p02 * x2 + s.p03 * x3 + s.g00 * u + s.g01 * sgn + s.g02
        y1 = s.p10 * x0 + s.p11 * x1 + s.p12 * x2 + s.p13 * x3 + s.g10 * u + s.g11 * sgn + s.g12
        y2 = s.p20 * x0 + s.p21 * x1 + s.p22 * x2 + s.p23 * x3 + s.g20 * u + s.g21 * sgn + s.g22
        y3 = s.p30 * x0 + s.p31 * x1 + s.p32 * x2 + s.p33 * x3 + s.g30 * u + s.g31 * sgn + s.g32
        d = self._dte
        if d == 0.0:
            return y0, y1, y2, y3
        return (y0 + s.d0 * d, y1 + s.d1 * d, y2 + s.d2 * d, y3 + s.d3 * d)

    def _apply_stuck(self, step: _LinearStep, tip: float, tip_rate: float) -> tuple[float, float]:
        s = step
        th = self.motor_rad
        d = self._dte
        return (
            s.p00 * tip + s.p01 * tip_rate + s.g00 * th + s.g02 + s.d0 * d,
            s.p10 * tip + s.p11 * tip_rate + s.g10 * th + s.g12 + s.d1 * d,
        )

    def _walk_substeps(self, u: float) -> None:
        h = self._h
        t0 = self.t_s
        for j in range(self.substeps):
            contact = 1 if (self.object_present and self.tip_rad > self._theta_e) else 0
            if contact and self.first_contact_s is None:
                self.first_contact_s = t0 + j * h
                # the first sample that can see the contact is the one after this advance
                self.first_contact_tick = self.ticks + 1
            self.in_contact = bool(contact)
            if self.motor_stuck:
                if abs(self._motor_drive(u, self.tip_rad, self.tip_rad_s)) <= self._xi0_static:
                    self.tip_rad, self.tip_rad_s = self._apply_stuck(
                        self._stuck_h[contact], self.tip_rad, self.tip_rad_s
                    )
                    continue
                self.motor_stuck = False
                sgn = 1.0 if self._motor_drive(u, self.tip_rad, self.tip_rad_s) > 0.0 else -1.0
            else:
                sgn = 1.0 if self.motor_rad_s > 0.0 else -1.0
            x = self._apply_free(self._free_h[contact], u, sgn)
            if x[1] * sgn <= 0.0:
                # the motor velocity reached zero inside this sub-step: it sticks here
                self.motor_rad, _, self.tip_rad, self.tip_rad_s = x
                self.motor_rad_s = 0.0
                self.motor_stuck = True
            else:
                self.motor_rad, self.motor_rad_s, self.tip_rad, self.tip_rad_s = x
        touching = self.object_present and self.tip_rad > self._theta_e
        if touching and self.first_contact_s is None:
            self.first_contact_s = t0 + self.period_s
            self.first_contact_tick = self.ticks + 1
        self.in_contact = touching

    # ------------------------------------------------------------------ sensors

    def encoder_counts(self) -> int:
        """The arm encoder, quantised to its resolution."""
        return math.floor(self.arm_position_rad / self._enc_res + 0.5)

    def adc_code(self) -> tuple[int, bool]:
        """The strain-gauge ADC code and whether it clipped."""
        fault = self.bridge_fault
        if fault is not None:
            if fault == "short":
                return 0, False
            return (self._adc_max, True)  # open bridge or saturated amplifier: pinned high
        i = self._noise_i
        if i >= _NOISE_BLOCK:
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            i = 0
        self._noise_i = i + 1
        volts = (
            self._amp_v_per_nm * self.torque_nm + self._offset_v + self._noise_v * self._noise[i]
        )
        code = math.floor(volts / self._v_per_code + 0.5)
        if code > self._adc_max:
            return self._adc_max, True
        if code < self._adc_min:
            return self._adc_min, True
        return code, False

    @property
    def amp_v_per_nm(self) -> float:
        return self._amp_v_per_nm

    @property
    def v_per_code(self) -> float:
        return self._v_per_code
