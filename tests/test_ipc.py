"""The rings between the control and the I/O process."""

from __future__ import annotations

import json
import subprocess
import sys

from gripd.ipc import Channels, Layout, MessageRing, SharedChannels
from gripd.ring import FIELD_NAMES, TickRing


def _row(k: int) -> tuple[float | int, ...]:
    return (k, k * 0.002, *[float(k)] * 10, k % 7, k % 5, 2, 1)


def test_tick_ring_round_trip_and_wrap() -> None:
    ring = TickRing.in_memory(16)
    since = 0
    seen: list[int] = []
    for k in range(40):
        ring.push(*_row(k))
        if k % 5 == 4:
            rows, since, lost = ring.read_since(since)
            assert lost == 0
            seen += rows["tick"].tolist()
    assert seen == list(range(40))
    assert len(FIELD_NAMES) == len(_row(0))


def test_a_reader_that_falls_behind_counts_what_it_lost() -> None:
    ring = TickRing.in_memory(16)
    for k in range(50):
        ring.push(*_row(k))
    rows, since, lost = ring.read_since(0)
    assert lost == 34 and rows["tick"].tolist() == list(range(34, 50)) and since == 50


def test_the_read_position_never_steps_back() -> None:
    """A count read lower than before (a torn or stale word) must not replay rows."""
    ring = TickRing.in_memory(64)
    for k in range(10):
        ring.push(*_row(k))
    rows, since, _ = ring.read_since(0)
    assert since == 10
    ring._count.value = 5  # what a half-written counter could look like to the reader
    rows, since2, _ = ring.read_since(since)
    assert len(rows) == 0 and since2 == 10
    ring._count.value = 10
    ring.push(*_row(10))
    ring.push(*_row(11))
    rows, since3, _ = ring.read_since(since2)
    assert rows["tick"].tolist() == [10, 11] and since3 == 12


def test_message_ring_fifo_full_and_too_large() -> None:
    layout = Layout(events=4, event_size=64)
    ch = Channels(memoryview(bytearray(layout.size)), layout, init=True)
    ring: MessageRing = ch.events
    assert ring.pop() is None
    for i in range(4):
        assert ring.push(f"m{i}".encode())
    assert not ring.push(b"one too many")
    assert not ring.push(b"x" * 100)  # larger than a slot
    assert ring.dropped == 2
    assert [ring.pop() for _ in range(5)] == [b"m0", b"m1", b"m2", b"m3", None]


#: a fresh interpreter, as gripd's I/O process is: the mapping's descriptor inherited
_CHILD = """
import json, sys
from gripd.ipc import Layout, SharedChannels
shared = SharedChannels(Layout(ticks=64), int(sys.argv[1]))
ch = shared.channels
rows, _, _ = ch.ticks.read_since(0)
cmd = json.loads(ch.commands.pop() or b"null")
ch.replies.push(json.dumps({"ticks": rows["tick"].tolist(), "cmd": cmd}).encode())
"""


def test_shared_channels_cross_a_process_that_inherits_the_descriptor() -> None:
    layout = Layout(ticks=64)
    shared = SharedChannels(layout)
    ch = shared.channels
    for k in range(5):
        ch.ticks.push(*_row(k))
    ch.commands.push(json.dumps({"id": 1, "verb": "status"}).encode())
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(shared.fd)],
        pass_fds=(shared.fd,),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    got = json.loads(ch.replies.pop() or b"{}")
    assert got == {"ticks": [0, 1, 2, 3, 4], "cmd": {"id": 1, "verb": "status"}}
    shared.close()
