"""What shortens the path from SIGTERM to the exit, checked on real processes.

The exit's duration itself is a benchmark (tests/bench/shutdown.py); this checks that
the step does what it is for, whatever the host's speed.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from gripd.daemon import _renice

#: a niced process with a second thread (the I/O process's are niced the same way)
_NICED = """
import os, sys, threading
os.nice(10)
threading.Thread(target=sys.stdin.read, daemon=True).start()
print("ready", flush=True)
sys.stdin.read()
"""


def _nices(pid: int) -> list[int]:
    # field 19 of /proc/<pid>/task/<tid>/stat, counted after the ")" that ends the name
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        out.append(int(stat.rpartition(")")[2].split()[16]))
    return out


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
        before = _nices(child.pid)
        assert len(before) >= 2 and set(before) == {os.nice(0) + 10}
        _renice(child.pid, os.nice(0))
        assert set(_nices(child.pid)) == {os.nice(0)}
    finally:
        child.kill()
        child.wait(10)
