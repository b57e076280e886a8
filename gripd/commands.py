"""Commands: the one verb table, and how requests reach the control thread.

Every verb is declared once, in :data:`VERB_TABLE`: its arguments (kind, range,
default, help), whether it changes the rig, the error codes the control thread
may answer it with, and its help text.  The Zenoh API (kinds of the arguments,
who may send what), gripctl (its sub-commands and options), the supervisor
(ranges and defaults, checked on the control thread) and docs/api.md read it
from here.  What each verb *does* is in :mod:`gripd.handlers`.

Clients (the Zenoh API, the CLI, tests) never touch the controllers: they put
a :class:`Request` into a :class:`CommandQueue`; the control thread takes at
most a few per tick without blocking, applies each on that tick and answers
through the request's ``reply`` callback exactly once, with
``{"ok": true, ...}`` or ``{"ok": false, "error": {"code", "message"}}``.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_origin

from gripd.config import Config, SequenceConfig

Reply = dict[str, Any]

#: argument kinds: a JSON number, an integer (an integral float is fine), a string
Kind = Literal["number", "integer", "string"]
#: a bound or a default: a number, or a config path (``"limits.finger_voltage_v"``,
#: a leading ``-`` negates it) resolved against the rig's config
Bound = float | str | None

#: longest string argument (``estop``'s reason)
MAX_TEXT = 200


@dataclass(frozen=True)
class Arg:
    """One argument of a verb."""

    name: str
    kind: Kind
    help: str
    lo: Bound = None
    hi: Bound = None
    default: Bound = None
    #: may be left out although it has no default (``setpoint``'s two arguments)
    optional: bool = False

    @property
    def required(self) -> bool:
        return self.default is None and not self.optional


@dataclass(frozen=True)
class Verb:
    """One verb of the API: ``gripd/<rig>/cmd/<name>``."""

    name: str
    help: str
    args: tuple[Arg, ...] = ()
    #: changes the rig: a viewer may not send it, and it goes to the control thread
    mutating: bool = True
    #: applied without a ``command`` event (a setpoint stream would flood the events)
    quiet: bool = False
    #: error codes the control thread may answer it with, beyond its arguments' checks
    errors: tuple[str, ...] = ()
    #: the API answers it itself (``status``, ``faults``, ``config``); never queued
    read: bool = False
    #: sent by gripd's own I/O process only: no API key, no gripctl command
    internal: bool = False


def _sequence_args() -> tuple[Arg, ...]:
    # grasp: any field of the sequence section, over the rig's configured values
    # (validated whole by the API; ranges are the section's own)
    return tuple(
        Arg(
            name,
            "integer"
            if info.annotation is int
            else ("string" if get_origin(info.annotation) is Literal else "number"),
            info.description or f"sequence.{name}",
            optional=True,
        )
        for name, info in SequenceConfig.model_fields.items()
    )


_POSITION = ("limits.arm_position_min_rad", "limits.arm_position_max_rad")
_TORQUE = ("-limits.finger_torque_max_nm", "limits.finger_torque_max_nm")

VERB_TABLE: tuple[Verb, ...] = (
    Verb("status", "the state, plus the API's counters", mutating=False, read=True),
    Verb("faults", "the fault registry, with each code's cause and fix", mutating=False, read=True),
    Verb("config", "the rig's resolved config, secrets redacted", mutating=False, read=True),
    Verb(
        "activate",
        "inactive -> active: the arm holds where it is (bumpless)",
        errors=("faulted", "not_ready"),
    ),
    Verb("deactivate", "active -> inactive: outputs zero"),
    Verb(
        "grasp",
        "the whole grasp-and-move cycle, these fields over the configured ones",
        args=_sequence_args(),
        errors=("not_active", "busy", "out_of_range", "bad_argument"),
    ),
    Verb(
        "move",
        "smooth arm move from the current reference",
        args=(
            Arg("position_rad", "number", "target arm position (rad)", *_POSITION),
            Arg("duration_s", "number", "duration of the move (s)", 0.05, 600.0),
        ),
        errors=("not_active", "busy"),
    ),
    Verb(
        "torque",
        "finger torque ramp (torque control)",
        args=(
            Arg("torque_nm", "number", "target finger torque (N·m)", *_TORQUE),
            Arg("duration_s", "number", "duration of the ramp (s)", 0.0, 600.0, default=1.0),
        ),
        errors=("not_active", "busy"),
    ),
    Verb(
        "release",
        "open the finger (a voltage for a while); cancels a running grasp",
        args=(
            Arg(
                "voltage_v",
                "number",
                "finger voltage (V)",
                "-limits.finger_voltage_v",
                0.0,
                default="sequence.release_voltage_v",
            ),
            Arg(
                "duration_s",
                "number",
                "how long (s)",
                0.01,
                10.0,
                default="sequence.release_duration_s",
            ),
        ),
        errors=("not_active",),
    ),
    Verb(
        "estop",
        "latched e-stop: outputs zero on that tick",
        args=(Arg("reason", "string", f"why (at most {MAX_TEXT} characters)", optional=True),),
    ),
    Verb(
        "reset",
        "fault -> inactive once the cause is gone (a link fault: the link reopened first; "
        "a board fault: the boards sent CLEAR_FAULTS first)",
        errors=("cause_present", "busy", "faulted"),
    ),
    Verb(
        "tare",
        "zero the strain gauge (not in contact, not moving); replies when done",
        args=(Arg("ticks", "integer", "ticks to average", 1, 5000, default=50),),
        errors=("not_ready", "in_contact", "moving", "busy", "no_data", "faulted"),
    ),
    Verb(
        "setpoint",
        "one streamed setpoint (deadman safety.deadman_s applies)",
        args=(
            Arg("arm_position_rad", "number", "arm reference (rad)", *_POSITION, optional=True),
            Arg("torque_nm", "number", "finger torque reference (N·m)", *_TORQUE, optional=True),
        ),
        errors=("not_active", "busy"),
        quiet=True,
    ),
    Verb(
        "health",
        "a warning the I/O process sees (disk_low, calibration_unsaved) raised or cleared",
        args=(
            Arg("code", "string", "a warning code of gripd.faults.CODES"),
            Arg("message", "string", "what it saw", optional=True),
            Arg("active", "integer", "1 raises it, 0 clears it", 0, 1),
        ),
        errors=("bad_argument",),
        quiet=True,
        internal=True,
    ),
    Verb(
        "io_event",
        "an info event the I/O process tells (the API's refusals: wildcard_refused)",
        args=(
            Arg("name", "string", "the event's name"),
            Arg("detail", "string", "what happened", optional=True),
        ),
        quiet=True,
        internal=True,
    ),
)

#: the table by verb name (the internal verbs included)
VERB_BY_NAME: Mapping[str, Verb] = {v.name: v for v in VERB_TABLE}
#: the verbs of the API
VERBS = frozenset(v.name for v in VERB_TABLE if not v.internal)
#: verbs that change the rig (a viewer may not send them)
MUTATING_VERBS = frozenset(v.name for v in VERB_TABLE if v.mutating and not v.internal)
#: verbs that only read
READ_VERBS = VERBS - MUTATING_VERBS

#: every error code a reply may carry, and what it means (docs/api.md lists the same)
ERRORS: Mapping[str, str] = {
    "bad_json": "not UTF-8, not JSON, NaN/Infinity, a number beyond a double, an integer "
    "beyond 2^53, a string holding a lone surrogate",
    "bad_argument": "not a JSON object, an unknown argument, a wrong type or null, "
    "a required argument missing",
    "too_large": "the payload is over api.max_payload_bytes (white space included)",
    "unknown_verb": "cmd/<x> where <x> is no verb",
    "bad_key": "a mutating verb queried (or a setpoint put) through a wildcard",
    "busy": "the command ring is full; a grasp sequence is running; a tare is running; "
    "a reset is checking the readings after a reopened link or a board clear",
    "timeout": "the control thread did not answer within api.command_timeout_s",
    "shutting_down": "the daemon stopped while the command was queued",
    "internal": "a bug of ours (the message says which); the daemon keeps serving",
    "out_of_range": "a value outside its range or the rig's limits",
    "not_active": "the verb needs the active mode",
    "faulted": "activate or tare from fault; a tare or a reset cut short by a new fault",
    "not_ready": "activate or tare before the sensors were verified",
    "cause_present": "reset while the fault's cause persists (a link not reopened, or "
    "without fresh readings 0.5 s after it was)",
    "in_contact": "tare refused: the finger is driven or in contact",
    "moving": "tare refused: the arm is moving",
    "no_data": "tare got no fresh strain-gauge reading",
    "reply_too_large": "the reply did not fit the reply ring (should not happen)",
    "read_only": "the rig is a recording played back (gripd replay --publish): no commands",
}


#: what any query may be answered with (the payload's checks; a bug of ours)
QUERY_ERRORS = ("bad_json", "too_large", "bad_argument", "internal")
#: what any mutating verb may be answered with besides (the way to and from the loop)
COMMAND_ERRORS = ("bad_key", "busy", "timeout", "shutting_down", "reply_too_large", "read_only")


def possible_errors(verb: Verb) -> tuple[str, ...]:
    """Every error code a query of ``verb`` may get, the API's own included (docs/api.md)."""
    codes = list(QUERY_ERRORS)
    if not verb.read:
        codes += COMMAND_ERRORS
    if any(a.lo is not None or a.hi is not None for a in verb.args) or verb.name == "grasp":
        codes.append("out_of_range")
    codes += verb.errors
    return tuple(dict.fromkeys(codes))


def ok(**data: Any) -> Reply:
    return {"ok": True, **data}


def error(code: str, message: str) -> Reply:
    return {"ok": False, "error": {"code": code, "message": message}}


class CommandError(Exception):
    """A request that is refused; carries the reply's error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


# ---------------------------------------------------------------------- argument checks


def check_value(verb: str, key: str, kind: Kind, v: Any) -> Any:
    """One argument of the right kind (JSON-strict: no bool for a number, no null)."""
    if kind == "string":
        if not isinstance(v, str):
            raise CommandError("bad_argument", f"{verb}: {key!r} must be a string")
        if len(v) > MAX_TEXT:
            raise CommandError("bad_argument", f"{verb}: {key!r} is longer than {MAX_TEXT}")
        return v
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise CommandError("bad_argument", f"{verb}: {key!r} must be a number, got {_json_type(v)}")
    if not math.isfinite(v):  # only reachable for values built in Python, not parsed JSON
        raise CommandError("bad_argument", f"{verb}: {key!r} must be finite")
    if kind == "integer":
        if isinstance(v, float):
            if not v.is_integer():
                raise CommandError("bad_argument", f"{verb}: {key!r} must be an integer")
            v = int(v)
        return v
    return float(v)


def check_names(verb: str, args: Mapping[str, Any], allowed: Mapping[str, Any]) -> None:
    """bad_argument for an argument the verb does not take."""
    unknown = sorted(set(args) - set(allowed))
    if unknown:
        names = ", ".join(sorted(allowed)) if allowed else "none"
        raise CommandError(
            "bad_argument",
            f"{verb}: unknown argument(s) {', '.join(map(repr, unknown))} (allowed: {names})",
        )


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def resolve(cfg: Config, bound: Bound) -> float | None:
    """A bound or default as a number: a config path is looked up in ``cfg``."""
    if bound is None or isinstance(bound, int | float):
        return bound
    sign, path = (-1.0, bound[1:]) if bound.startswith("-") else (1.0, bound)
    value: Any = cfg
    for part in path.split("."):
        value = getattr(value, part)
    return sign * float(value)


class ArgCheck:
    """A verb's arguments checked against the rig's limits (built once per supervisor).

    ``__call__`` returns the arguments with their kinds enforced, ranges checked
    and defaults filled in; an optional argument without a default is left out.
    """

    __slots__ = ("_specs", "verb")

    def __init__(self, verb: Verb, cfg: Config) -> None:
        self.verb = verb.name
        self._specs = {
            a.name: (a.kind, resolve(cfg, a.lo), resolve(cfg, a.hi), resolve(cfg, a.default), a)
            for a in verb.args
        }

    def __call__(self, args: Mapping[str, Any]) -> dict[str, Any]:
        verb = self.verb
        specs = self._specs
        if args and not args.keys() <= specs.keys():
            check_names(verb, args, specs)
        out: dict[str, Any] = {}
        for key, (kind, lo, hi, default, arg) in specs.items():
            v = args.get(key)
            if v is None:
                if default is not None:
                    out[key] = int(default) if kind == "integer" else default
                elif arg.required:
                    raise CommandError("bad_argument", f"{verb}: missing {key!r}")
                continue
            v = check_value(verb, key, kind, v)
            if lo is not None and v < lo:
                raise CommandError("out_of_range", f"{verb}: {key!r} must be >= {lo:g}, got {v:g}")
            if hi is not None and v > hi:
                raise CommandError("out_of_range", f"{verb}: {key!r} must be <= {hi:g}, got {v:g}")
            out[key] = v
        return out


# ---------------------------------------------------------------------- the queue


@dataclass
class Request:
    verb: str
    args: Mapping[str, Any] = field(default_factory=dict)
    #: called once, on the control thread, with the reply; must not block
    reply: Callable[[Reply], None] = lambda _r: None
    #: time the request was accepted (for latency figures), monotonic s
    submitted_s: float = 0.0


class CommandQueue:
    """Bounded multi-producer, single-consumer queue; ``put`` refuses when full."""

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._q: collections.deque[Request] = collections.deque()
        self.rejected = 0
        #: cheap emptiness test for the hot path
        self.has_pending = self._q.__len__

    def put(self, req: Request) -> bool:
        # deque.append/popleft are atomic under the GIL; the length check may let a
        # producer race one slot past capacity, which is harmless
        if len(self._q) >= self.capacity:
            self.rejected += 1
            return False
        self._q.append(req)
        return True

    def poll(self) -> Request | None:
        """The oldest request, or None; never blocks."""
        q = self._q
        return q.popleft() if q else None

    def __len__(self) -> int:
        return len(self._q)
