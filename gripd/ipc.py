"""Between the control process and the I/O process: rings in one shared-memory segment.

The control process runs only the control thread.  Recording, the terminal
status line and the Zenoh API live in a separate *I/O process* so that no
other Python thread competes for the control process's GIL.  They talk
through four single-producer/single-consumer rings in one segment:

    ticks    control -> I/O   one row per tick (gripd.ring.TickRing)
    events   control -> I/O   JSON records: mode changes, steps, faults, commands
    commands I/O -> control   JSON requests {"id", "verb", "args"}
    replies  control -> I/O   JSON replies {"id", "reply"}

The control thread never blocks on them: a full ring refuses the record and
the refusal is counted.  After writing an event or a reply it pokes a pipe
so the I/O process can sleep in ``select`` instead of polling.

With ``loop.io: thread`` the same rings live in ordinary memory and the
I/O worker runs as a thread of the control process (used by the benchmark
to show why the process split is needed).
"""

from __future__ import annotations

import collections
import contextlib
import json
import mmap
import os
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from gripd.commands import Reply, Request
from gripd.ring import TickRing, ring_bytes, word

_MSG_HEADER = struct.Struct("<QQQQ")  # written, read, slots, slot_size
_MSG_HEADER_SIZE = 64
_LEN = struct.Struct("<I")


class MessageRing:
    """SPSC ring of variable-length byte records in fixed-size slots.

    The two counters (records written, records read) are aligned machine words,
    each written by one side only (see :func:`gripd.ring.word`).
    """

    def __init__(
        self, buf: memoryview, slots: int = 0, slot_size: int = 0, *, init: bool = True
    ) -> None:
        self.buf = buf
        if init:
            _MSG_HEADER.pack_into(buf, 0, 0, 0, slots, slot_size)
        _, _, self.slots, self.slot_size = _MSG_HEADER.unpack_from(buf, 0)
        self._w = word(buf, 0)
        self._r = word(buf, 8)
        self.dropped = 0

    @staticmethod
    def nbytes(slots: int, slot_size: int) -> int:
        return _MSG_HEADER_SIZE + slots * slot_size

    def push(self, data: bytes) -> bool:
        """Append a record (producer side); False when full or too large."""
        w = self._w.value
        if w - self._r.value >= self.slots or len(data) + _LEN.size > self.slot_size:
            self.dropped += 1
            return False
        off = _MSG_HEADER_SIZE + (w % self.slots) * self.slot_size
        _LEN.pack_into(self.buf, off, len(data))
        self.buf[off + _LEN.size : off + _LEN.size + len(data)] = data
        self._w.value = w + 1
        return True

    def pending(self) -> bool:
        return self._w.value != self._r.value

    def pop(self) -> bytes | None:
        """The oldest record (consumer side), or None."""
        r = self._r.value
        if self._w.value == r:
            return None
        off = _MSG_HEADER_SIZE + (r % self.slots) * self.slot_size
        (n,) = _LEN.unpack_from(self.buf, off)
        data = bytes(self.buf[off + _LEN.size : off + _LEN.size + n])
        self._r.value = r + 1
        return data

    def release(self) -> None:
        del self._w, self._r
        self.buf.release()


@dataclass(frozen=True)
class Layout:
    ticks: int = 8192
    events: int = 256
    event_size: int = 1024
    commands: int = 64
    command_size: int = 4096
    replies: int = 64
    reply_size: int = 8192

    def offsets(self) -> tuple[int, int, int, int, int]:
        a = 0
        b = a + ring_bytes(self.ticks)
        c = b + MessageRing.nbytes(self.events, self.event_size)
        d = c + MessageRing.nbytes(self.commands, self.command_size)
        e = d + MessageRing.nbytes(self.replies, self.reply_size)
        return a, b, c, d, e

    @property
    def size(self) -> int:
        return self.offsets()[-1] + MessageRing.nbytes(self.replies, self.reply_size)


class Channels:
    """The four rings over one buffer (shared memory or a bytearray)."""

    def __init__(self, buf: memoryview, layout: Layout, *, init: bool) -> None:
        a, b, c, d, e = layout.offsets()
        self.layout = layout
        if init:
            # every page in memory now (a new buffer is zeros anyway): the control
            # process's mlockall locks only pages in memory and those touched later
            # (MCL_ONFAULT), and the tick ring's would each fault on first write in the
            # loop (~12 a second, until the ring has gone round once)
            for i in range(0, len(buf), mmap.PAGESIZE):
                buf[i] = 0
        self.ticks = TickRing(buf[a:b], layout.ticks, init=init)
        self.events = MessageRing(buf[b:c], layout.events, layout.event_size, init=init)
        self.commands = MessageRing(buf[c:d], layout.commands, layout.command_size, init=init)
        self.replies = MessageRing(buf[d:e], layout.replies, layout.reply_size, init=init)


class SharedChannels:
    """Channels in an anonymous shared mapping (memfd): no name, nothing left behind.

    The creating process hands the descriptor ``fd`` to the I/O process (inherited
    at the same number, gripd.daemon); the memory goes away when the last process
    that maps it exits, SIGKILL included.
    """

    def __init__(self, layout: Layout, fd: int | None = None) -> None:
        self.owner = fd is None
        if fd is None:
            fd = os.memfd_create("gripd-ipc", os.MFD_CLOEXEC)
            os.ftruncate(fd, layout.size)
        self.fd = fd
        self._map = mmap.mmap(fd, layout.size)
        self._view = memoryview(self._map)
        self.channels = Channels(self._view, layout, init=self.owner)

    def close(self) -> None:
        # every view into the mapping must go before it can be closed
        ch = self.__dict__.pop("channels", None)
        if ch is not None:
            for ring in (ch.ticks, ch.events, ch.commands, ch.replies):
                ring.release()
        try:
            self._view.release()
            self._map.close()
        except BufferError:
            pass  # a view is still referenced; the OS frees the mapping at exit
        with contextlib.suppress(OSError):
            os.close(self.fd)


class Wakeup:
    """A pipe the control side pokes (non-blocking) after an event or a reply.

    Both ends are raw descriptors (select and os.read/write); the read end ``r`` is
    inherited by the I/O process at the same number.
    """

    def __init__(self) -> None:
        self.r, self.w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)

    def close(self) -> None:
        for fd in (self.r, self.w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def poke(self) -> None:
        try:
            os.write(self.w, b"!")
        except BlockingIOError:
            pass  # already poked and not yet drained: one wake-up is enough


def drain(fd: int) -> None:
    """Read a non-blocking wake-up pipe (:class:`Wakeup`'s read end) empty."""
    try:
        while os.read(fd, 4096):
            pass
    except BlockingIOError:
        pass


# ---------------------------------------------------------------------- control side


class ShmCommandQueue:
    """The control thread's view of the command ring (same interface as CommandQueue)."""

    def __init__(self, channels: Channels, poke: Callable[[], None]) -> None:
        self._cmds = channels.commands
        self._replies = channels.replies
        self._poke = poke
        self.rejected = 0
        self.has_pending = self._cmds.pending

    def put(self, req: Request) -> bool:  # the control side never puts
        raise NotImplementedError

    def poll(self) -> Request | None:
        raw = self._cmds.pop()
        if raw is None:
            return None
        try:
            msg = json.loads(raw)
            rid = int(msg["id"])
            verb = str(msg["verb"])
            args = msg.get("args") or {}
            if not isinstance(args, dict):
                raise TypeError("args must be an object")
        except (ValueError, KeyError, TypeError):
            self.rejected += 1
            return None

        def reply(rep: Reply) -> None:
            self._reply(rid, rep)

        return Request(verb, args, reply=reply)

    def _reply(self, rid: int, reply: Reply) -> None:
        data = json.dumps({"id": rid, "reply": reply}, default=str).encode()
        if not self._replies.push(data):
            self._replies.push(
                json.dumps(
                    {
                        "id": rid,
                        "reply": {
                            "ok": False,
                            "error": {
                                "code": "reply_too_large",
                                "message": "the reply did not fit the reply ring",
                            },
                        },
                    }
                ).encode()
            )
        self._poke()


class EventWriter:
    """The supervisor's ``on_event``: each event, as JSON, into the event ring.

    A full ring never drops an event: it waits, in order, in a backlog (up to
    ``backlog`` events) that ``retry`` (a loop hook) and the next events push on.
    Only a backlog overflow loses events, counted in ``lost``; the I/O side sees the
    gap in the events' ``seq``.
    """

    def __init__(self, channels: Channels, poke: Callable[[], None], backlog: int = 4096) -> None:
        self._ring = channels.events
        self._poke = poke
        self._max = backlog
        self._waiting: collections.deque[bytes] = collections.deque()
        #: events that did not fit the ring nor the backlog
        self.lost = 0

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def __call__(self, ev: Mapping[str, Any]) -> None:
        data = json.dumps(ev, default=str).encode()
        if len(data) + _LEN.size > self._ring.slot_size:
            data = self._cut(ev)
        if self._waiting:
            self.retry()
        if self._waiting or not self._ring.push(data):
            if len(self._waiting) >= self._max:
                self.lost += 1
            else:
                self._waiting.append(data)
        self._poke()

    def _cut(self, ev: Mapping[str, Any]) -> bytes:
        """An event too large for a slot: its texts cut short (the rest is kept)."""
        short = dict(ev)
        short["detail"] = str(ev.get("detail", ""))[:120] + "..."
        if isinstance(ev.get("data"), Mapping):
            data = dict(ev["data"])
            data["message"] = str(data.get("message", ""))[:120] + "..."
            short["data"] = data
        out = json.dumps(short, default=str).encode()
        if len(out) + _LEN.size > self._ring.slot_size:
            out = json.dumps({k: ev[k] for k in ("seq", "t_s", "kind", "name")}).encode()
        return out

    def retry(self) -> None:
        """Push what waits, oldest first, as far as the ring takes it."""
        waiting = self._waiting
        ring = self._ring
        while waiting and ring.push(waiting[0]):
            waiting.popleft()
