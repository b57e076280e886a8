"""The supervisor: lifecycle, safety latch, commands and the work of one tick.

Lifecycle (ros2_control-like)::

    UNCONFIGURED --sensors verified--> INACTIVE --activate--> ACTIVE
         any --fault/estop--> FAULT --reset (cause gone)--> INACTIVE
         any --stop--> SHUTDOWN

* UNCONFIGURED: driver open, outputs zero, waiting for ``verify_ticks``
  consecutive fresh, plausible readings.
* INACTIVE: outputs zero, sensors watched (a sensor fault still latches).
* ACTIVE: controllers running; the arm starts holding where it is (bumpless).
* FAULT: latched, outputs zero on the tick the fault is seen; the reason is
  kept in the fault registry; only ``reset`` leaves it, and only when the
  cause is gone.

Every fault goes through :meth:`Supervisor.fault`.  ``tick`` is the hot path:
one read, checks, the core, one write, one ring row.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum
from typing import Any

from gripd.commands import (
    CommandError,
    CommandQueue,
    Reply,
    Request,
    error,
    number,
    ok,
    only,
)
from gripd.config import Config, SequenceConfig
from gripd.control.core import ControlCore, FingerMode
from gripd.control.references import Move
from gripd.control.sequence import GraspSequence, Step
from gripd.drivers.base import Command, Driver, Measurement
from gripd.errors import DriverError
from gripd.ipc import ShmCommandQueue
from gripd.ring import Flags, TickRing
from gripd.safety import FaultRegistry, SafetyMonitor


class Mode(IntEnum):
    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2
    FAULT = 3
    SHUTDOWN = 4


#: (t_s, kind, name, detail): kind is "mode", "step", "fault", "command" or "info"
SupervisorEvent = tuple[float, str, str, str]

# plain ints: IntFlag arithmetic costs microseconds per tick
_F_IP, _F_FP, _F_IMPACT = int(Flags.IP), int(Flags.FP), int(Flags.IMPACT)
_F_ARM_FRESH, _F_FINGER_FRESH = int(Flags.ARM_FRESH), int(Flags.FINGER_FRESH)
_F_FAULT, _F_ESTOP, _F_OVERRUN = int(Flags.FAULT), int(Flags.ESTOP), int(Flags.OVERRUN)

# module constants: an enum member lookup per use costs on the hot path
_UNCONFIGURED, _INACTIVE, _ACTIVE, _FAULT = (
    Mode.UNCONFIGURED,
    Mode.INACTIVE,
    Mode.ACTIVE,
    Mode.FAULT,
)
_DONE, _ABORTED = Step.DONE, Step.ABORTED
_TORQUE = FingerMode.TORQUE

#: streamed or read-only verbs: no event per command (a setpoint stream would flood them)
_QUIET_VERBS = frozenset({"setpoint", "status", "faults"})

_CONTACT_STEPS = frozenset({Step.GRASP_TRACK, Step.GRASP_RAMP, Step.GRASP_HOLD, Step.CARRY})
_COMMANDS_PER_TICK = 4


class Supervisor:
    """Owns the driver's outputs.  Call ``tick`` once per period from the control thread."""

    def __init__(
        self,
        cfg: Config,
        driver: Driver,
        ring: TickRing | None = None,
        commands: CommandQueue | ShmCommandQueue | None = None,
        on_event: Callable[[SupervisorEvent], None] | None = None,
        verify_ticks: int = 10,
    ) -> None:
        self.cfg = cfg
        self.driver = driver
        self.ring = ring
        self.commands = commands if commands is not None else CommandQueue()
        self._has_pending = self.commands.has_pending
        self.on_event = on_event
        self.period_s = cfg.rig.period_s
        self.core = ControlCore(cfg)
        self.safety = SafetyMonitor(cfg)
        self._check = self.safety.check
        self._predict_missed = cfg.controller.arm_missed_reading == "predict"
        self._deadman_s = cfg.safety.deadman_s
        self.faults = FaultRegistry()
        self.mode = Mode.UNCONFIGURED
        self._mode_code = 0
        self.sequence: GraspSequence | None = None
        self.verify_ticks = verify_ticks
        self._good_ticks = 0
        self._cmd = Command()
        self.t_s = 0.0
        self.tick_index = 0
        self.estopped = False
        self.events: list[SupervisorEvent] = []
        self.last_meas = Measurement()
        # streamed setpoints
        self._setpoint_last_s = -1.0
        # timed finger actions outside the sequence (release), and tare
        self._release_until_s = -1.0
        self._tare_left = 0
        self._tare_sum = 0.0
        self._tare_n = 0
        self._tare_req: Request | None = None
        #: set from a signal handler (SIGUSR1): applied at the start of the next tick
        self.estop_requested = False

    # ------------------------------------------------------------------ events and faults

    def emit(self, kind: str, name: str, detail: str = "") -> None:
        ev = (self.t_s, kind, name, detail)
        self.events.append(ev)
        if len(self.events) > 4096:
            del self.events[:2048]
        if self.on_event is not None:
            self.on_event(ev)

    def _set_mode(self, mode: Mode, reason: str) -> None:
        if mode is not self.mode:
            self.mode = mode
            self._mode_code = mode.value
            self.emit("mode", mode.name.lower(), reason)

    def fault(self, code: str, message: str) -> None:
        """The one safety path: latch FAULT, zero both outputs (on this tick), keep the reason."""
        self.faults.raise_fault(code, message, self.t_s)
        self.core.all_off()
        seq = self.sequence
        if seq is not None and not seq.finished:
            seq.step = Step.ABORTED
        self._release_until_s = -1.0
        self._setpoint_last_s = -1.0
        if self._tare_req is not None:
            self._tare_req.reply(error("faulted", f"tare aborted: {code}"))
            self._tare_req = None
            self._tare_left = 0
        if code == "estop":
            self.estopped = True
        first = self.mode is not Mode.FAULT
        self._set_mode(Mode.FAULT, f"{code}: {message}")
        if first or code == "estop":
            self.emit("fault", code, message)

    # ------------------------------------------------------------------ the tick

    def tick(
        self,
        tick_index: int,
        wake_latency_s: float = 0.0,
        compute_start_s: float = 0.0,
        clock: Callable[[], float] | None = None,
        overrun: bool = False,
    ) -> None:
        """One control period: commands, read, checks, control, write, record."""
        t = tick_index * self.period_s
        self.t_s = t
        self.tick_index = tick_index
        if self.estop_requested:
            self.estop_requested = False
            self.fault("estop", "e-stop (SIGUSR1)")
        if self._has_pending():
            self._poll_commands()
        driver = self.driver
        try:
            m = driver.read()
        except DriverError as exc:
            m = self.last_meas
            m.arm_fresh = m.finger_fresh = False
            self.fault("driver_io", f"read failed: {exc}")
        self.last_meas = m
        age = m.age_ticks  # > 0: sampled before deadlines the loop skipped
        problem = self._check(m, tick_index - age if age > 0 else tick_index)
        theta = m.arm_position_rad
        if (age > 0 or not m.arm_fresh) and self._predict_missed:
            # a lost (or old) reading is a tick or more behind the arm, and the arm
            # loop's high gain would turn that into a kick; extrapolate to this tick
            # instead (the recording shows the estimate; ARM_FRESH says which it is)
            guess = self.safety.predicted_position_rad(tick_index)
            if guess == guess:  # NaN before the first reading
                theta = guess
        mode = self.mode
        if mode is _UNCONFIGURED:
            self._good_ticks = 0 if problem else self._good_ticks + 1
            if self._good_ticks >= self.verify_ticks:
                self._set_mode(_INACTIVE, "sensors verified")
        elif problem is not None and (mode is _ACTIVE or mode is _INACTIVE):
            self.fault(*problem)
        core = self.core
        cmd = self._cmd
        if self.mode is _ACTIVE:
            gamma = m.finger_torque_nm
            seq = self.sequence
            if seq is not None:
                step = seq.step
                if step is not _DONE and step is not _ABORTED:
                    n_ev = len(seq.events)
                    seq.update(t, theta, gamma)
                    if seq.step is not step:
                        self._sequence_events(seq, n_ev)
            if self._setpoint_last_s >= 0.0 and t - self._setpoint_last_s > self._deadman_s:
                self._deadman()
            if self._release_until_s >= 0.0 and t >= self._release_until_s:
                self._release_until_s = -1.0
                core.finger_off()
                self.emit("info", "released")
            if self._still_active():  # the sequence or the deadman may have faulted
                core.step(t, theta, gamma)
                cmd.arm_voltage_v = core.arm_voltage_v
                cmd.finger_voltage_v = core.finger_voltage_v
                cmd.enable = True
            else:
                cmd.arm_voltage_v = cmd.finger_voltage_v = 0.0
                cmd.enable = False
        else:
            cmd.arm_voltage_v = cmd.finger_voltage_v = 0.0
            cmd.enable = False
        if self._tare_left:
            self._tare_step(m)
        try:
            driver.write(cmd)
        except DriverError as exc:
            self.fault("driver_io", f"write failed: {exc}")
        ring = self.ring
        if ring is not None:
            seq = self.sequence
            flags = (_F_ARM_FRESH if m.arm_fresh else 0) | (
                _F_FINGER_FRESH if m.finger_fresh else 0
            )
            if seq is not None:
                if seq.ip:
                    flags |= _F_IP
                if seq.fp:
                    flags |= _F_FP
            if core.finger_mode is _TORQUE:
                flags |= _F_IMPACT
            if self.mode is not _ACTIVE:
                if self.mode is _FAULT:
                    flags |= _F_FAULT
                if self.estopped:
                    flags |= _F_ESTOP
            if overrun:
                flags |= _F_OVERRUN
            ring.push(
                tick_index,
                t,
                core.arm_ref.value,
                theta,
                core.arm_desired_v,
                cmd.arm_voltage_v,
                core.torque_ref.value,
                m.finger_torque_nm,
                core.finger_desired_v,
                cmd.finger_voltage_v,
                wake_latency_s,
                clock() - compute_start_s if clock is not None else 0.0,
                m.status,
                flags,
                self._mode_code,
                seq.step.value if seq is not None else 0,
            )

    def shutdown(self, reason: str) -> None:
        """Enter SHUTDOWN and run one last tick: zero volts written and recorded."""
        self.core.all_off()
        self._set_mode(Mode.SHUTDOWN, reason)
        self.tick(self.tick_index + 1)

    def _still_active(self) -> bool:
        return self.mode is Mode.ACTIVE

    def _sequence_events(self, seq: GraspSequence, since: int) -> None:
        for _t, name, detail in seq.events[since:]:
            self.emit("step", name, detail)
        if seq.fault is not None:
            self.fault(*seq.fault)

    def _deadman(self) -> None:
        self._setpoint_last_s = -1.0
        if self.cfg.safety.deadman_action == "fault":
            self.fault("deadman", f"no setpoint for {self.cfg.safety.deadman_s:g} s")
        else:
            self.core.arm_track(Move.hold(self.core.arm_ref.value))
            self.core.finger_off()
            self.emit("info", "deadman", "setpoint stream stopped: holding, finger off")

    # ------------------------------------------------------------------ commands

    def _poll_commands(self) -> None:
        for _ in range(_COMMANDS_PER_TICK):
            req = self.commands.poll()
            if req is None:
                return
            try:
                reply = self.apply(req)
            except CommandError as exc:
                reply = error(exc.code, exc.message)
            if reply is not None:
                req.reply(reply)

    def apply(self, req: Request) -> Reply | None:
        """Apply one request now; None when the reply comes later (tare)."""
        handler = getattr(self, f"_cmd_{req.verb}", None)
        if handler is None:
            raise CommandError("unknown_verb", f"unknown command {req.verb!r}")
        out: Reply | None = handler(req)
        if out is not None and out.get("ok") and req.verb not in _QUIET_VERBS:
            self.emit("command", req.verb)
        return out

    def _require_active(self, verb: str) -> None:
        if self.mode is not Mode.ACTIVE:
            raise CommandError(
                "not_active", f"{verb} needs the active mode (now {self.mode.name.lower()})"
            )

    def _require_idle_sequence(self, verb: str) -> None:
        seq = self.sequence
        if seq is not None and not seq.finished:
            raise CommandError(
                "busy", f"{verb} refused: the grasp sequence is at {seq.step.name.lower()}"
            )

    def _applied(self, **data: Any) -> Reply:
        return ok(
            applied_tick=self.tick_index, applied_t_s=self.t_s, mode=self.mode.name.lower(), **data
        )

    def _cmd_activate(self, req: Request) -> Reply:
        only(req.args, set())
        if self.mode is Mode.ACTIVE:
            return self._applied(note="already active")
        if self.mode is not Mode.INACTIVE:
            code = "faulted" if self.mode is Mode.FAULT else "not_ready"
            raise CommandError(code, f"cannot activate from {self.mode.name.lower()}")
        self.core.arm_track(Move.hold(self.last_meas.arm_position_rad))
        self.core.finger_off()
        self.sequence = None
        self._set_mode(Mode.ACTIVE, "activate")
        return self._applied()

    def _cmd_deactivate(self, req: Request) -> Reply:
        only(req.args, set())
        if self.mode is Mode.ACTIVE:
            self.core.all_off()
            self.sequence = None
            self._setpoint_last_s = self._release_until_s = -1.0
            self._set_mode(Mode.INACTIVE, "deactivate")
        return self._applied()

    def _cmd_grasp(self, req: Request) -> Reply:
        only(req.args, {"params"})
        self._require_active("grasp")
        self._require_idle_sequence("grasp")
        params = req.args.get("params")
        if params is None:
            params = self.cfg.sequence
        elif isinstance(params, dict):
            # from the API over the command ring: validated there (I/O process), so the
            # control thread only rebuilds it (model_validate would cost ~100 µs here)
            params = SequenceConfig.model_construct(**params)
        if not isinstance(params, SequenceConfig):
            raise CommandError("bad_argument", "grasp parameters were not validated")
        lim = self.cfg.limits
        for key in ("object_position_rad", "home_position_rad"):
            v = getattr(params, key)
            if not lim.arm_position_min_rad <= v <= lim.arm_position_max_rad:
                raise CommandError("out_of_range", f"{key} {v:g} outside the arm's soft limits")
        for key in ("contact_torque_nm", "grasp_torque_nm"):
            if abs(getattr(params, key)) > lim.finger_torque_max_nm:
                raise CommandError("out_of_range", f"{key} beyond finger_torque_max_nm")
        self._release_until_s = self._setpoint_last_s = -1.0
        seq = GraspSequence(params, self.core)
        self.sequence = seq
        seq.start(self.t_s, self.last_meas.arm_position_rad)
        self._sequence_events(seq, 0)
        return self._applied(step=seq.step.name.lower())

    def _cmd_move(self, req: Request) -> Reply:
        only(req.args, {"position_rad", "duration_s"})
        self._require_active("move")
        self._require_idle_sequence("move")
        lim = self.cfg.limits
        target = number(
            req.args, "position_rad", lo=lim.arm_position_min_rad, hi=lim.arm_position_max_rad
        )
        dur = number(req.args, "duration_s", lo=0.05, hi=600.0)
        start = self.core.arm_ref.value
        self._setpoint_last_s = -1.0
        self.core.arm_track(Move(start, target, self.t_s, dur))
        return self._applied(from_rad=start, to_rad=target, until_s=self.t_s + dur)

    def _cmd_torque(self, req: Request) -> Reply:
        only(req.args, {"torque_nm", "duration_s"})
        self._require_active("torque")
        self._require_idle_sequence("torque")
        tmax = self.cfg.limits.finger_torque_max_nm
        target = number(req.args, "torque_nm", lo=-tmax, hi=tmax)
        dur = number(req.args, "duration_s", lo=0.0, hi=600.0, default=1.0)
        core = self.core
        start = (
            core.torque_ref.value
            if core.finger_mode is FingerMode.TORQUE
            else self.last_meas.finger_torque_nm
        )
        self._release_until_s = self._setpoint_last_s = -1.0
        core.finger_torque(Move(start, target, self.t_s, dur))
        return self._applied(from_nm=start, to_nm=target, until_s=self.t_s + dur)

    def _cmd_release(self, req: Request) -> Reply:
        only(req.args, {"voltage_v", "duration_s"})
        self._require_active("release")
        p = self.cfg.sequence
        volts = number(
            req.args,
            "voltage_v",
            lo=-self.cfg.limits.finger_voltage_v,
            hi=0.0,
            default=p.release_voltage_v,
        )
        dur = number(req.args, "duration_s", lo=0.01, hi=10.0, default=p.release_duration_s)
        seq = self.sequence
        if seq is not None and not seq.finished:
            seq.step = Step.ABORTED
            self.emit("step", "cancelled", "release")
        self._setpoint_last_s = -1.0
        self.core.finger_voltage(volts)
        self._release_until_s = self.t_s + dur
        return self._applied(voltage_v=volts, until_s=self._release_until_s)

    def _cmd_estop(self, req: Request) -> Reply:
        self.fault("estop", str(req.args.get("reason", "e-stop"))[:200])
        return self._applied()

    def _cmd_reset(self, req: Request) -> Reply:
        only(req.args, set())
        if self.mode is not Mode.FAULT:
            return self._applied(note="no fault to reset")
        present = [c for c in self.faults.active if self.safety.cause_present(c, self.last_meas)]
        if present:
            raise CommandError("cause_present", "fault cause still present: " + ", ".join(present))
        self.faults.clear_all(self.t_s)
        self.safety.reset()
        self.estopped = False
        self.sequence = None
        self._set_mode(Mode.INACTIVE, "reset")
        return self._applied()

    def _cmd_tare(self, req: Request) -> Reply | None:
        only(req.args, {"ticks"})
        if self.mode not in (Mode.INACTIVE, Mode.ACTIVE):
            raise CommandError("not_ready", f"tare refused in {self.mode.name.lower()}")
        seq = self.sequence
        if self.core.finger_mode is not FingerMode.OFF or (
            seq is not None and seq.step in _CONTACT_STEPS
        ):
            raise CommandError("in_contact", "tare refused: the finger is driven or in contact")
        ref = self.core.arm_ref
        if abs(self.safety.velocity_rad_s) > 0.02 or (
            self.mode is Mode.ACTIVE and not ref.done(self.t_s)
        ):
            raise CommandError("moving", "tare refused: the arm is moving")
        if self._tare_req is not None:
            raise CommandError("busy", "a tare is already running")
        self._tare_left = int(number(req.args, "ticks", lo=1, hi=5000, default=50))
        self._tare_sum = 0.0
        self._tare_n = 0
        self._tare_req = req
        return None

    def _tare_step(self, m: Measurement) -> None:
        if m.finger_fresh:
            self._tare_sum += m.adc_code
            self._tare_n += 1
        self._tare_left -= 1
        if self._tare_left == 0 and self._tare_req is not None:
            req, self._tare_req = self._tare_req, None
            if self._tare_n == 0:
                req.reply(error("no_data", "no fresh strain-gauge reading during the tare"))
                return
            try:
                offset = self.driver.calibration.tare(self._tare_sum / self._tare_n)
            except Exception as exc:
                req.reply(error("save_failed", str(exc)))
                return
            self.emit("info", "tare", f"offset {offset:.1f} counts")
            req.reply(self._applied(offset_counts=offset, samples=self._tare_n))

    def _cmd_setpoint(self, req: Request) -> Reply:
        only(req.args, {"arm_position_rad", "torque_nm"})
        self._require_active("setpoint")
        self._require_idle_sequence("setpoint")
        lim = self.cfg.limits
        if "arm_position_rad" in req.args:
            pos = number(
                req.args,
                "arm_position_rad",
                lo=lim.arm_position_min_rad,
                hi=lim.arm_position_max_rad,
            )
            ref = self.core.arm_ref
            ref.hold_at(pos)  # in place: a stream of setpoints allocates nothing
            self.core.arm_track(ref)
        if "torque_nm" in req.args:
            tq = number(
                req.args, "torque_nm", lo=-lim.finger_torque_max_nm, hi=lim.finger_torque_max_nm
            )
            if self.core.finger_mode is FingerMode.TORQUE:
                self.core.torque_ref.hold_at(tq)
            else:
                self.core.finger_torque(Move.hold(tq))
        self._setpoint_last_s = self.t_s
        return self._applied()

    def _cmd_status(self, req: Request) -> Reply:
        return ok(**self.status())

    def _cmd_faults(self, req: Request) -> Reply:
        return ok(**self.faults.as_dict())

    # ------------------------------------------------------------------ state

    def status(self) -> dict[str, Any]:
        m = self.last_meas
        seq = self.sequence
        core = self.core
        return {
            "t_s": self.t_s,
            "tick": self.tick_index,
            "mode": self.mode.name.lower(),
            "step": seq.step.name.lower() if seq is not None else "idle",
            "faults": self.faults.active,
            "arm": {
                "position_rad": _num(m.arm_position_rad),
                "reference_rad": core.arm_ref.value,
                "voltage_v": core.arm_voltage_v,
            },
            "finger": {
                "torque_nm": _num(m.finger_torque_nm),
                "reference_nm": core.torque_ref.value,
                "voltage_v": core.finger_voltage_v,
                "contact": core.finger_mode is FingerMode.TORQUE,
            },
        }


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None
