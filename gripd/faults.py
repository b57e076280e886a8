"""The fault codes, and the registry of every fault (and warning) raised, repeated, cleared.

:data:`CODES` is the one table of codes: for each, its level, a one-line cause, what
to do, and what clears it.  The ``faults`` verb serves each record with its cause
and fix, ``gripctl faults`` prints them, and ``gripd faults-doc`` renders
docs/faults.md from it (a test fails when a raised code is missing or the doc is stale).

There is one registry, the control thread's (``Supervisor.faults``).  Every change
to it is told as an event at once: a code raised (or raised again after a clear),
a code cleared.  A code raised again while it is active is counted, and told at most
every ``repeat_s`` (0.1 s of control time) with the count so far, so a fault storm
(a write failing every tick, an e-stop hammered over the API) costs ten events a
second per code and loses nothing: each event carries the record's whole state.

The I/O process holds a *replica*: a ``FaultRegistry`` built only from those events
(:meth:`FaultRegistry.apply`), so the ``faults`` verb, ``status``, ``state`` and the
event stream say the same (tests/test_fault_events.py checks it against the recording).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

#: a code raised again while active is told at most this often, with its count (control s)
REPEAT_S = 0.1
#: changes kept in ``history`` (the events have them all)
HISTORY = 256
#: a message longer than this is cut (an event must fit one slot of the event ring)
MAX_MESSAGE = 300

Level = Literal["fault", "warning"]
What = Literal["raised", "repeated", "cleared"]
#: the event kind of each change, by level: a client that only knows "fault" events
#: never mistakes a clearing for a fault
KINDS: Mapping[tuple[Level, What], str] = {
    ("fault", "raised"): "fault",
    ("fault", "repeated"): "fault",
    ("fault", "cleared"): "fault_cleared",
    ("warning", "raised"): "warning",
    ("warning", "repeated"): "warning",
    ("warning", "cleared"): "warning_cleared",
}
EVENT_KINDS = frozenset(KINDS.values())

#: tells one change: (kind, code, detail, data) -> the event's sequence number
Teller = Callable[[str, str, str, dict[str, Any]], int]

#: what clears a code: "reset", "reset once the cause is gone", a reset that reopens the link
#: or clears the boards first, "restart (gripd exits 1)",
#: or, for warnings, what makes them clear themselves
Clears = str
#: how a graded warning's figure reads: a fraction, a count per tick, seconds
Unit = Literal["fraction", "per tick", "s"]


@dataclass(frozen=True)
class Code:
    """One fault or warning code: why it is raised and what to do about it.

    A graded warning (gripd.health) also has its thresholds: raised when its figure
    over a second reaches ``raise_at``, cleared once it stays at or below ``clear_at``
    for ``CLEAR_WINDOWS`` seconds in a row (hysteresis).
    """

    code: str
    level: Level
    cause: str
    fix: str
    clears: Clears = "reset"
    raise_at: float | None = None
    clear_at: float | None = None
    unit: Unit = "fraction"

    @property
    def cause_in_measurement(self) -> bool:
        """``reset`` refuses while the tick's measurement still shows the cause."""
        return self.clears in (_GONE, _LINK_REOPEN, _BOARD_CLEAR)


_GONE: Clears = "reset once the cause is gone"
#: bus_error: what gripd.handlers.reset does with it (Driver.recover)
_LINK_REOPEN: Clears = (
    "reset: it reopens the link (the bus, the port) and clears once the reopened link's "
    "readings are fresh and show no cause"
)
#: board_fault: what gripd.handlers.reset does with it (Driver.clear_faults)
_BOARD_CLEAR: Clears = (
    "reset: it sends the boards CLEAR_FAULTS and clears once a status of each faulted board, "
    "received after it, shows no fault (CMD_OUT_OF_RANGE; OVERTEMP once cool); SUPPLY_FAULT "
    "and AMP_FAULT only once their cause is gone (the board's power cycled)"
)
_RESTART: Clears = "restart (gripd exits 1)"
_ITSELF: Clears = "itself"

#: seconds in a row at or below ``clear_at`` before a graded warning clears
CLEAR_WINDOWS = 3
#: disk_low clears once this many times recording.warn_free_mb is free
DISK_CLEAR = 1.1

# graded warnings: (raise at, clear at) of each one's figure over a 1 s window
_OVERRUNS = (0.01, 0.002)  # fraction of the ticks that overran
_READINGS = (0.01, 0.002)  # fraction of the readings lost or late
_BUS = (0.01, 0.001)  # link errors per tick
_COMMANDS = (0.05, 0.01)  # fraction of board status frames not confirming our commands
_IO_LAG = (1.0, 0.25)  # seconds of ticks the I/O process has yet to take

CODE_TABLE: tuple[Code, ...] = (
    # ---------------------------------------------------------------- commanded
    Code(
        "estop",
        "fault",
        "an e-stop: the estop verb (gripctl estop) or SIGUSR1 (a local e-stop input)",
        "find out who or what stopped the rig and why; gripctl reset when it is safe",
    ),
    Code(
        "deadman",
        "fault",
        "the setpoint stream stopped for longer than safety.deadman_s "
        "(safety.deadman_action: fault)",
        "restart the streaming client or stream faster than the deadman; gripctl reset",
    ),
    # ---------------------------------------------------------------- the grasp sequence
    Code(
        "arm_not_arrived",
        "fault",
        "the arm did not reach the sequence's target within sequence.arrive_timeout_s "
        "(blocked, friction, a weak gain)",
        "check the arm moves freely; gripctl reset; if it is only slow, raise "
        "sequence.arrive_tolerance_rad or arrive_timeout_s",
    ),
    Code(
        "no_object",
        "fault",
        "the finger closed for sequence.approach_timeout_s and felt no contact",
        "put the object at sequence.object_position_rad; check the strain gauge reads "
        "(gripctl tare at rest); gripctl reset",
    ),
    Code(
        "lost",
        "fault",
        "while the grasp should hold, the torque stayed below sequence.lost_fraction × "
        "its reference for sequence.lost_s: the object is gone (taken, or slid out)",
        "put the object back; gripctl reset (sequence.lost_action: event makes it an "
        "info event instead)",
    ),
    Code(
        "grasp_not_settled",
        "fault",
        "the contact torque did not settle within sequence.track_timeout_s",
        "check the object sits firmly and the gauge is tared; gripctl reset",
    ),
    # ---------------------------------------------------------------- sensors and limits
    Code(
        "arm_stale",
        "fault",
        "no fresh encoder reading for safety.stale_ticks ticks (frames lost, board silent)",
        "check the arm board, the bus and its termination; gripctl reset once readings come back",
        _GONE,
    ),
    Code(
        "arm_implausible",
        "fault",
        "the encoder reading is not a number, or jumped more than "
        "safety.max_encoder_step_rad in a tick",
        "check the encoder and its cable for noise; gripctl reset once readings are sane",
        _GONE,
    ),
    Code(
        "finger_stale",
        "fault",
        "no fresh strain-gauge reading for safety.stale_ticks ticks",
        "check the finger board and the bus; gripctl reset once readings come back",
        _GONE,
    ),
    Code(
        "finger_implausible",
        "fault",
        "the strain-gauge torque is not a number",
        "check the strain-gauge board; gripctl reset once it reads",
        _GONE,
    ),
    Code(
        "arm_position_limit",
        "fault",
        "the arm is outside limits.arm_position_min_rad..arm_position_max_rad",
        "with the outputs off, move the arm back inside its limits by hand; gripctl reset",
        _GONE,
    ),
    Code(
        "arm_velocity_limit",
        "fault",
        "the arm moved faster than limits.arm_velocity_max_rad_s",
        "look for a collision, a loose coupling or a bad gain; gripctl reset",
    ),
    Code(
        "torque_limit",
        "fault",
        "the finger torque went beyond limits.finger_torque_max_nm (a hard contact, an overload)",
        "unload the finger (gripctl tare if it reads torque at rest); gripctl reset",
        _GONE,
    ),
    Code(
        "bridge_open",
        "fault",
        "the strain-gauge bridge reads open: a broken wire or connector",
        "check the gauge's wiring and connector; gripctl reset once the bridge reads",
        _GONE,
    ),
    Code(
        "bridge_short",
        "fault",
        "the strain-gauge bridge reads shorted",
        "check the gauge's wiring for a short; gripctl reset once the bridge reads",
        _GONE,
    ),
    Code(
        "bridge_saturated",
        "fault",
        "the strain-gauge ADC is at full scale (an overload, or an amplifier offset)",
        "unload the finger; check the amplifier gain and offset, tare; gripctl reset",
        _GONE,
    ),
    Code(
        "encoder_error",
        "fault",
        "the arm board reports an encoder error (quadrature error, line break, index lost)",
        "check the encoder and its cable; gripctl reset once the board clears it",
        _GONE,
    ),
    # ---------------------------------------------------------------- boards and links
    Code(
        "board_watchdog",
        "fault",
        "a board zeroed its outputs: no valid command within its watchdog (20 ms)",
        "check the bus and gripd's loop (overruns in status); gripctl reset",
        _GONE,
    ),
    Code(
        "bus_error",
        "fault",
        "the bus is down: bus-off, error passive, or the link is gone",
        "check cabling, termination, bitrate and the interface (ip -details link); "
        "gripctl reset reopens the link (the bus, the port) and brings the rig back once "
        "its readings are fresh",
        _LINK_REOPEN,
    ),
    Code(
        "board_fault",
        "fault",
        "an I/O board reports a fault (over-temperature, supply, amplifier, a command "
        "out of range) or speaks another protocol version",
        "read the boards' faults (a refused reset names them; stats: driver.boards); "
        "gripctl reset clears a rejected command's latch; fix what the board reports "
        "(temperature, supply, amplifier) or use a board of this protocol version",
        _BOARD_CLEAR,
    ),
    Code(
        "driver_io",
        "fault",
        "a driver read or write failed (device gone, link error: the message says which)",
        "check the device and its cable; gripctl reset, or restart gripd if the device is gone",
    ),
    # ---------------------------------------------------------------- the daemon itself
    Code(
        "io_died",
        "fault",
        "the I/O process (recording, API) died",
        "systemd restarts gripd; the journal has the I/O process's last words",
        _RESTART,
    ),
    Code(
        "io_stalled",
        "fault",
        "the I/O process took no ticks for loop.io_stall_s (a hung disk, an overloaded host)",
        "systemd restarts gripd; check the recording disk and the host's load",
        _RESTART,
    ),
    # ---------------------------------------------------------------- warnings
    Code(
        "overruns",
        "warning",
        f"more than {_OVERRUNS[0]:.0%} of the ticks overran (skipped deadlines) in a second: "
        "the host is too slow or busy for the loop",
        "give the control thread a CPU of its own (loop.cpu) and SCHED_FIFO; look for "
        "what else runs (gripctl status: wake p99)",
        _ITSELF,
        *_OVERRUNS,
    ),
    Code(
        "readings_lost",
        "warning",
        f"more than {_READINGS[0]:.0%} of the sensor readings were lost or late in a second "
        "(frames dropped, a slow link, a loaded host)",
        "check the bus or serial link (cabling, load, the driver's counters in the stats) "
        "before the staleness fault trips",
        _ITSELF,
        *_READINGS,
    ),
    Code(
        "bus_errors",
        "warning",
        f"more than {_BUS[0]:g} link errors per tick in a second (refused or busy sends, "
        "frames of a wrong length, CAN error frames, serial frames failing their CRC or "
        "framing, read errors)",
        "check cabling, termination and bitrate, and what else is on the bus",
        _ITSELF,
        *_BUS,
        unit="per tick",
    ),
    Code(
        "commands_unconfirmed",
        "warning",
        f"more than {_COMMANDS[0]:.0%} of the boards' status frames in a second did not "
        "confirm our latest commands (LAST_CMD_COUNTER behind: commands lost or refused)",
        "check the bus towards the boards and the boards' faults (stats: driver.boards)",
        _ITSELF,
        *_COMMANDS,
    ),
    Code(
        "io_lag",
        "warning",
        f"the I/O process (recording, API) is more than {_IO_LAG[0]:g} s of ticks behind "
        "the control thread",
        "check the recording disk and the host's load before it stalls (io_stalled)",
        _ITSELF,
        *_IO_LAG,
        unit="s",
    ),
    Code(
        "realtime_refused",
        "warning",
        "the real-time set-up asked for (SCHED_FIFO, CPU affinity, mlockall) was refused",
        "run with the privileges systemd/gripd.service grants (LimitRTPRIO, LimitMEMLOCK, "
        "CAP_SYS_NICE) or set loop.priority/cpu/mlock to what the host allows",
        "a restart that gets them",
    ),
    Code(
        "not_homed",
        "warning",
        "the arm board's encoder has not seen its index pulse since power-up (ENCODER "
        "NOT_HOMED): positions, the arm's soft limits and the paper's 0 -> 1.3 rad move "
        "count from where the arm was at power-up, and the board cannot yet check for "
        "missed counts (INDEX_LOST)",
        "make sure the arm was at its zero when the boards were powered (else power them "
        "again there); the first move across the index homes it (activate is not refused)",
        "itself, on the first reading whose encoder has seen the index",
    ),
    Code(
        "disk_low",
        "warning",
        "less than recording.warn_free_mb left where the recording is written",
        "free space there or move recording.dir: below recording.min_free_mb the recording stops",
        f"itself, once {DISK_CLEAR - 1:.0%} more than recording.warn_free_mb is free",
    ),
    Code(
        "blackbox_failed",
        "warning",
        "a fault's black box (recording.blackbox_dir) could not be written: a full disk, a "
        "folder that cannot be created or written (the message says which fault and why)",
        "free space there or point recording.blackbox_dir at a writable folder; the "
        "recording itself has the ticks if it is on",
        "itself, at the next black box that is written",
    ),
    Code(
        "calibration_unsaved",
        "warning",
        "a tare's offset could not be saved to driver.calibration.file: it is lost at "
        "the next restart",
        "fix the file's folder or disk (the tare reply says why), then tare again",
        "itself, at the next tare that is saved",
    ),
)
#: the table by code
CODES: Mapping[str, Code] = {c.code: c for c in CODE_TABLE}
_UNKNOWN = Code("?", "fault", "a code without an entry in gripd.faults.CODES: a bug", "report it")


@dataclass
class FaultRecord:
    code: str
    message: str
    first_s: float
    last_s: float
    count: int = 1
    active: bool = True
    level: Level = "fault"
    #: ``count`` when the record was last told (what the replica has)
    told: int = 0
    #: when it was last told (control s)
    told_s: float = -math.inf
    #: the black-box file of its last raise (the replica only: the I/O side names it)
    blackbox: str | None = None

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "code": self.code,
            "level": self.level,
            "message": self.message,
            "first_s": self.first_s,
            "last_s": self.last_s,
            "count": self.count,
            "active": self.active,
        }
        if self.blackbox is not None:
            d["blackbox"] = self.blackbox
        return d


class FaultRegistry:
    """Every code seen: message, first and last time, count, whether active; a history.

    On the control thread ``raise_fault``/``clear_all`` change it and ``tell`` each
    change (the supervisor emits it as an event); the replica changes only through
    ``apply(event)``.  Both give the same ``as_dict()``.
    """

    def __init__(self, tell: Teller | None = None, repeat_s: float = REPEAT_S) -> None:
        self.records: dict[str, FaultRecord] = {}
        self.history: collections.deque[dict[str, Any]] = collections.deque(maxlen=HISTORY)
        self._tell_fn = tell
        self.repeat_s = repeat_s
        #: records raised again since they were last told (a plain int the tick tests)
        self.pending = 0
        self._seq = 0

    # ------------------------------------------------------------------ control side

    def raise_fault(self, code: str, message: str, t_s: float, level: Level = "fault") -> None:
        """Raise ``code``: told at once when it was not active, else counted and told soon."""
        message = message[:MAX_MESSAGE]
        rec = self.records.get(code)
        if rec is None:
            rec = self.records[code] = FaultRecord(code, message, t_s, t_s, level=level)
            self._tell(rec, "raised", t_s)
            return
        rec.count += 1
        rec.last_s = t_s
        rec.message = message
        if not rec.active:
            rec.active = True
            self._tell(rec, "raised", t_s)
        elif t_s - rec.told_s >= self.repeat_s:
            self._tell(rec, "repeated", t_s)
        elif rec.count == rec.told + 1:
            self.pending += 1

    def tell_due(self, t_s: float) -> None:
        """Tell the repeats whose ``repeat_s`` has passed (the tick calls it while pending)."""
        for rec in self.records.values():
            if rec.count > rec.told and t_s - rec.told_s >= self.repeat_s:
                self._tell(rec, "repeated", t_s)

    def flush(self, t_s: float) -> None:
        """Tell every repeat not yet told (before a clear, at shutdown)."""
        for rec in self.records.values():
            if rec.count > rec.told:
                self._tell(rec, "repeated", t_s)

    def clear_all(self, t_s: float, level: Level = "fault") -> list[str]:
        """Clear every active code of ``level`` (a reset); the codes cleared."""
        self.flush(t_s)
        cleared = []
        for rec in self.records.values():
            if rec.active and rec.level == level:
                rec.active = False
                cleared.append(rec.code)
                self._tell(rec, "cleared", t_s)
        return cleared

    def clear(self, code: str, t_s: float) -> bool:
        """Clear one active code (a warning whose figure is back to normal); True if it was."""
        rec = self.records.get(code)
        if rec is None or not rec.active:
            return False
        if rec.count > rec.told:
            self._tell(rec, "repeated", t_s)
        rec.active = False
        self._tell(rec, "cleared", t_s)
        return True

    def _tell(self, rec: FaultRecord, what: What, t_s: float) -> None:
        rec.told = rec.count
        rec.told_s = t_s
        data = {**rec.as_dict(), "what": what}
        kind = KINDS[(rec.level, what)]
        detail = "" if what == "cleared" else rec.message
        if self._tell_fn is not None:
            seq = self._tell_fn(kind, rec.code, detail, data)
        else:
            seq = self._seq
            self._seq += 1
        self.pending = sum(1 for r in self.records.values() if r.count > r.told)
        self._remember(seq, t_s, data)

    def _remember(self, seq: int, t_s: float, data: Mapping[str, Any]) -> None:
        self.history.append(
            {
                "seq": seq,
                "t_s": t_s,
                "code": data["code"],
                "level": data["level"],
                "what": data["what"],
                "count": data["count"],
                "message": data["message"],
            }
        )

    # ------------------------------------------------------------------ replica side

    def apply(self, ev: Mapping[str, Any]) -> bool:
        """Take one event of the control side's registry; False if it is not one."""
        data = ev.get("data")
        if ev.get("kind") not in EVENT_KINDS or not isinstance(data, Mapping):
            return False
        try:
            code = str(data["code"])
            box = data.get("blackbox")
            prev = self.records.get(code)
            if box is None and prev is not None and data["what"] != "raised":
                box = prev.blackbox  # a repeat or a clearing of the same raise
            rec = FaultRecord(
                code,
                str(data["message"]),
                float(data["first_s"]),
                float(data["last_s"]),
                int(data["count"]),
                bool(data["active"]),
                "warning" if data["level"] == "warning" else "fault",
                blackbox=None if box is None else str(box),
            )
            self._remember(int(ev["seq"]), float(ev["t_s"]), data)
        except (KeyError, TypeError, ValueError):
            return False
        rec.told = rec.count
        self.records[code] = rec
        return True

    # ------------------------------------------------------------------ both

    @property
    def active(self) -> list[str]:
        """The active fault codes."""
        return [r.code for r in self.records.values() if r.active and r.level == "fault"]

    @property
    def warnings(self) -> list[str]:
        """The active warning codes."""
        return [r.code for r in self.records.values() if r.active and r.level == "warning"]

    def as_dict(self) -> dict[str, Any]:
        """What the ``faults`` verb serves: the active codes, each record with its code's
        cause and fix (faults and warnings apart), and the changes as events told them."""
        return {
            "active": self.active,
            "warnings": self.warnings,
            "faults": self._served("fault"),
            "warning_records": self._served("warning"),
            "history": list(self.history),
        }

    def _served(self, level: Level) -> list[dict[str, Any]]:
        return [
            {
                **r.as_dict(),
                "blackbox": r.blackbox,
                "cause": info.cause,
                "fix": info.fix,
                "clears": info.clears,
            }
            for r in self.records.values()
            if r.level == level
            for info in (CODES.get(r.code, _UNKNOWN),)
        ]


# ---------------------------------------------------------------------- docs/faults.md


def _cleared_by(c: Code) -> str:
    if c.clear_at is None:
        return c.clears
    v = c.clear_at
    figure = {"fraction": f"{v:.1%}", "per tick": f"{v:g} per tick", "s": f"{v:g} s"}[c.unit]
    return f"{c.clears}, once at or below {figure} for {CLEAR_WINDOWS} s in a row"


def render_markdown() -> str:
    """docs/faults.md, from :data:`CODE_TABLE` (``gripd faults-doc`` writes it)."""
    lines = [
        "# Fault and warning codes",
        "",
        "Generated by `gripd faults-doc -o docs/faults.md` from `gripd/faults.py` (`CODES`);",
        "a test fails when this file is stale or a code gripd raises has no entry.",
        "",
        "A **fault** latches: both outputs go to zero on the tick it is seen and the rig",
        "stays in `fault` until what the last column says.  A **warning** leaves the rig",
        "running: it says something is degrading before it fails, and clears itself once",
        "the figure is back below its threshold.  `gripctl faults` (the `faults` verb)",
        "shows every code seen with its cause and fix; `state` and `status` list the",
        "active ones; each raise, repeat and clearing is an event (docs/api.md).",
    ]
    for level, title in (("fault", "Faults"), ("warning", "Warnings")):
        codes = [c for c in CODE_TABLE if c.level == level]
        if not codes:
            continue
        lines += ["", f"## {title}", "", "| code | cause | what to do | cleared by |"]
        lines.append("|---|---|---|---|")
        lines += [f"| `{c.code}` | {c.cause} | {c.fix} | {_cleared_by(c)} |" for c in codes]
    return "\n".join(lines) + "\n"
