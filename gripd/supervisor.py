"""The supervisor: the lifecycle (gripd.lifecycle), the one fault path, and the tick.

``tick`` is the hot path, in four stages, each a method:

1. ``_take_commands``: at most a few requests from the command queue, each applied
   on this tick by its handler (gripd.handlers);
2. ``_read_and_check``: one ``driver.read()``, the safety checks, the lifecycle's
   reaction (sensors verified, or a fault);
3. ``_control``: the sequence and the controllers (ACTIVE only, else zero volts),
   a tare's sample, one ``driver.write()``;
4. ``_record``: one row into the tick ring.

Every fault goes through :meth:`Supervisor.fault`.  The tick allocates nothing
it can avoid: plain-int flags and module constants instead of enum arithmetic
and lookups, one preallocated command, the driver's own measurement.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Final

from pydantic import BaseModel

from gripd.commands import (
    VERB_TABLE,
    ArgCheck,
    CommandError,
    CommandQueue,
    Reply,
    Request,
    error,
)
from gripd.config import Config
from gripd.control.core import ControlCore, FingerMode
from gripd.control.references import Move
from gripd.control.sequence import FINAL_STEPS, GraspSequence, Step
from gripd.drivers.base import Command, Driver, Measurement
from gripd.errors import DriverError
from gripd.faults import FaultRegistry
from gripd.handlers import HANDLERS, RAW_ARGS, Handler, Recovery, Tare
from gripd.ipc import ShmCommandQueue
from gripd.lifecycle import Mode
from gripd.ring import Flags, TickRing
from gripd.safety import SafetyMonitor

#: the final steps' event names (their events carry the outcome)
_FINAL_NAMES = frozenset(s.name.lower() for s in FINAL_STEPS)

__all__ = ["Mode", "Supervisor", "SupervisorEvent"]

#: {"seq", "t_s", "kind", "name", "detail"} and, for the fault registry's, "data": kind is
#: "mode", "step", "command", "info", or fault/fault_cleared/warning/warning_cleared
#: (gripd.faults); seq counts the events from 0
SupervisorEvent = dict[str, Any]

# plain ints: IntFlag arithmetic costs microseconds per tick.  Final: compiled, each is
# a C global (a module attribute is a dict lookup by name per use)
_F_IP: Final = int(Flags.IP)
_F_FP: Final = int(Flags.FP)
_F_IMPACT: Final = int(Flags.IMPACT)
_F_ARM_FRESH: Final = int(Flags.ARM_FRESH)
_F_FINGER_FRESH: Final = int(Flags.FINGER_FRESH)
_F_FAULT: Final = int(Flags.FAULT)
_F_ESTOP: Final = int(Flags.ESTOP)
_F_OVERRUN: Final = int(Flags.OVERRUN)
_F_HOMED: Final = int(Flags.HOMED)

# module constants: an enum member lookup per use costs on the hot path
_UNCONFIGURED: Final = Mode.UNCONFIGURED
_INACTIVE: Final = Mode.INACTIVE
_ACTIVE: Final = Mode.ACTIVE
_FAULT: Final = Mode.FAULT
_ACTIVE_CODE: Final = int(Mode.ACTIVE)
_TORQUE: Final = FingerMode.TORQUE
_DONE: Final = Step.DONE
_FAULT_STEP: Final = Step.FAULT
_CANCELLED: Final = Step.CANCELLED

_COMMANDS_PER_TICK: Final = 4
#: the e-stop fault's message when SIGUSR1 raised it (a replay tells it from the verb's)
ESTOP_SIGNAL_MESSAGE = "e-stop (SIGUSR1)"


class Supervisor:
    """Owns the driver's outputs.  Call ``tick`` once per period from the control thread.

    The handlers of gripd.handlers change ``mode`` (through ``set_mode``), ``core``,
    ``sequence``, ``estopped``, the timed actions ``setpoint_last_s`` and
    ``release_until_s`` (control time, -1 when off) and ``tare``; nothing else does.
    """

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
        self._predict_missed = cfg.controller.arm_missed_reading == "predict"
        self._deadman_s = cfg.safety.deadman_s
        #: verb -> (handler, its arguments' check or None when it checks them itself, quiet)
        self._handlers: dict[str, tuple[Handler, ArgCheck | None, bool]] = {
            v.name: (HANDLERS[v.name], None if v.name in RAW_ARGS else ArgCheck(v, cfg), v.quiet)
            for v in VERB_TABLE
            if not v.read
        }
        #: the one fault registry: every change to it is an event (gripd.faults)
        self.faults = FaultRegistry(tell=self.emit)
        self._event_seq = 0
        self.mode = Mode.UNCONFIGURED
        self._mode_code = 0
        #: the FAULT and ESTOP bits of the tick rows, kept with the mode
        self._mode_flags = 0
        self.sequence: GraspSequence | None = None
        self.verify_ticks = verify_ticks
        self._good_ticks = 0
        self._cmd = Command()
        self.t_s = 0.0
        self.tick_index = 0
        self.estopped = False
        self.events: list[SupervisorEvent] = []
        self.last_meas = Measurement()
        #: the arm position the controllers use this tick (the reading, or its extrapolation)
        self.theta_rad = 0.0
        self.theta_measured = True
        self.setpoint_last_s = -1.0
        self.release_until_s = -1.0
        self.tare = Tare()
        #: a reset waiting for the readings after a reopened link or a board clear
        self.recovery = Recovery()
        #: set from a signal handler (SIGUSR1): applied at the start of the next tick
        self.estop_requested = False
        #: inside stage 1 (the command events say so)
        self._in_tick = False
        #: readings sampled before the tick they were used in (skipped deadlines)
        self.late_readings = 0
        #: the not_homed warning is raised (the arm board's encoder has not seen its index)
        self._not_homed = False

    @property
    def active(self) -> bool:
        return self._mode_code == _ACTIVE_CODE

    # ------------------------------------------------------------------ events and faults

    def emit(
        self, kind: str, name: str, detail: str = "", data: dict[str, Any] | None = None
    ) -> int:
        """Tell the I/O side (and ``events``) what happened now; the event's number."""
        seq = self._event_seq
        self._event_seq = seq + 1
        ev: SupervisorEvent = {"seq": seq, "t_s": self.t_s, "kind": kind, "name": name}
        ev["detail"] = detail
        if data is not None:
            ev["data"] = data
        self.events.append(ev)
        if len(self.events) > 4096:
            del self.events[:2048]
        if self.on_event is not None:
            self.on_event(ev)
        return seq

    def set_mode(self, mode: Mode, reason: str) -> None:
        """Enter ``mode``; outside ACTIVE the command stays at zero volts."""
        if mode is not self.mode:
            self.mode = mode
            self._mode_code = mode.value
            if mode is not _ACTIVE:
                self._zero_outputs()
            # faulted or e-stopped: the boards hold their outputs off too (SYNC.ESTOP)
            self._cmd.estop = mode is _FAULT
            self.emit("mode", mode.name.lower(), reason)
        self._update_mode_flags()

    def _zero_outputs(self) -> None:
        cmd = self._cmd
        cmd.arm_voltage_v = cmd.finger_voltage_v = 0.0
        cmd.enable = False

    def _update_mode_flags(self) -> None:
        flags = 0
        if self.mode is not _ACTIVE:
            if self.mode is _FAULT:
                flags |= _F_FAULT
            if self.estopped:
                flags |= _F_ESTOP
        self._mode_flags = flags

    def fault(self, code: str, message: str) -> None:
        """The one safety path: latch FAULT, zero both outputs (on this tick), keep the reason.

        Every call is counted in the registry, and told as an event (a repeat within
        gripd.faults.REPEAT_S is told with its count a little later, never dropped).
        """
        # a running grasp ends first: its final step event comes before the fault's
        self.end_sequence(Step.FAULT, f"{code}: {message}")
        if self.recovery.request is not None and code not in self.faults.active:
            self.recovery.abort(code)  # a new fault: not the reset's to clear
        self.faults.raise_fault(code, message, self.t_s)
        self.core.all_off()
        self.release_until_s = -1.0
        self.setpoint_last_s = -1.0
        if self.tare.request is not None:
            self.tare.abort(code)
        if code == "estop":
            self.estopped = True
        self.set_mode(Mode.FAULT, f"{code}: {message}")  # zeroes the command

    def warn(self, code: str, message: str) -> None:
        """Raise a warning (gripd.health): told as an event, outputs untouched."""
        self.faults.raise_fault(code, message, self.t_s, level="warning")

    def clear_warning(self, code: str) -> None:
        self.faults.clear(code, self.t_s)

    def sequence_events(self, seq: GraspSequence, since: int, notes_since: int) -> None:
        """The sequence's new steps and notes as events; its fault through ``fault``.

        The final step's event carries the outcome (``data.outcome``); a note
        (``slipped``, ``lost`` as an event) is an ``info`` event.
        """
        for _t, name, detail in seq.notes[notes_since:]:
            self.emit("info", name, detail)
        for _t, name, detail in seq.events[since:]:
            if name in _FINAL_NAMES:
                self.emit("step", name, detail, {"outcome": seq.outcome})
            else:
                self.emit("step", name, detail)
        if seq.fault is not None:
            self.fault(*seq.fault)

    def end_sequence(self, step: Step, why: str) -> None:
        """End a running grasp sequence in ``step`` (FAULT or CANCELLED), with its event.

        The sequence stays (finished) until the next grasp replaces it, so ``state``,
        ``status``, the events and the tick rows all show its final step meanwhile.
        """
        seq = self.sequence
        if seq is not None and not seq.finished:
            since = len(seq.events)
            seq.end(self.t_s, step, why)
            self.sequence_events(seq, since, len(seq.notes))

    # ------------------------------------------------------------------ the tick

    def tick(
        self,
        tick_index: int,
        wake_latency_s: float = 0.0,
        compute_start_s: float = 0.0,
        clock: Callable[[], float] | None = None,
        overrun: bool = False,
    ) -> None:
        """One control period: commands, read and check, control and write, record."""
        t = tick_index * self.period_s
        self.t_s = t
        self.tick_index = tick_index
        if self.estop_requested:
            self.estop_requested = False
            self.fault("estop", ESTOP_SIGNAL_MESSAGE)
        faults = self.faults
        if faults.pending:
            faults.tell_due(t)
        if self._has_pending():
            self._take_commands()
        m = self._read_and_check(tick_index)
        self._control(t, m)
        ring = self.ring
        if ring is not None:
            self._record(
                ring,
                tick_index,
                t,
                m,
                wake_latency_s,
                clock() - compute_start_s if clock is not None else 0.0,
                overrun,
            )

    def run_ticks(self, first_tick: int, n: int) -> None:
        """Ticks ``first_tick`` .. ``first_tick + n - 1`` back to back (virtual time).

        Compiled, the loop runs in C: ``tick`` from a Python loop costs its call (the
        arguments parsed, the defaults filled in) on every tick.
        """
        for k in range(first_tick, first_tick + n):
            self.tick(k)

    def _take_commands(self) -> None:
        """Stage 1: a few requests from the queue, each applied now."""
        self._in_tick = True
        try:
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
        finally:
            self._in_tick = False

    def _read_and_check(self, tick_index: int) -> Measurement:
        """Stage 2: one read, the safety checks, and what the lifecycle makes of them."""
        try:
            m = self.driver.read()
        except DriverError as exc:
            m = self.last_meas
            m.arm_fresh = m.finger_fresh = False
            self.fault("driver_io", f"read failed: {exc}")
        self.last_meas = m
        if m.arm_fresh and m.arm_homed == self._not_homed:  # homing changed
            self._homing(m.arm_homed)
        age = m.age_ticks  # > 0: sampled before deadlines the loop skipped
        if age > 0:
            self.late_readings += 2  # both sensors' (the health warnings' figure)
            # the row will hold the extrapolation: the reading itself for a replay (rare:
            # only after an overrun on a board driver)
            self.emit(
                "info", "late_reading", data={"age_ticks": age, "arm_rad": m.arm_position_rad}
            )
            problem = self.safety.check(m, tick_index - age)
        else:
            problem = self.safety.check(m, tick_index)
        theta = m.arm_position_rad
        #: whether theta is this tick's reading (the arm loop's observer trusts only those)
        self.theta_measured = m.arm_fresh and age <= 0
        if (age > 0 or not m.arm_fresh) and self._predict_missed:
            # a lost (or old) reading is a tick or more behind the arm, and the arm
            # loop's high gain would turn that into a kick; extrapolate to this tick
            # instead (the recording shows the estimate; ARM_FRESH says which it is)
            guess = self.safety.predicted_position_rad(tick_index)
            if guess == guess:  # NaN before the first reading
                theta = guess
        self.theta_rad = theta
        mode = self.mode
        if mode is _UNCONFIGURED:
            self._good_ticks = 0 if problem else self._good_ticks + 1
            if self._good_ticks >= self.verify_ticks:
                self.set_mode(_INACTIVE, "sensors verified")
        elif problem is not None and (mode is _ACTIVE or mode is _INACTIVE):
            self.fault(*problem)
        return m

    def _homing(self, homed: bool) -> None:
        """not_homed while the arm board's readings say its encoder has not seen the
        index; cleared on the first that says it has.  Never refuses anything: the
        positions count from the power-up position meanwhile (docs/api.md, ``homed``)."""
        self._not_homed = not homed
        if homed:
            self.clear_warning("not_homed")
        else:
            self.warn(
                "not_homed",
                "the arm board's encoder has not seen its index since power-up: "
                "positions count from the power-up position",
            )

    def _control(self, t: float, m: Measurement) -> None:
        """Stage 3: the sequence and the controllers (zero volts unless ACTIVE), the write."""
        cmd = self._cmd
        if self._mode_code == _ACTIVE_CODE:
            core = self.core
            theta = self.theta_rad
            gamma = m.finger_torque_nm
            seq = self.sequence
            if seq is not None:
                step = seq.step
                if step is not _DONE and step is not _FAULT_STEP and step is not _CANCELLED:
                    n_ev = len(seq.events)
                    n_notes = len(seq.notes)
                    seq.update(t, theta, gamma)
                    if seq.step is not step or len(seq.notes) != n_notes:
                        self.sequence_events(seq, n_ev, n_notes)
            if self.setpoint_last_s >= 0.0 and t - self.setpoint_last_s > self._deadman_s:
                self._deadman()
            if self.release_until_s >= 0.0 and t >= self.release_until_s:
                self.release_until_s = -1.0
                core.finger_off()
                self.emit("info", "released")
            if self._mode_code == _ACTIVE_CODE:  # the sequence or the deadman may have faulted
                core.step(t, theta, gamma, self.theta_measured)
                cmd.arm_voltage_v = core.arm_voltage_v
                cmd.finger_voltage_v = core.finger_voltage_v
                cmd.enable = True
        # outside ACTIVE the command is zero: set_mode zeroed it on the way out
        tare = self.tare
        if tare.left:
            tare.step(self, m)
        recovery = self.recovery
        if recovery.left:
            recovery.step(self, m)
        try:
            self.driver.write(cmd)
        except DriverError as exc:
            self.fault("driver_io", f"write failed: {exc}")

    def _record(
        self,
        ring: TickRing,
        tick_index: int,
        t: float,
        m: Measurement,
        wake_latency_s: float,
        compute_s: float,
        overrun: bool,
    ) -> None:
        """Stage 4: this tick's row into the ring."""
        core = self.core
        cmd = self._cmd
        seq = self.sequence
        flags = self._mode_flags
        if m.arm_fresh:
            flags |= _F_ARM_FRESH
        if m.finger_fresh:
            flags |= _F_FINGER_FRESH
        if core.finger_mode is _TORQUE:
            flags |= _F_IMPACT
        if overrun:
            flags |= _F_OVERRUN
        if m.arm_homed:
            flags |= _F_HOMED
        step = 0
        if seq is not None:
            step = seq.step  # an IntEnum: packed as its value
            if seq.ip:
                flags |= _F_IP
            if seq.fp:
                flags |= _F_FP
        ring.push(
            tick_index,
            t,
            core.arm_ref.value,
            self.theta_rad,
            core.arm_desired_v,
            cmd.arm_voltage_v,
            core.torque_ref.value,
            m.finger_torque_nm,
            core.finger_desired_v,
            cmd.finger_voltage_v,
            wake_latency_s,
            compute_s,
            m.status,
            flags,
            self._mode_code,
            step,
        )

    def shutdown(self, reason: str) -> None:
        """Enter SHUTDOWN and run one last tick: zero volts written and recorded."""
        self.faults.flush(self.t_s)
        self.core.all_off()
        self.set_mode(Mode.SHUTDOWN, reason)
        self.tick(self.tick_index + 1)

    def _deadman(self) -> None:
        self.setpoint_last_s = -1.0
        if self.cfg.safety.deadman_action == "fault":
            self.fault("deadman", f"no setpoint for {self.cfg.safety.deadman_s:g} s")
        else:
            self.core.arm_track(Move.hold(self.core.arm_ref.value))
            self.core.finger_off()
            self.emit("info", "deadman", "setpoint stream stopped: holding, finger off")

    # ------------------------------------------------------------------ commands

    def apply(self, req: Request) -> Reply | None:
        """Apply one request now; None when the reply comes later (tare)."""
        entry = self._handlers.get(req.verb)
        if entry is None:
            raise CommandError("unknown_verb", f"unknown command {req.verb!r}")
        handler, check, quiet = entry
        out = handler(self, req, req.args if check is None else check(req.args))
        # a command event for what changed the rig: not for a no-op (a "note" says why); with
        # what a replay needs to apply it again: its arguments, and whether it was taken in
        # a tick's first stage or between ticks (a loop hook's, seen by the next tick)
        if out is not None and out["ok"] and not quiet and "note" not in out:
            self.emit(
                "command", req.verb, data={"args": _plain(req.args), "in_tick": self._in_tick}
            )
        return out


def _plain(args: Mapping[str, Any]) -> dict[str, Any]:
    """A request's arguments as JSON values (a grasp's parameters may be a config section)."""
    return {
        k: v.model_dump(mode="json") if isinstance(v, BaseModel) else v for k, v in args.items()
    }
