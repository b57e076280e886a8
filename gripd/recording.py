"""Recordings and the live view's channels, in Foxglove's conventions (docs/recording.md).

Every channel has a schema the Foxglove app decodes without extensions, and the same topic
in an MCAP file as in the live Foxglove WebSocket view (:mod:`gripd.live`):

* ``/gripd/ticks``: one message per tick, encoding ``cdr`` with a ``ros2msg`` schema
  (``gripd/msg/Tick``) generated from :data:`gripd.ring.TICK_FIELDS`.  The ring's row
  layout is already naturally aligned, so a message is the 4-byte CDR little-endian
  header followed by the row's bytes, untouched (NaN readings stay NaN).
* ``/gripd/events``: JSON (``jsonschema`` ``gripd.Event``): mode changes, sequence steps,
  faults, commands and warnings, each with its control time.
* ``/gripd/log``: the same events as ``foxglove.Log`` (JSON), for Foxglove's Log panel.
* ``/gripd/state``: JSON ``gripd.State`` (the Zenoh API's ``state``), 10 times a second.
* ``/gripd/faults``: JSON ``gripd.Faults`` (the ``faults`` reply), at every fault or mode
  change.

Inside each file: metadata ``gripd`` (version, code revision, rig, run start, part) and
the attachments ``config.json`` (the resolved configuration) and ``gains.json`` (what
`gripd gains` prints).  `gripd simulate` adds the metadata ``summary``.  Files are
written by foxglove-sdk's MCAP writer (Rust: the Python cost is one call per message) and
read with the ``mcap`` library.

:class:`Recorder` is `gripd run`'s recording: it splits files by size, control time or
grasp cycle, deletes the oldest beyond a retention limit, and stops before the disk fills.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import io
import json
import os
import queue
import re
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from gripd.config import RecordingConfig
from gripd.errors import OutputError, RecordingError
from gripd.ring import TICK_DTYPE, TICK_FIELDS

TICKS_TOPIC = "/gripd/ticks"
EVENTS_TOPIC = "/gripd/events"
LOG_TOPIC = "/gripd/log"
STATE_TOPIC = "/gripd/state"
FAULTS_TOPIC = "/gripd/faults"
#: recordings before gripd 0.2 carried the config on this channel (read, never written)
CONFIG_TOPIC = "/gripd/config"
CONFIG_ATTACHMENT = "config.json"
GAINS_ATTACHMENT = "gains.json"
TICK_SCHEMA_NAME = "gripd/msg/Tick"
#: how often `gripd run` puts the state on /gripd/state (Hz)
STATE_RATE_HZ = 10.0

_CDR_LE = b"\x00\x01\x00\x00"
_CHUNK_BYTES = 64 * 1024
_ROS2_TYPES = {"q": "int64", "d": "float64", "I": "uint32", "H": "uint16", "B": "uint8"}

TICK_SCHEMA = "\n".join(
    f"{_ROS2_TYPES[code]} {name}  # {doc}" for name, code, doc in TICK_FIELDS
).encode()

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
EVENT_SCHEMA: dict[str, Any] = {
    "title": "gripd.Event",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "description": "the control thread's event count"},
        "t_s": {**_NUM, "description": "control time (s)"},
        "kind": {"type": "string", "description": "mode, step, command, info, fault, ..."},
        "name": {"type": "string"},
        "detail": {"type": "string"},
        "data": {
            "type": "object",
            "description": "a fault registry change: the record; a command: its args and "
            "in_tick; a late reading: age_ticks and arm_rad",
        },
    },
    "required": ["t_s", "kind", "name", "detail"],
}
#: Foxglove's well-known Log message in its JSON form (the schema name is what the Log
#: panel looks for)
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
            "required": ["sec", "nsec"],
        },
        "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
STATE_SCHEMA: dict[str, Any] = {
    "title": "gripd.State",
    "type": "object",
    "properties": {
        "rig": {"type": "string"},
        "tick": {"type": ["integer", "null"]},
        "t_s": _NUM_OR_NULL,
        "mode": {"type": "string"},
        "step": {"type": "string"},
        "outcome": {"type": ["string", "null"]},
        "faults": {"type": "array", "items": {"type": "string"}},
        "warnings": {"type": "array", "items": {"type": "string"}},
        "arm": {
            "type": "object",
            "properties": {
                **{k: _NUM_OR_NULL for k in ("position_rad", "reference_rad", "voltage_v")},
                "homed": {"type": "boolean"},
            },
        },
        "finger": {
            "type": "object",
            "properties": {
                **{k: _NUM_OR_NULL for k in ("torque_nm", "reference_nm", "voltage_v")},
                "contact": {"type": "boolean"},
            },
        },
        "loop": {
            "type": "object",
            "properties": {
                "period_s": _NUM,
                "wake_p99_s": _NUM,
                "compute_p99_s": _NUM,
                "overruns": {"type": "integer"},
                "rows_lost": {"type": "integer"},
                "events_lost": {"type": "integer"},
            },
        },
    },
    "required": ["rig", "mode", "step", "faults"],
}
FAULTS_SCHEMA: dict[str, Any] = {
    "title": "gripd.Faults",
    "type": "object",
    "properties": {
        "active": {"type": "array", "items": {"type": "string"}},
        "faults": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "code": {"type": "string"},
                    "message": {"type": "string"},
                    "count": {"type": "integer"},
                    "first_s": _NUM,
                    "last_s": _NUM,
                    "active": {"type": "boolean"},
                    "blackbox": {
                        "type": ["string", "null"],
                        "description": "the black-box file of its last raise",
                    },
                },
            },
        },
        "history": {"type": "array", "items": {"type": "object"}},
    },
    "required": ["active", "faults"],
}
#: topic -> (message encoding, schema name, schema encoding, schema bytes)
CHANNELS: dict[str, tuple[str, str, str, bytes]] = {
    TICKS_TOPIC: ("cdr", TICK_SCHEMA_NAME, "ros2msg", TICK_SCHEMA),
    EVENTS_TOPIC: ("json", "gripd.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode()),
    LOG_TOPIC: ("json", "foxglove.Log", "jsonschema", json.dumps(LOG_SCHEMA).encode()),
    STATE_TOPIC: ("json", "gripd.State", "jsonschema", json.dumps(STATE_SCHEMA).encode()),
    FAULTS_TOPIC: ("json", "gripd.Faults", "jsonschema", json.dumps(FAULTS_SCHEMA).encode()),
}

#: what the mcap reader raises on a damaged file besides McapError: a short read
#: (struct.error, EOFError), a corrupt LZ4 chunk (RuntimeError), a garbage length
#: (OverflowError), bad JSON or UTF-8 (ValueError)
#: what foxglove-sdk's writer raises when the file cannot be written: a FoxgloveError
#: is a RuntimeError ("MCAP error: I/O error from writing"), an OSError only on open
_WRITE_ERRORS = (OSError, RuntimeError)
_PARSE_ERRORS = (
    McapError,
    ValueError,
    KeyError,
    IndexError,
    OSError,
    EOFError,
    RuntimeError,
    OverflowError,
    struct.error,
)


# ---------------------------------------------------------------------- writing


@functools.cache
def code_revision() -> dict[str, str]:
    """gripd's version, and the git revision when it runs from a checkout."""
    try:
        version = importlib_metadata.version("gripd")
    except importlib_metadata.PackageNotFoundError:
        version = "unknown"
    out = {"version": version}
    try:
        r = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=40"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return out
    if r.returncode == 0 and r.stdout.strip():
        out["git_revision"] = r.stdout.strip()
    return out


def revision() -> str:
    """:func:`code_revision` in one string: the git revision, else the version."""
    rev = code_revision()
    return rev.get("git_revision") or rev["version"]


class Feed:
    """gripd's channels on one ``foxglove.Context``: log once, every sink of it gets it.

    The sinks are MCAP files (:class:`McapFile`) and the live WebSocket server.  Times
    are the daemon's clock: ``start_ns`` (Unix ns at tick 0) + control time.
    """

    def __init__(self, context: Any, *, start_ns: int, period_s: float) -> None:
        import foxglove

        self.context = context
        self.start_ns = start_ns
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        chans = {}
        for topic, (encoding, name, schema_encoding, data) in CHANNELS.items():
            schema = foxglove.Schema(name=name, encoding=schema_encoding, data=data)
            chans[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding=encoding, context=context
            )
        self._channels = list(chans.values())
        # the base channels: one Rust call per message, no Python wrapper in between
        self._ticks = chans[TICKS_TOPIC].base
        self._events = chans[EVENTS_TOPIC].base
        self._log = chans[LOG_TOPIC].base
        self._state = chans[STATE_TOPIC].base
        self._faults = chans[FAULTS_TOPIC].base
        self.rows = 0
        self.events = 0

    def stamp(self, t_s: float) -> int:
        return self.start_ns + round(t_s * 1e9)

    def add_rows(self, rows: np.ndarray) -> None:
        """One /gripd/ticks message per row (a TICK_DTYPE array)."""
        n = len(rows)
        if not n:
            return
        raw = rows.tobytes()
        size = TICK_DTYPE.itemsize
        log = self._ticks.log
        start, pns, head = self.start_ns, self.period_ns, _CDR_LE
        for i, k in enumerate(rows["tick"].tolist()):
            log(head + raw[i * size : (i + 1) * size], start + k * pns)
        self.rows += n

    def add_event(self, t_s: float, kind: str, name: str, detail: str = "") -> None:
        self.add_event_record({"t_s": t_s, "kind": kind, "name": name, "detail": detail})

    def add_event_record(self, ev: Mapping[str, Any]) -> None:
        """One event as the supervisor emits it (seq, t_s, kind, name, detail, data)."""
        t_s = float(ev["t_s"])
        stamp = self.stamp(t_s)
        keep = {k: ev[k] for k in ("seq", "t_s", "kind", "name", "detail", "data") if k in ev}
        keep.setdefault("detail", "")
        self._events.log(json.dumps(keep, default=str).encode(), stamp)
        kind, name, detail = str(ev.get("kind")), str(ev.get("name")), str(ev.get("detail", ""))
        level = (
            LOG_ERROR
            if kind == "fault" or (kind == "mode" and name == "fault")
            else LOG_WARNING
            if kind == "warning" or name.startswith("recording_")
            else LOG_INFO
        )
        sec, nsec = divmod(stamp, 1_000_000_000)
        line = {
            "timestamp": {"sec": sec, "nsec": nsec},
            "level": level,
            "message": f"{name}: {detail}" if detail else name,
            "name": kind,
            "file": "",
            "line": 0,
        }
        self._log.log(json.dumps(line).encode(), stamp)
        self.events += 1

    def add_state(self, t_s: float, state: dict[str, Any]) -> None:
        self._state.log(json.dumps(state).encode(), self.stamp(t_s))

    def add_faults(self, t_s: float, faults: dict[str, Any]) -> None:
        self._faults.log(json.dumps(faults).encode(), self.stamp(t_s))

    def has_sinks(self) -> bool:
        return bool(self._ticks.has_sinks())

    def close(self) -> None:
        for ch in self._channels:
            ch.close()


def file_metadata(
    *, rig: str, start_ns: int, period_s: float, part: int | None = None
) -> dict[str, Any]:
    """The ``gripd`` metadata record of a file."""
    md: dict[str, Any] = {
        **code_revision(),
        "rig": rig,
        "run_start_unix_ns": start_ns,
        "period_s": period_s,
    }
    if part is not None:
        md["part"] = part
    return md


class McapFile:
    """One MCAP file as a sink of a :class:`Feed`'s context.

    ``close`` finishes it (summary, indexes) at once; ``sync`` makes it durable, and
    `gripd run`'s recorder calls it from a background thread.  With ``into`` (a
    seekable binary stream) the file is written there instead, ``path`` only naming it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        context: Any,
        *,
        metadata: dict[str, dict[str, Any]],
        attachments: dict[str, bytes],
        log_time_ns: int,
        into: BinaryIO | None = None,
    ) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.path = Path(path)
        # small LZ4 chunks: a writer killed outright loses at most one chunk (~1 s of
        # ticks); no compression threads, the I/O process keeps to its own CPU time
        options = MCAPWriteOptions(
            compression=MCAPCompression.Lz4, chunk_size=_CHUNK_BYTES, compression_threads=0
        )
        try:
            if into is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._w: Any = foxglove.open_mcap(
                self.path if into is None else into,
                allow_overwrite=True,
                context=context,
                writer_options=options,
            )
        except OSError as exc:
            raise OutputError(
                f"cannot write recording {self.path}: {exc.strerror or exc}"
            ) from None
        self._closed = False
        try:
            for name, md in metadata.items():
                self.add_metadata(name, md)
            for name, data in attachments.items():
                self._w.attach(
                    log_time=log_time_ns,
                    create_time=log_time_ns,
                    name=name,
                    media_type="application/json",
                    data=data,
                )
        except _WRITE_ERRORS as exc:
            with contextlib.suppress(OutputError):
                self.close()
            raise OutputError(f"cannot write recording {self.path}: {exc}") from None

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values are stored as JSON text (read back as values)."""
        self._w.write_metadata(name, {k: json.dumps(v) for k, v in data.items()})

    def size_bytes(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def close(self) -> None:
        """Finish the file (idempotent); raises OutputError when it cannot be finished."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.close()
        except _WRITE_ERRORS as exc:
            raise OutputError(f"cannot finish recording {self.path}: {exc}") from None

    def sync(self) -> None:
        sync_file(self.path)


def sync_file(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # deleted meanwhile (retention): nothing to make durable
    try:
        os.fsync(fd)
    except OSError as exc:
        raise OutputError(f"cannot sync recording {path}: {exc}") from None
    finally:
        os.close(fd)


class RecordingWriter:
    """One MCAP file of ticks and events with its own channels (`gripd simulate`,
    `gripctl record`, the black box, tests); ``close`` finishes and syncs it
    (idempotent).  With ``into``, written to that stream (see :class:`McapFile`)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        start_ns: int,
        period_s: float,
        config: dict[str, Any] | None = None,
        gains: dict[str, Any] | None = None,
        into: BinaryIO | None = None,
    ) -> None:
        import foxglove

        self.path = Path(path)
        self._into = into
        self._context = foxglove.Context()
        self.feed = Feed(self._context, start_ns=start_ns, period_s=period_s)
        rig = str((config or {}).get("rig", {}).get("name", ""))
        self._file = McapFile(
            self.path,
            self._context,
            metadata={"gripd": file_metadata(rig=rig, start_ns=start_ns, period_s=period_s)},
            attachments=attachments(config, gains),
            log_time_ns=start_ns,
            into=into,
        )
        self.start_ns = start_ns
        self._closed = False

    @property
    def rows_written(self) -> int:
        return self.feed.rows

    @property
    def events_written(self) -> int:
        return self.feed.events

    def add_rows(self, rows: np.ndarray) -> None:
        """Append tick rows (a TICK_DTYPE array)."""
        self.feed.add_rows(rows)

    def add_event(self, t_s: float, kind: str, name: str, detail: str = "") -> None:
        self.feed.add_event(t_s, kind, name, detail)

    def add_event_record(self, ev: Mapping[str, Any]) -> None:
        """One event as the supervisor emits it (seq, t_s, kind, name, detail, data)."""
        self.feed.add_event_record(ev)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._file.add_metadata(name, data)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._file.close()
            if self._into is None:
                self._file.sync()
        finally:
            self.feed.close()


def attachments(config: dict[str, Any] | None, gains: dict[str, Any] | None) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    if config is not None:
        out[CONFIG_ATTACHMENT] = json.dumps(config, indent=1).encode()
    if gains is not None:
        out[GAINS_ATTACHMENT] = json.dumps(gains, indent=1).encode()
    return out


# ---------------------------------------------------------------------- gripd run's recorder


@dataclass(frozen=True)
class _HeldEvent:
    tick: int
    ev: dict[str, Any]


#: sequence steps that end a grasp cycle
_CYCLE_END = ("done", "fault", "cancelled")
_DISK_CHECK_S = 1.0
_MB = 1_000_000


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on ``path``'s file system."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


class Recorder:
    """`gripd run`'s recording and the live view's feed, in the I/O process.

    Everything goes to the :class:`Feed` (the live view sees it whether or not a file
    is open); files are sinks on the feed's context, opened and finished here between
    two messages, so each file is complete and every tick is in exactly one file.

    Events are put in tick order: an event of tick k goes right before row k (the
    control thread sends it before the row), so a file that starts at row k holds the
    events of its ticks.  Splits (docs/recording.md): by size (checked after each batch),
    by control time, and per grasp cycle; a new file starts before the first row of a
    later tick, never inside one.  Finished files are synced, and the oldest deleted
    beyond the retention limit, on a background thread.  With less free space than
    ``min_free_mb`` the recording stops (the open file finished) and ``warnings`` gets a
    ``recording_stopped_low_disk`` entry (an ``info`` event); the feed goes on.
    """

    def __init__(
        self,
        feed: Feed,
        *,
        base: Path | None,
        policy: RecordingConfig,
        rig: str,
        attachments: dict[str, bytes],
        free: Callable[[Path], int] = free_bytes,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.feed = feed
        self.policy = policy
        self._base = base
        self._rig = rig
        self._attachments = attachments
        self._free = free
        self._clock = clock
        per_tick = feed.period_s
        self._split_ticks = (
            max(1, round(policy.split_s / per_tick)) if policy.split_s is not None else None
        )
        self._split_bytes = round(policy.split_mb * _MB) if policy.split_mb is not None else None
        self._held: collections.deque[_HeldEvent] = collections.deque()
        self._last_tick = -1
        self._file: McapFile | None = None
        self._file_rows = 0
        self._file_end_tick: int | None = None
        self._cut_after: int | None = None
        self._rotate_next = False
        self._part = 0
        self._next_disk_check = 0.0
        #: finished files, in order
        self.files: list[Path] = []
        #: (code, message) of what the worker should announce as warning events
        self._warnings: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        self.stopped = base is None
        self._jobs: queue.SimpleQueue[Path | None] = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        if base is not None:
            self._prepare()

    # --------------------------------------------------------------- feed side

    def add_rows(self, rows: np.ndarray) -> None:
        n = len(rows)
        if not n:
            return
        ticks = rows["tick"]
        i = 0
        while i < n:
            tick = int(ticks[i])
            self._before_row(tick)  # a split due before this tick's row: before its events
            while self._held and self._held[0].tick <= tick:
                self._place(self._held.popleft())
            # the rows up to the next boundary: a held event's tick, the file's end
            limit = self._held[0].tick if self._held else None
            if self._file_end_tick is not None and (limit is None or self._file_end_tick < limit):
                limit = self._file_end_tick
            if self._cut_after is not None and (limit is None or self._cut_after + 1 < limit):
                limit = self._cut_after + 1
            j = n if limit is None else max(i + 1, int(np.searchsorted(ticks, limit)))
            self.feed.add_rows(rows[i:j])
            self._file_rows += j - i
            self._last_tick = int(ticks[j - 1])
            i = j
        self._after_batch()

    def add_event(self, ev: dict[str, Any]) -> None:
        tick = round(float(ev["t_s"]) / self.feed.period_s)
        if tick <= self._last_tick and not self._held:
            self._place(_HeldEvent(tick, ev))
        else:
            self._held.append(_HeldEvent(tick, ev))

    def add_state(self, t_s: float, state: dict[str, Any]) -> None:
        self.feed.add_state(t_s, state)

    def warnings(self) -> list[tuple[str, str]]:
        """(code, message) of what stopped or failed since the last call."""
        out = []
        while True:
            try:
                out.append(self._warnings.get_nowait())
            except queue.Empty:
                return out

    def add_faults(self, t_s: float, faults: dict[str, Any]) -> None:
        self.feed.add_faults(t_s, faults)

    def close(self) -> None:
        """Place the held events, finish the open file, wait for the syncs."""
        while self._held:
            self._place(self._held.popleft())
        self._finish()
        if self._worker is not None:
            self._jobs.put(None)
            self._worker.join()
            self._worker = None

    # --------------------------------------------------------------- splits

    def _place(self, held: _HeldEvent) -> None:
        ev = held.ev
        kind, name = ev.get("kind"), ev.get("name")
        cycle = self.policy.split_per_cycle and kind == "step"
        if cycle and name == "move_to_object":
            self._cut_after = None
            if self._file_rows:
                self._rotate()
        self.feed.add_event_record(ev)
        if cycle and name in _CYCLE_END:
            self._cut_after = held.tick

    def _before_row(self, tick: int) -> None:
        if self.stopped:
            return
        rotate = self._rotate_next
        if self._cut_after is not None and tick > self._cut_after:
            self._cut_after = None
            rotate = True
        if self._file_end_tick is not None and tick >= self._file_end_tick:
            rotate = True
        if rotate and self._file_rows:
            self._rotate()
        self._rotate_next = False
        if self._file is None:
            self._open()
        if self._file is not None and self._file_end_tick is None and self._split_ticks:
            self._file_end_tick = tick + self._split_ticks

    def _after_batch(self) -> None:
        f = self._file
        if f is None:
            return
        if self._split_bytes is not None and f.size_bytes() >= self._split_bytes:
            self._rotate_next = True
        now = self._clock()
        if now >= self._next_disk_check:
            self._next_disk_check = now + _DISK_CHECK_S
            self._check_disk()

    # --------------------------------------------------------------- files

    def _name(self, part: int) -> Path:
        assert self._base is not None
        if not self.policy.splits:
            return self._base.with_suffix(".mcap")
        return self._base.with_name(f"{self._base.name}-{part:04d}.mcap")

    def _own_names(self) -> re.Pattern[str]:
        """The names of this recording's files: ``BASE.mcap`` or ``BASE-NNNN.mcap``."""
        assert self._base is not None
        return re.compile(re.escape(self._base.name) + r"(-\d{4,})?\.mcap")

    def _prepare(self) -> None:
        """An earlier recording under the same name (its parts would read as ours): remove it."""
        assert self._base is not None
        pattern = self._own_names()
        folder = self._base.parent
        try:
            stale = [p for p in folder.iterdir() if pattern.fullmatch(p.name)]
        except OSError:
            return
        for p in stale:
            try:
                p.unlink()
            except OSError:
                pass

    def _open(self) -> None:
        assert self._base is not None
        if not self._check_disk():
            return
        path = self._name(self._part)
        md = file_metadata(
            rig=self._rig,
            start_ns=self.feed.start_ns,
            period_s=self.feed.period_s,
            part=self._part if self.policy.splits else None,
        )
        try:
            self._file = McapFile(
                path,
                self.feed.context,
                metadata={"gripd": md},
                attachments=self._attachments,
                log_time_ns=self.feed.start_ns,
            )
        except OutputError as exc:
            self._stop("recording_failed", str(exc))
            return
        self._part += 1
        self._file_rows = 0
        self._file_end_tick = None

    def _finish(self) -> None:
        f, self._file = self._file, None
        self._file_end_tick = None
        if f is None:
            return
        try:
            f.close()
        except OutputError as exc:
            self._warnings.put(("recording_failed", str(exc)))
        self.files.append(f.path)
        self._background(f.path)

    def _rotate(self) -> None:
        self._finish()
        if not self.stopped:
            self._open()

    def _stop(self, code: str, message: str) -> None:
        self._finish()
        self.stopped = True
        self._warnings.put((code, message))

    def _check_disk(self) -> bool:
        assert self._base is not None
        limit = round(self.policy.min_free_mb * _MB)
        try:
            free = self._free(self._base.parent)
        except OSError:
            return True  # cannot tell: the writes themselves will say
        if free >= limit:
            return True
        self._stop(
            "recording_stopped_low_disk",
            f"{free / _MB:.0f} MB free on {self._base.parent}, below recording.min_free_mb "
            f"({self.policy.min_free_mb:g} MB): recording stopped, the loop goes on",
        )
        return False

    # --------------------------------------------------------------- background

    def _background(self, path: Path) -> None:
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="gripd-rec-sync", daemon=True)
            self._worker.start()
        self._jobs.put(path)

    def _work(self) -> None:
        while True:
            path = self._jobs.get()
            if path is None:
                return
            try:
                sync_file(path)
            except OutputError as exc:
                self._warnings.put(("recording_failed", str(exc)))
            self._retain()

    def _retain(self) -> None:
        """Delete the oldest files of this folder's recordings beyond the limits; the file
        being written counts, and is never deleted.

        This run's parts (the only files named like them: ``_prepare`` removed the
        others) go by their number, after every other file of the prefix (earlier runs,
        oldest modified first).  A part's mtime does not order it: the filesystem's coarse
        timestamps make parts written within one kernel tick equal, and the wall clock can
        step back.  Nor does the feed side's state, which changes while this runs: the
        part with the highest number is the one being written (or the last one)."""
        p = self.policy
        if self._base is None or (p.keep_files is None and p.keep_mb is None):
            return
        prefix = self._base.name.split("-", 1)[0]
        own = self._own_names()
        files: list[tuple[tuple[int, int, str], int, Path]] = []
        try:
            entries = list(self._base.parent.iterdir())
        except OSError:
            return
        for q in entries:
            if not (q.name.startswith(prefix) and q.suffix == ".mcap"):
                continue
            try:
                st = q.stat()
            except OSError:
                continue  # gone meanwhile
            m = own.fullmatch(q.name)
            if m is not None:
                key = (1, int(m.group(1)[1:]) if m.group(1) else 0, "")
            else:
                key = (0, st.st_mtime_ns, q.name)
            files.append((key, st.st_size, q))
        files.sort()
        newest = files[-1][2] if files and files[-1][0][0] == 1 else None
        total = sum(size for _, size, _ in files)
        count = len(files)
        for _, size, q in files:
            over = (p.keep_files is not None and count > p.keep_files) or (
                p.keep_mb is not None and total > p.keep_mb * _MB
            )
            if not over:
                break
            if q == newest:
                continue
            try:
                q.unlink()
            except OSError:
                continue
            count -= 1
            total -= size


# ---------------------------------------------------------------------- reading


@dataclass
class Recording:
    rows: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] | None = None
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    #: the file was cut short; ``rows`` are the ticks of its complete chunks
    truncated: bool = False
    problem: str = ""
    #: the files read, in order (one, or the parts of a folder)
    files: list[Path] = field(default_factory=list)


def _collect(records: Iterable[Any], p: Path, into: Recording, chunks: list[bytes]) -> None:
    size = TICK_DTYPE.itemsize
    for record in records:
        if isinstance(record, Attachment):
            into.attachments[record.name] = record.data
            continue
        if isinstance(record, Metadata):
            into.metadata[record.name] = {k: json.loads(v) for k, v in record.metadata.items()}
            continue
        channel, message = record
        if channel.topic == TICKS_TOPIC:
            if len(message.data) != size + 4:
                raise RecordingError(
                    f"{p}: tick message of {len(message.data)} bytes, "
                    f"expected {size + 4} (different gripd version?)"
                )
            chunks.append(message.data[4:])
        elif channel.topic == EVENTS_TOPIC:
            into.events.append(json.loads(message.data))
        elif channel.topic == CONFIG_TOPIC:
            into.config = json.loads(message.data)


def _indexed(data: bytes) -> Iterator[Any]:
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    for _schema, channel, message in reader.iter_messages():
        yield channel, message
    yield from reader.iter_attachments()
    yield from reader.iter_metadata()


def _stream(data: bytes) -> Iterator[Any]:
    """Records in file order, straight from the records (no summary section needed)."""
    channels: dict[int, Channel] = {}
    for record in StreamReader(io.BytesIO(data), validate_crcs=True).records:
        if isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message) and record.channel_id in channels:
            yield channels[record.channel_id], record
        elif isinstance(record, Attachment | Metadata):
            yield record


def _read_file(p: Path) -> Recording:
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc.strerror or exc}") from None
    rec = Recording(rows=np.zeros(0, dtype=TICK_DTYPE), files=[p])
    chunks: list[bytes] = []
    try:
        _collect(_indexed(data), p, rec, chunks)
    except RecordingError:
        raise
    except _PARSE_ERRORS as exc:
        why = str(exc) or type(exc).__name__
        # no usable summary: walk the records from the start and keep what is whole
        rec = Recording(rows=np.zeros(0, dtype=TICK_DTYPE), truncated=True, problem=why, files=[p])
        chunks = []
        try:
            _collect(_stream(data), p, rec, chunks)
        except RecordingError:
            raise
        except _PARSE_ERRORS:
            pass  # the damaged tail: everything before it has been collected
        if not chunks:
            raise RecordingError(
                f"{p}: not a readable gripd MCAP recording: truncated or corrupt ({why})"
            ) from None
    rec.rows = np.frombuffer(b"".join(chunks), dtype=TICK_DTYPE).copy()
    if CONFIG_ATTACHMENT in rec.attachments:
        rec.config = json.loads(rec.attachments[CONFIG_ATTACHMENT])
    return rec


def _run_of(rec: Recording) -> tuple[Any, ...]:
    md = rec.metadata.get("gripd", {})
    return (md.get("rig"), md.get("run_start_unix_ns"))


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Load a gripd MCAP file, or the files of one recording in a folder.

    A file cut short (the writer was killed before it could finish it) has no
    summary section: its complete chunks are still read, in order, and the
    result says ``truncated``; if not even one tick can be recovered it is a
    RecordingError.  Chunk CRCs are checked, so a corrupted file is an error.

    A folder: every ``*.mcap`` in it, which must be the parts of one run (a split
    recording), joined in tick order; each tick may appear only once.
    """
    p = Path(path)
    if not p.is_dir():
        return _read_file(p)
    try:
        names = sorted(q for q in p.iterdir() if q.suffix == ".mcap" and q.is_file())
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc.strerror or exc}") from None
    if not names:
        raise RecordingError(f"{p}: no .mcap files in this folder")
    parts = [_read_file(q) for q in names]
    runs = {_run_of(r) for r in parts}
    if len(runs) > 1 or ((None, None) in runs and len(parts) > 1):
        listing = ", ".join(q.name for q in names[:6]) + (" ..." if len(names) > 6 else "")
        raise RecordingError(
            f"{p}: holds the files of {len(runs)} runs ({listing}), not one split "
            "recording: name the file(s) of one run"
        )
    parts.sort(key=lambda r: (r.metadata.get("gripd", {}).get("part", 0), _first_tick(r)))
    out = Recording(rows=np.zeros(0, dtype=TICK_DTYPE))
    for r in parts:
        out.events.extend(r.events)
        out.config = out.config or r.config
        for name, md in r.metadata.items():
            out.metadata.setdefault(name, md)
        for name, data in r.attachments.items():
            out.attachments.setdefault(name, data)
        out.truncated = out.truncated or r.truncated
        out.problem = out.problem or r.problem
        out.files.extend(r.files)
    out.rows = np.concatenate([r.rows for r in parts])
    if len(out.rows) > 1 and not bool(np.all(np.diff(out.rows["tick"]) > 0)):
        raise RecordingError(f"{p}: the files' ticks overlap or are out of order")
    out.events.sort(key=lambda e: float(e.get("t_s", 0.0)))
    return out


def _first_tick(rec: Recording) -> int:
    return int(rec.rows["tick"][0]) if len(rec.rows) else -1


def export_csv(rec: Recording, out: str | os.PathLike[str]) -> int:
    """Write the tick rows as CSV with a header line; returns the row count."""
    names: Iterable[str] = rec.rows.dtype.names or ()
    try:
        with open(out, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(names) + "\n")
            cols = [rec.rows[n].tolist() for n in names]
            for row in zip(*cols, strict=True):
                fh.write(",".join(repr(v) for v in row) + "\n")
    except OSError as exc:
        raise OutputError(f"cannot write {out}: {exc.strerror or exc}") from None
    return len(rec.rows)
