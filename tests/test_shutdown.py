"""What shortens the path from SIGTERM to the exit, checked on real processes.

The exit's duration itself is a benchmark (tests/bench/shutdown.py); this checks that
the step does what it is for, whatever the host's speed.
"""

from __future__ import annotations

import ctypes
import errno
import json
import mmap
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from gripd.daemon import _renice
from gripd.loop import RealtimeReport, _lock_memory
from gripd.recording import read_recording
from tests.api_helpers import PASSWORDS, REPO, gripd_api, write_secrets
from tests.daemon_helpers import nices

#: a niced process with a second thread (the I/O process's are niced the same way)
_NICED = """
import os, sys, threading
os.nice(10)
threading.Thread(target=sys.stdin.read, daemon=True).start()
print("ready", flush=True)
sys.stdin.read()
"""


@pytest.mark.skipif(
    os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_NICE)[0] < 20 - os.nice(0),
    reason="lowering a nice needs CAP_SYS_NICE or RLIMIT_NICE (gripd.service: LimitNICE=20)",
)
def test_the_io_process_is_reniced_on_every_thread() -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", _NICED], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        before = nices(child.pid)
        assert len(before) >= 2 and set(before) == {os.nice(0) + 10}
        _renice(child.pid, os.nice(0))
        assert set(nices(child.pid)) == {os.nice(0)}
    finally:
        child.kill()
        child.wait(10)


#: a process that maps, before the real-time set-up, a reserve it never touches (as
#: OpenBLAS maps its buffers) and an arena-sized mapping it has not touched yet, each
#: between PROT_NONE guard pages (so the kernel cannot merge them with a neighbour),
#: and gripd's rings; then touches one page of the reserve
_LOCKED = """
import ctypes, json, mmap, sys
from gripd.config import LoopConfig
from gripd.ipc import Layout, SharedChannels
from gripd.loop import realtime_setup
MB, PAGE = 1 << 20, mmap.PAGESIZE
block = mmap.mmap(-1, PAGE + 64 * MB + PAGE + MB + PAGE, flags=mmap.MAP_PRIVATE)
base = ctypes.addressof(ctypes.c_char.from_buffer(block))
libc = ctypes.CDLL(None, use_errno=True)
libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
for guard in (0, PAGE + 64 * MB, PAGE + 64 * MB + PAGE + MB):
    assert libc.mprotect(base + guard, PAGE, 0) == 0  # PROT_NONE
shared = SharedChannels(Layout())
ring = ctypes.addressof(ctypes.c_char.from_buffer(shared._map))
report = realtime_setup(LoopConfig(priority=0, mlock=True)).as_dict()
block[PAGE] = 1
print(json.dumps({"report": report, "reserve": base + PAGE, "heap": base + PAGE + 64 * MB + PAGE,
                  "ring": ring, "ring_bytes": len(shared._map)}), flush=True)
sys.stdin.read()
"""


#: a transparent huge page (x86-64, arm64 with 4 kB pages)
_HUGE_PAGE_KB = 2048


def _mapping(pid: int, addr: int) -> dict[str, int]:
    """Size, Rss and Locked (kB) of the mapping of process ``pid`` that holds ``addr``."""
    found: dict[str, int] | None = None
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        head = line.split()[0]
        if "-" in head and not head.endswith(":"):
            start, end = (int(x, 16) for x in head.split("-"))
            found = {"size": (end - start) // 1024} if start <= addr < end else None
        elif found is not None and head in ("Rss:", "Locked:"):
            found[head[:-1].lower()] = int(line.split()[1])
            if len(found) == 3:
                return found
    raise AssertionError(f"no mapping of {pid} holds {addr:#x}")


def test_mlockall_locks_what_is_in_memory_and_the_heap_not_an_untouched_reserve() -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", _LOCKED], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        got = json.loads(child.stdout.readline())
        if not got["report"]["mlockall"]["ok"]:
            pytest.skip(f"mlockall here: {got['report']['mlockall']['detail']}")
        reserve = _mapping(child.pid, got["reserve"])
        heap = _mapping(child.pid, got["heap"])
        ring = _mapping(child.pid, got["ring"])
    finally:
        child.kill()
        child.wait(10)
    page_kb = mmap.PAGESIZE // 1024
    # plain MCL_CURRENT read in all 64 MB: only the page touched after is in memory (or
    # the transparent huge page around it, on a host whose THP is "always")
    assert reserve["size"] == 64 * 1024
    assert reserve["rss"] == reserve["locked"], reserve
    assert page_kb <= reserve["rss"] <= _HUGE_PAGE_KB, reserve
    # the heap in full, as before; the rings (the tick ring's pages would each fault
    # on their first write in the loop)
    assert heap["size"] == heap["rss"] == heap["locked"] == 1024, heap
    assert ring["rss"] == ring["locked"] == ring["size"] >= got["ring_bytes"] / 1024, ring


class _Libc:
    """libc's mlockall and mlock as a kernel without MCL_ONFAULT (Linux < 4.4) answers."""

    def __init__(self, err: int) -> None:
        self.err = err
        self.flags: list[int] = []
        self.mlock = _Mlock()

    def mlockall(self, flags: int) -> int:
        self.flags.append(flags)
        if flags & 4 or self.err == errno.EPERM:
            ctypes.set_errno(self.err)
            return -1
        return 0


class _Mlock:
    argtypes: list[Any]

    def __call__(self, addr: int, size: int) -> int:
        raise AssertionError("mlock is for the MCL_ONFAULT path only")


def test_a_kernel_without_mcl_onfault_gets_the_plain_flags_reported() -> None:
    old = _Libc(errno.EINVAL)
    rep = RealtimeReport()
    _lock_memory(rep, old)
    assert old.flags == [7, 3]
    assert rep.as_dict()["mlockall"] == {
        "ok": True,
        "detail": "current and future pages locked (MCL_ONFAULT refused)",
    }
    denied = _Libc(errno.EPERM)
    rep = RealtimeReport()
    _lock_memory(rep, denied)
    assert denied.flags == [7]
    assert rep.as_dict()["mlockall"] == {"ok": False, "detail": "refused: Operation not permitted"}


#: three viewer sessions taking the rig's telemetry, events and state; "ready" once each
#: has had a reply (then the test stops this process: its sessions read nothing more)
_VIEWERS = """
import sys
from gripd.api.client import Client, ClientOptions
sessions = []
for _ in range(3):
    c = Client(ClientOptions(connect=(sys.argv[1],), user="viewer", password=sys.argv[2]))
    c.open()
    for stream in ("telemetry", "events", "state"):
        c.subscribe(f"gripd/*/{stream}", lambda sample: None)
    assert c.call(sys.argv[3], "status")["ok"]
    sessions.append(c)
print("ready", flush=True)
sys.stdin.read()
"""


def test_clients_that_stop_reading_do_not_hold_the_exit(tmp_path: Path) -> None:
    # Zenoh's session close can wait on each client's link: three stopped viewers held
    # the exit 110-130 ms in measured runs (docs/api.md), and the close is given up
    # after ApiServer.close_s.  Whether Zenoh waits at all varied (a fresh clone's run
    # closed within 30 ms), so what is asserted is what must hold either way: a clean
    # exit, the recording whole, the outputs zero; the bound itself is a measured figure
    secrets = write_secrets(tmp_path / "secrets")
    with gripd_api(tmp_path / "rig", "stopper", secrets) as d:
        viewers = subprocess.Popen(
            [sys.executable, "-c", _VIEWERS, d.endpoint, PASSWORDS["viewer"], d.name],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert viewers.stdout is not None and viewers.stdout.readline() == "ready\n"
            viewers.send_signal(signal.SIGSTOP)
            d.proc.send_signal(signal.SIGTERM)
            out, err = d.proc.communicate(timeout=120)
        finally:
            viewers.kill()
            viewers.wait(10)
        assert d.proc.returncode == 0, err
        assert "Traceback" not in out + err, out + err
        rec = read_recording(d.out / "recording.mcap")
        assert not rec.truncated and len(rec.rows) > 0
        stats = json.loads(d.stats.read_text())
        assert stats["io_closed_cleanly"] is True
        assert stats["driver"]["last_arm_voltage_v"] == 0.0
        assert stats["driver"]["last_finger_voltage_v"] == 0.0
