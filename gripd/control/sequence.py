"""The grasp-and-move cycle of the paper (section 4.3, Fig. 8) as an explicit state machine.

    MOVE_TO_OBJECT -> APPROACH -> IMPACT -> GRASP_RAMP -> GRASP_HOLD -> CARRY -> RELEASE
         |               |          |             |             |          |           |
         +-- arm_not_arrived        +-- grasp_not_settled       +-- lost --+         DONE
                         +-- no_object                                     +-- arm_not_arrived

* MOVE_TO_OBJECT: the arm follows a smooth move to the object; the finger is
  off but its torque reference Γ* = contact torque is generated from the start.
* APPROACH (I.P. on): open-loop approach voltage; the impact detector (37) runs.
* IMPACT: at impact the torque controller starts (bumpless) and tracks
  the contact torque until the error stays inside a tolerance.
* GRASP_RAMP: the Bézier ramp to the grasp torque.
* GRASP_HOLD: torque held; the arm waits until ``hold_s`` after I.P.
* CARRY (I.P. off): the arm returns home while the torque is held.
* RELEASE (F.P. on): controller off, release voltage for ``release_duration_s``.
* DONE: finger off, arm holding at home.

Every wait has a timeout that ends in a named fault; on a fault the sequence
zeroes the finger and stops (FAULT), and the loop's safety layer latches it.

Every way a sequence ends leaves it in one of the final steps, entered once,
with one event: DONE (the cycle completed), FAULT (its own timeout, or any
fault of the rig: the detail says which) or CANCELLED (release, deactivate).

And with one outcome (``outcome``), what became of the grasp:

* ``held``: DONE, the torque held all the way to the release;
* ``slipped``: DONE, but the torque fell below ``lost_fraction`` × Γ* while the
  grasp should hold, and came back within ``lost_s`` (the object slid and was
  caught again);
* ``lost``: the torque stayed below ``lost_fraction`` × Γ* for ``lost_s`` (from the
  grasp ramp to the release): the object is gone.  A fault ``lost`` (the finger
  off), or with ``lost_action: event`` an observation, and the cycle goes on;
* ``no_object``: the approach felt nothing (the fault ``no_object``);
* ``cancelled``: release or deactivate ended it;
* ``fault``: any other fault ended it.

The observations that are not steps (``slipped``, ``lost`` as an event) are in
``notes``, told by the supervisor as ``info`` events.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Final

from gripd.config import SequenceConfig
from gripd.control.core import ControlCore
from gripd.control.impact import ImpactDetector
from gripd.control.references import Move


class Step(IntEnum):
    """The step of the grasp sequence: one enum for every view of it.

    ``state``/``status`` and the ``step`` events carry ``name.lower()``, the telemetry
    rows and the recording the value (docs/api.md lists both).
    """

    IDLE = 0
    MOVE_TO_OBJECT = 1
    APPROACH = 2
    IMPACT = 3
    GRASP_RAMP = 4
    GRASP_HOLD = 5
    CARRY = 6
    RELEASE = 7
    DONE = 8
    FAULT = 9
    CANCELLED = 10


#: the steps a sequence ends in, and stays in until the next one starts
FINAL_STEPS = frozenset({Step.DONE, Step.FAULT, Step.CANCELLED})


#: (t_s, name, detail) of one sequence event
Event = tuple[float, str, str]

#: what became of a grasp, one per finished sequence (module docstring)
OUTCOMES = ("held", "slipped", "lost", "no_object", "cancelled", "fault")

#: the steps in which the grasp should hold the object (the loss check runs)
_HOLDING: Final = frozenset({Step.GRASP_RAMP, Step.GRASP_HOLD, Step.CARRY})

# the steps update() tests every tick, as C globals when compiled (not a lookup by name)
_MOVE_TO_OBJECT: Final = Step.MOVE_TO_OBJECT
_APPROACH: Final = Step.APPROACH
_IMPACT: Final = Step.IMPACT
_GRASP_RAMP: Final = Step.GRASP_RAMP
_GRASP_HOLD: Final = Step.GRASP_HOLD
_CARRY: Final = Step.CARRY
_RELEASE: Final = Step.RELEASE


class GraspSequence:
    """Drives a :class:`ControlCore` through the cycle; ``update`` once per tick."""

    def __init__(self, params: SequenceConfig, core: ControlCore) -> None:
        self.p = params
        # the limits update() reads every tick, as native floats: compiled, a field of
        # this object each, not an attribute lookup on the pydantic model (its class's
        # MRO, then its __dict__) per use
        self._lost_fraction = params.lost_fraction
        self._lost_s = params.lost_s
        self._arrive_tolerance_rad = params.arrive_tolerance_rad
        self._arrive_timeout_s = params.arrive_timeout_s
        self._approach_timeout_s = params.approach_timeout_s
        self._track_tolerance_nm = params.track_tolerance_nm
        self._track_settle_s = params.track_settle_s
        self._track_timeout_s = params.track_timeout_s
        self._hold_s = params.hold_s
        self._release_duration_s = params.release_duration_s
        self.core = core
        self.step = Step.IDLE
        self.events: list[Event] = []
        #: observations that are not steps: ``slipped``, ``lost`` (lost_action: event)
        self.notes: list[Event] = []
        self.slipped = False
        self.lost = False
        #: a dip: when Γ went below lost_fraction × Γ*, when it came back (-1: none)
        self._t_low = -1.0
        self._t_back = -1.0
        #: (code, message) once the sequence failed
        self.fault: tuple[str, str] | None = None
        self.ip = False
        self.fp = False
        self.impact_t_s: float | None = None
        self.detector = ImpactDetector(params.impact_threshold_nm, params.impact_debounce_ticks)
        self._t_enter = 0.0
        self._t_ip = 0.0
        self._t_ok = -1.0

    # ------------------------------------------------------------------ helpers

    def _enter(self, step: Step, t_s: float, detail: str = "") -> None:
        self.step = step
        self._t_enter = t_s
        self.events.append((t_s, step.name.lower(), detail))

    def _fail(self, t_s: float, code: str, message: str) -> None:
        self.fault = (code, message)
        self.core.finger_off()
        self._enter(Step.FAULT, t_s, f"{code}: {message}")

    def end(self, t_s: float, step: Step, why: str) -> None:
        """End it from outside (a rig fault, release, deactivate): finger off, ``step``."""
        if step not in FINAL_STEPS:
            raise ValueError(f"{step!r} is not a final step")
        if not self.finished:
            self.core.finger_off()
            self._enter(step, t_s, why)

    @property
    def finished(self) -> bool:
        return self.step in FINAL_STEPS

    @property
    def outcome(self) -> str | None:
        """What became of the grasp (one of OUTCOMES) once finished, else None."""
        step = self.step
        if step not in FINAL_STEPS:
            return None
        code = self.fault[0] if self.fault is not None else ""
        if code == "no_object":
            return "no_object"
        if self.lost:
            return "lost"
        if step is Step.FAULT:
            return "fault"
        if step is Step.CANCELLED:
            return "cancelled"
        return "slipped" if self.slipped else "held"

    def _check_hold(self, t_s: float, torque_nm: float) -> bool:
        """The loss check of one holding tick; True when it ended the sequence.

        A dip starts when Γ goes below lost_fraction × Γ*; it is ``lost`` when Γ is
        low lost_s after the dip started, ``slipped`` once Γ has stayed back above for
        lost_s (or the release starts first).  A dip that comes back for a moment and
        drops again is one dip.
        """
        if self.lost:
            return False
        ref = self.core.torque_ref.value
        if torque_nm >= self._lost_fraction * ref:
            if self._t_low >= 0.0:
                if self._t_back < 0.0:
                    self._t_back = t_s
                elif t_s - self._t_back >= self._lost_s:
                    self._slip(t_s)
            return False
        if self._t_low < 0.0:
            self._t_low = t_s
        self._t_back = -1.0
        if t_s - self._t_low < self._lost_s:
            return False
        p = self.p
        self.lost = True
        self._t_low = -1.0
        why = f"Γ below {p.lost_fraction:g} Γ* ({ref:.3g} N·m) for {p.lost_s:g} s"
        if p.lost_action == "fault":
            self._fail(t_s, "lost", f"the object is lost: {why}")
            return True
        self.notes.append((t_s, "lost", why))
        return False

    def _slip(self, t_s: float) -> None:
        """A dip is over (Γ came back): the first one of the cycle is told."""
        self._t_low = self._t_back = -1.0
        if not self.slipped:
            self.slipped = True
            p = self.p
            why = f"Γ below {p.lost_fraction:g} Γ* for less than {p.lost_s:g} s"
            self.notes.append((t_s, "slipped", why))

    # ------------------------------------------------------------------ the cycle

    def start(self, t_s: float, position_rad: float) -> None:
        """Begin: move from the measured arm position to the object."""
        p = self.p
        self.core.arm_track(Move(position_rad, p.object_position_rad, t_s, p.move_duration_s))
        self.core.finger_off()
        self.core.torque_ref = Move.hold(p.contact_torque_nm)
        self._enter(Step.MOVE_TO_OBJECT, t_s)

    def _arrived(self, t_s: float, position_rad: float) -> bool | None:
        """True when the move is over and the arm inside tolerance; None on timeout."""
        ref = self.core.arm_ref
        if not ref.done(t_s):
            return False
        if abs(ref.end - position_rad) < self._arrive_tolerance_rad:
            return True
        if t_s - ref.end_s > self._arrive_timeout_s:
            return None
        return False

    def update(self, t_s: float, position_rad: float, torque_nm: float) -> None:
        step = self.step
        p = self.p
        core = self.core
        if step in _HOLDING and self._check_hold(t_s, torque_nm):
            return
        if step is _MOVE_TO_OBJECT:
            arrived = self._arrived(t_s, position_rad)
            if arrived:
                self.ip = True
                self._t_ip = t_s
                self.detector.reset()
                core.finger_voltage(p.approach_voltage_v)
                self._enter(Step.APPROACH, t_s, "I.P. on")
            elif arrived is None:
                self._fail(t_s, "arm_not_arrived", "the arm did not reach the object position")
        elif step is _APPROACH:
            if self.detector.update(torque_nm):
                self.impact_t_s = t_s
                core.finger_torque(Move.hold(p.contact_torque_nm))
                self._t_ok = -1.0
                self._enter(Step.IMPACT, t_s, f"residual {self.detector.residual_nm:.3g} N·m")
            elif t_s - self._t_enter > self._approach_timeout_s:
                self._fail(
                    t_s, "no_object", f"no contact within {p.approach_timeout_s:g} s of approach"
                )
        elif step is _IMPACT:
            err = core.torque_ref.value - torque_nm
            tol = self._track_tolerance_nm
            if -tol < err < tol:
                if self._t_ok < 0.0:
                    self._t_ok = t_s
                if t_s - self._t_ok >= self._track_settle_s:
                    core.finger_torque(
                        Move(p.contact_torque_nm, p.grasp_torque_nm, t_s, p.ramp_duration_s)
                    )
                    self._enter(Step.GRASP_RAMP, t_s)
            else:
                self._t_ok = -1.0
                if t_s - self._t_enter > self._track_timeout_s:
                    self._fail(
                        t_s,
                        "grasp_not_settled",
                        f"torque error stayed above {p.track_tolerance_nm:g} N·m",
                    )
        elif step is _GRASP_RAMP:
            if core.torque_ref.done(t_s):
                self._enter(Step.GRASP_HOLD, t_s)
        elif step is _GRASP_HOLD:
            if t_s - self._t_ip >= self._hold_s:
                self.ip = False
                core.arm_track(
                    Move(core.arm_ref.value, p.home_position_rad, t_s, p.return_duration_s)
                )
                self._enter(Step.CARRY, t_s, "I.P. off")
        elif step is _CARRY:
            arrived = self._arrived(t_s, position_rad)
            if arrived:
                if self._t_back >= 0.0:
                    self._slip(t_s)  # a dip that had come back when the release starts
                self.fp = True
                core.finger_voltage(p.release_voltage_v)
                core.torque_ref = Move.hold(0.0)  # the torque controller is off from here
                self._enter(Step.RELEASE, t_s, "F.P. on")
            elif arrived is None:
                self._fail(t_s, "arm_not_arrived", "the arm did not reach the home position")
        elif step is _RELEASE and t_s - self._t_enter >= self._release_duration_s:
            core.finger_off()
            self._enter(Step.DONE, t_s)
