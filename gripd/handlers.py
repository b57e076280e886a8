"""What each verb does, on the control thread (the verbs themselves: gripd.commands).

One function per mutating verb of :data:`gripd.commands.VERB_TABLE`, called by
:meth:`gripd.supervisor.Supervisor.apply` on the tick the request is taken, with
the arguments already checked against the table (kinds, ranges, defaults).  A
handler returns the reply, raises :class:`~gripd.commands.CommandError` to refuse
(with one of the codes its verb declares), or returns None when the reply comes
later (a tare replies when its ticks are averaged).

Handlers change the supervisor only through the state it documents as theirs
(mode, core, sequence, the timed actions, the tare) and its one fault path.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from gripd.commands import CommandError, Reply, Request, check_names, error, ok
from gripd.config import SequenceConfig
from gripd.control.core import FingerMode
from gripd.control.references import Move
from gripd.control.sequence import GraspSequence, Step
from gripd.drivers.base import Measurement
from gripd.faults import CODES
from gripd.lifecycle import Mode

if TYPE_CHECKING:
    from gripd.supervisor import Supervisor

Args = Mapping[str, Any]
Handler = Callable[["Supervisor", Request, Args], "Reply | None"]

_CONTACT_STEPS = frozenset({Step.IMPACT, Step.GRASP_RAMP, Step.GRASP_HOLD, Step.CARRY})
#: the arm counts as still for a tare below this speed (rad/s)
_TARE_STILL_RAD_S = 0.02


def applied(sup: Supervisor, **data: Any) -> Reply:
    """The reply of an applied command: on which tick, and the mode after it."""
    return ok(applied_tick=sup.tick_index, applied_t_s=sup.t_s, mode=sup.mode.name.lower(), **data)


def unchanged(sup: Supervisor, note: str) -> Reply:
    """The reply of a command that found nothing to do (``note`` says why): no event."""
    return applied(sup, note=note)


def _require_active(sup: Supervisor, verb: str) -> None:
    if not sup.active:
        raise CommandError(
            "not_active", f"{verb} needs the active mode (now {sup.mode.name.lower()})"
        )


def _require_idle_sequence(sup: Supervisor, verb: str) -> None:
    seq = sup.sequence
    if seq is not None and not seq.finished:
        raise CommandError(
            "busy", f"{verb} refused: the grasp sequence is at {seq.step.name.lower()}"
        )


def activate(sup: Supervisor, req: Request, a: Args) -> Reply:
    if sup.mode is Mode.ACTIVE:
        return unchanged(sup, "already active")
    if sup.mode is Mode.FAULT:
        raise CommandError("faulted", "cannot activate from fault (reset first)")
    if sup.mode is not Mode.INACTIVE:
        raise CommandError("not_ready", f"cannot activate from {sup.mode.name.lower()}")
    sup.core.arm_track(Move.hold(sup.last_meas.arm_position_rad))
    sup.core.finger_off()
    sup.set_mode(Mode.ACTIVE, "activate")
    return applied(sup)


def deactivate(sup: Supervisor, req: Request, a: Args) -> Reply:
    if not sup.active:
        return unchanged(sup, f"not active (now {sup.mode.name.lower()})")
    sup.end_sequence(Step.CANCELLED, "deactivate")
    sup.core.all_off()
    sup.setpoint_last_s = sup.release_until_s = -1.0
    sup.set_mode(Mode.INACTIVE, "deactivate")
    return applied(sup)


def grasp(sup: Supervisor, req: Request, a: Args) -> Reply:
    # from the API over the command ring, the whole sequence section validated there (I/O
    # process): the control thread only rebuilds it (model_validate would cost ~100 µs here)
    check_names("grasp", req.args, {"params": None})
    _require_active(sup, "grasp")
    _require_idle_sequence(sup, "grasp")
    params = req.args.get("params")
    if params is None:
        params = sup.cfg.sequence
    elif isinstance(params, dict):
        params = SequenceConfig.model_construct(**params)
    if not isinstance(params, SequenceConfig):
        raise CommandError("bad_argument", "grasp parameters were not validated")
    lim = sup.cfg.limits
    for key in ("object_position_rad", "home_position_rad"):
        v = getattr(params, key)
        if not lim.arm_position_min_rad <= v <= lim.arm_position_max_rad:
            raise CommandError("out_of_range", f"{key} {v:g} outside the arm's soft limits")
    for key in ("contact_torque_nm", "grasp_torque_nm"):
        if abs(getattr(params, key)) > lim.finger_torque_max_nm:
            raise CommandError("out_of_range", f"{key} beyond finger_torque_max_nm")
    sup.release_until_s = sup.setpoint_last_s = -1.0
    seq = GraspSequence(params, sup.core)
    sup.sequence = seq
    seq.start(sup.t_s, sup.last_meas.arm_position_rad)
    sup.sequence_events(seq, 0, 0)
    return applied(sup, step=seq.step.name.lower())


def move(sup: Supervisor, req: Request, a: Args) -> Reply:
    _require_active(sup, "move")
    _require_idle_sequence(sup, "move")
    target, dur = a["position_rad"], a["duration_s"]
    start = sup.core.arm_ref.value
    sup.setpoint_last_s = -1.0
    sup.core.arm_track(Move(start, target, sup.t_s, dur))
    return applied(sup, from_rad=start, to_rad=target, until_s=sup.t_s + dur)


def torque(sup: Supervisor, req: Request, a: Args) -> Reply:
    _require_active(sup, "torque")
    _require_idle_sequence(sup, "torque")
    target, dur = a["torque_nm"], a["duration_s"]
    core = sup.core
    start = (
        core.torque_ref.value
        if core.finger_mode is FingerMode.TORQUE
        else sup.last_meas.finger_torque_nm
    )
    sup.release_until_s = sup.setpoint_last_s = -1.0
    core.finger_torque(Move(start, target, sup.t_s, dur))
    return applied(sup, from_nm=start, to_nm=target, until_s=sup.t_s + dur)


def release(sup: Supervisor, req: Request, a: Args) -> Reply:
    _require_active(sup, "release")
    volts, dur = a["voltage_v"], a["duration_s"]
    sup.end_sequence(Step.CANCELLED, "release")
    sup.setpoint_last_s = -1.0
    sup.core.finger_voltage(volts)
    sup.release_until_s = sup.t_s + dur
    return applied(sup, voltage_v=volts, until_s=sup.release_until_s)


def estop(sup: Supervisor, req: Request, a: Args) -> Reply:
    sup.fault("estop", a.get("reason", "e-stop"))
    return applied(sup)


#: the link fault a reset answers by reopening the driver's link (Driver.recover)
LINK_FAULT = "bus_error"
#: the board fault a reset answers by asking the boards to clear (Driver.clear_faults)
BOARD_FAULT = "board_fault"
#: after a reopen or a clear, how long the readings have to show every cause gone (s)
RECOVER_VERIFY_S = 0.5


def _present(sup: Supervisor, m: Measurement) -> list[str]:
    return [c for c in sup.faults.active if sup.safety.cause_present(c, m)]


def _causes(sup: Supervisor, present: list[str]) -> str:
    """The causes that still show, board_fault with what the boards report."""
    boards = sup.driver.board_faults() if BOARD_FAULT in present else ""
    return ", ".join(f"{c} ({boards})" if c == BOARD_FAULT and boards else c for c in present)


def _refuse(sup: Supervisor, present: list[str], why: str = "") -> CommandError:
    return CommandError("cause_present", f"fault cause still present: {_causes(sup, present)}{why}")


def _clear(sup: Supervisor, **data: Any) -> Reply:
    sup.faults.clear_all(sup.t_s)
    sup.safety.reset()
    sup.estopped = False
    sup.set_mode(Mode.INACTIVE, "reset")
    return applied(sup, **data)


def reset(sup: Supervisor, req: Request, a: Args) -> Reply | None:
    """FAULT -> INACTIVE once every cause is gone.  A link fault (bus_error) is answered
    by reopening the link (Driver.recover), a board fault (board_fault) by asking the
    boards to clear theirs (Driver.clear_faults); the reply then waits for readings
    taken after it (:class:`Recovery`)."""
    if sup.mode is not Mode.FAULT:
        return unchanged(sup, "no fault to reset")
    if sup.recovery.request is not None:
        said = _RECOVERIES[sup.recovery.done][1]
        raise CommandError("busy", f"a reset is waiting for the readings ({said})")
    present = _present(sup, sup.last_meas)
    if LINK_FAULT in present:
        why = sup.driver.recover()  # and the boards' faults: its first SYNC clears them
        if why is not None:
            sup.emit("info", "link_not_reopened", why)
            raise _refuse(sup, present, f" (the link was not reopened: {why})")
        sup.emit("info", "link_reopened", f"{sup.driver.kind}: reopened by reset")
        sup.recovery.start(req, "link", sup.period_s)
        return None
    if BOARD_FAULT in present:
        boards = sup.driver.board_faults()
        why = sup.driver.clear_faults()
        if why is not None:
            raise _refuse(sup, present, f" ({why})")
        sup.emit("info", "clear_faults_sent", f"CLEAR_FAULTS sent by reset ({boards})")
        sup.recovery.start(req, "boards", sup.period_s)
        return None
    if present:
        raise _refuse(sup, present)
    return _clear(sup)


#: what a reset did before its reply waits for the readings (Recovery): the reply's
#: field and its value, and how the messages say it
_RECOVERIES = {
    "link": ("reopened", "the link was reopened"),
    "boards": ("cleared", "the boards were sent CLEAR_FAULTS"),
}


class Recovery:
    """A reset after the link was reopened or the boards were asked to clear their faults:
    answered on the first tick whose readings are fresh and show no fault's cause (the
    rig goes to INACTIVE), or with ``cause_present`` after RECOVER_VERIFY_S without one."""

    __slots__ = ("done", "left", "request")

    def __init__(self) -> None:
        #: ticks still to wait (0: none pending); tested on every tick
        self.left = 0
        self.request: Request | None = None
        #: what the reset did: a key of _RECOVERIES
        self.done = "link"

    def start(self, req: Request, done: str, period_s: float) -> None:
        """Wait up to RECOVER_VERIFY_S (at least a tick) after ``done``."""
        self.left = max(1, round(RECOVER_VERIFY_S / period_s))
        self.request = req
        self.done = done

    def abort(self, code: str) -> None:
        """A new fault while waiting: the reset does not clear it; answered now."""
        req, self.request = self.request, None
        self.left = 0
        if req is not None:
            said = _RECOVERIES[self.done][1]
            req.reply(error("faulted", f"reset aborted: {code} raised after {said}"))

    def step(self, sup: Supervisor, m: Measurement) -> None:
        """One tick of the wait (the tick calls it while ``left``)."""
        self.left -= 1
        req = self.request
        if req is None:
            self.left = 0
            return
        present = _present(sup, m)
        if m.arm_fresh and m.finger_fresh and not present:
            self.left, self.request = 0, None
            req.reply(_clear(sup, **{self.done: _RECOVERIES[self.done][0]}))
        elif not self.left:
            self.request = None
            said = _RECOVERIES[self.done][1]
            causes = _causes(sup, present) or "no fresh readings"
            why = f"{said}, but {RECOVER_VERIFY_S:g} s later: {causes}"
            req.reply(error("cause_present", why))


def tare(sup: Supervisor, req: Request, a: Args) -> None:
    if sup.mode is Mode.FAULT:
        raise CommandError("faulted", "tare refused in fault (reset first)")
    if sup.mode not in (Mode.INACTIVE, Mode.ACTIVE):
        raise CommandError("not_ready", f"tare refused in {sup.mode.name.lower()}")
    seq = sup.sequence
    if sup.core.finger_mode is not FingerMode.OFF or (
        seq is not None and seq.step in _CONTACT_STEPS
    ):
        raise CommandError("in_contact", "tare refused: the finger is driven or in contact")
    if abs(sup.safety.velocity_rad_s) > _TARE_STILL_RAD_S or (
        sup.active and not sup.core.arm_ref.done(sup.t_s)
    ):
        raise CommandError("moving", "tare refused: the arm is moving")
    if sup.tare.request is not None:
        raise CommandError("busy", "a tare is already running")
    sup.tare.start(req, a["ticks"])


def setpoint(sup: Supervisor, req: Request, a: Args) -> Reply:
    _require_active(sup, "setpoint")
    _require_idle_sequence(sup, "setpoint")
    core = sup.core
    pos = a.get("arm_position_rad")
    if pos is not None:
        ref = core.arm_ref
        ref.hold_at(pos)  # in place: a stream of setpoints allocates nothing
        core.arm_track(ref)
    tq = a.get("torque_nm")
    if tq is not None:
        if core.finger_mode is FingerMode.TORQUE:
            core.torque_ref.hold_at(tq)
        else:
            core.finger_torque(Move.hold(tq))
    sup.setpoint_last_s = sup.t_s
    return applied(sup)


def health(sup: Supervisor, req: Request, a: Args) -> Reply:
    code = a["code"]
    info = CODES.get(code)
    if info is None or info.level != "warning":
        raise CommandError("bad_argument", f"health: {code!r} is no warning code")
    if a["active"]:
        sup.warn(code, a.get("message", info.cause))
    else:
        sup.clear_warning(code)
    return applied(sup)


def io_event(sup: Supervisor, req: Request, a: Args) -> Reply:
    sup.emit("info", a["name"], a.get("detail", ""))
    return applied(sup)


#: verbs whose handler checks its own arguments: the API sends grasp's validated
#: sequence section whole (``params``), not the table's per-field arguments
RAW_ARGS = frozenset({"grasp"})

#: verb -> its handler; every mutating verb of the table has one (a test checks it)
HANDLERS: dict[str, Handler] = {
    "activate": activate,
    "deactivate": deactivate,
    "grasp": grasp,
    "move": move,
    "torque": torque,
    "release": release,
    "estop": estop,
    "reset": reset,
    "tare": tare,
    "setpoint": setpoint,
    "health": health,
    "io_event": io_event,
}


class Tare:
    """A tare in progress: the strain gauge's codes averaged over ``ticks`` ticks."""

    __slots__ = ("left", "n", "request", "sum")

    def __init__(self) -> None:
        #: ticks still to average (0: no tare running); tested on every tick
        self.left = 0
        self.sum = 0.0
        self.n = 0
        self.request: Request | None = None

    def start(self, req: Request, ticks: int) -> None:
        self.left = ticks
        self.sum = 0.0
        self.n = 0
        self.request = req

    def abort(self, code: str) -> None:
        """A fault cut the tare short: its request is answered now."""
        req, self.request = self.request, None
        self.left = 0
        if req is not None:
            req.reply(error("faulted", f"tare aborted: {code}"))

    def step(self, sup: Supervisor, m: Measurement) -> None:
        """One tick of the tare (the tick calls it while ``left``)."""
        if m.finger_fresh:
            self.sum += m.adc_code
            self.n += 1
        self.left -= 1
        if self.left or self.request is None:
            return
        req, self.request = self.request, None
        if self.n == 0:
            req.reply(error("no_data", "no fresh strain-gauge reading during the tare"))
            return
        # in memory only: the I/O process saves it to the calibration file (and says so in
        # the reply), the control thread touches no file
        offset = sup.driver.calibration.tare(self.sum / self.n)
        sup.emit("info", "tare", f"offset {offset:.1f} counts")
        req.reply(applied(sup, offset_counts=offset, samples=self.n))
