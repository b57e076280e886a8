"""Run a real `gripd run` process and talk to it the way systemd does (sd_notify)."""

from __future__ import annotations

import json
import os
import select
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
GRIPD = [sys.executable, "-m", "gripd.cli"]


@dataclass
class Daemon:
    proc: subprocess.Popen[str]
    sock: socket.socket
    out: Path
    stats: Path
    messages: list[tuple[float, str]] = field(default_factory=list)

    def wait_for(self, text: str, timeout_s: float = 30.0) -> float:
        """Block until a notify datagram containing ``text`` arrives; its arrival time."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"no {text!r} from gripd within {timeout_s} s; "
                    f"got {[m for _, m in self.messages[-5:]]}"
                )
            self.sock.settimeout(left)
            try:
                self._read_one()
            except TimeoutError:
                continue
            now, data = self.messages[-1]
            if text in data:
                return now

    def count(self, text: str) -> int:
        """How many of the datagrams read so far are exactly ``text``."""
        return sum(m == text for _, m in self.messages)

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def finish(self, timeout_s: float = 30.0) -> tuple[int, str, dict[str, Any]]:
        """Wait for the process to end, reading every notify datagram it sends meanwhile
        (the kernel queues only net.unix.max_dgram_qlen of them, 10 by default: unread,
        the daemon's sends would fail and the count would be short)."""
        deadline = time.monotonic() + timeout_s
        if self.proc.poll() is None:
            pidfd = os.pidfd_open(self.proc.pid)
            try:
                with selectors.DefaultSelector() as sel:
                    sel.register(self.sock, selectors.EVENT_READ)
                    sel.register(pidfd, selectors.EVENT_READ)
                    exited = False
                    while not exited:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            raise AssertionError(f"gripd still running after {timeout_s} s")
                        for key, _ in sel.select(left):
                            if key.fileobj is self.sock:
                                self._read_one()
                            else:
                                exited = True
            finally:
                os.close(pidfd)
        self.sock.setblocking(False)
        try:
            while True:  # what it sent just before it ended
                self._read_one()
        except BlockingIOError:
            pass
        _, err = self.proc.communicate(timeout=max(0.0, deadline - time.monotonic()))
        stats = json.loads(self.stats.read_text()) if self.stats.exists() else {}
        return self.proc.returncode, err, stats

    def _read_one(self) -> None:
        data = self.sock.recv(4096).decode()
        self.messages.append((time.monotonic(), data))


#: every test daemon's setting for a busy host, before the test's own: the I/O process
#: (nice 10) can go without a CPU for seconds at a load of 8-10 (a fresh clone's suite
#: beside other work once faulted io_stalled at the default 3 s); the stall's own tests
#: set theirs after it.  Ring of 8192 ticks: 16.4 s of rows, more than this + 0.5 s
LOADED_HOST = ("loop.io_stall_s=15",)


@contextmanager
def gripd_run(
    tmp: Path,
    *sets: str,
    duration_s: float | None = None,
    cycle: bool = False,
    config: str = "configs/sim.yaml",
    watchdog_usec: int = 500_000,
    extra: Sequence[str] = (),
    prefix: Sequence[str] = (),
) -> Iterator[Daemon]:
    """A `gripd run` process with NOTIFY_SOCKET pointing at a socket this test bound;
    ``prefix`` runs it through a command that execs it (e.g. ``unshare``)."""
    path = tmp / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    out = tmp / "out"
    stats = tmp / "stats.json"
    args = [
        *prefix,
        *GRIPD,
        "run",
        "--config",
        str(REPO / config),
        "--out",
        str(out),
        "--stats-json",
        str(stats),
        "--no-status",
        # these tests are about the loop; the API (tests/test_api.py) would listen on 7447
        "--no-api",
        *extra,
    ]
    for s in (*LOADED_HOST, *sets):
        args += ["--set", s]
    if duration_s is not None:
        args += ["--duration", str(duration_s)]
    if cycle:
        args.append("--cycle")
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC=str(watchdog_usec))
    proc = subprocess.Popen(
        args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    d = Daemon(proc, sock, out, stats)
    try:
        yield d
    finally:
        reap(proc)
        sock.close()


def reap(proc: subprocess.Popen[str]) -> None:
    """A test's daemon, whatever state the test left it in: killed if alive, pipes closed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def set_on_exit(proc: subprocess.Popen[str], event: threading.Event) -> None:
    """Set ``event`` when ``proc`` ends: a thread blocks on the process's pidfd (no
    polling; the pidfd does not reap, so ``proc`` is still waited for as usual)."""
    pidfd = os.pidfd_open(proc.pid)

    def watch() -> None:
        try:
            select.select([pidfd], [], [])
        finally:
            os.close(pidfd)
        event.set()

    threading.Thread(target=watch, name=f"exit-{proc.pid}", daemon=True).start()


def children(pid: int) -> list[int]:
    """The process's children (gripd's: its I/O process)."""
    return [int(k) for k in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def io_process(pid: int) -> int:
    """gripd's I/O process among its children."""
    for kid in children(pid):
        if b"io_process_entry" in Path(f"/proc/{kid}/cmdline").read_bytes():
            return kid
    raise AssertionError("gripd has no I/O process")


def nices(pid: int) -> list[int]:
    """The nice of each thread of process ``pid`` (Linux keeps one per thread)."""
    # field 19 of /proc/<pid>/task/<tid>/stat, counted after the ")" that ends the name
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        out.append(int(stat.rpartition(")")[2].split()[16]))
    return out


def memory(pid: int) -> dict[str, int]:
    """A process's memory from /proc: ``rss``, ``locked`` (VmLck), ``shmem`` (RssShmem), kB."""
    names = {"VmRSS": "rss", "VmLck": "locked", "RssShmem": "shmem"}
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in names:
            out[names[key]] = int(value.split()[0])
    return out


def run_gripd(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*GRIPD, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )
