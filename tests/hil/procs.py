"""`gripd run` and `gripd emulate` as separate processes for the HIL suite.

Each program runs in its own process, through ``gripd.cli.main`` exactly as the
``gripd`` executable does, but forked from a multiprocessing *forkserver* that
imported gripd, python-can, numpy and scipy once: in the VM an interpreter
takes 15-20 s of CPU to import those, which would otherwise be paid by every
process of the suite (and steal CPU from the runs under test).  gripd's own I/O
process is still a fresh interpreter (`gripd run` spawns it).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import sys
import time
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

#: and what gripd's recorder imports when it starts (it runs in a thread in the HIL: an
#: import there holds the GIL for seconds in the VM, and the control thread with it)
PRELOAD = [
    "gripd.cli",
    "gripd.daemon",
    "gripd.sim.emulate_cli",
    "gripd.sim.emulator",
    "gripd.drivers.socketcan",
    "gripd.recording",
    "gripd.api.server",
    "gripd.gripctl",
    "foxglove",
]


def _child(argv: list[str], log: str, program: str) -> None:
    """Run one gripd (or gripctl) command with stdout and stderr into ``log``; exit with
    its code.

    SCHED_BATCH (its threads inherit it): a woken process does not preempt the one
    that runs, so a stepped pair on one CPU switches twice per tick (gripd sends its
    commands and the next SYNC, then the emulator answers the lot) instead of once per
    frame; under qemu TCG each switch costs a lot.
    """
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    if program == "gripctl":
        from gripd.gripctl import main
    else:
        from gripd.cli import main

    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


class Proc:
    """One running gripd (or gripctl) command."""

    def __init__(self, name: str, argv: list[str], log: Path, process: BaseProcess) -> None:
        self.name = name
        self.argv = argv
        self.log = log
        self.process = process

    @property
    def pid(self) -> int:
        assert self.process.pid is not None
        return self.process.pid

    def text(self) -> str:
        try:
            return self.log.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return ""

    def wait_for_line(self, needle: str, timeout_s: float) -> None:
        """Poll the log until ``needle`` shows up; fail with the log if the process dies."""
        end = time.monotonic() + timeout_s
        while needle not in self.text():
            if not self.process.is_alive():
                raise AssertionError(
                    f"{self.name} exited ({self.process.exitcode}):\n{self.tail()}"
                )
            if time.monotonic() > end:
                raise AssertionError(f"{self.name}: no {needle!r} in {timeout_s} s:\n{self.tail()}")
            time.sleep(0.05)  # poll interval

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.text().splitlines()[-lines:])

    def signal(self, sig: int) -> float:
        os.kill(self.pid, sig)
        return time.time()

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, wait, return the exit code (SIGKILL if it does not end)."""
        if self.process.is_alive():
            self.signal(signal.SIGTERM)
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
            raise AssertionError(f"{self.name} ignored SIGTERM for {timeout_s} s:\n{self.tail()}")
        code = self.process.exitcode
        assert code is not None
        return code

    def kill(self) -> float:
        """SIGKILL; returns the wall time it was sent."""
        t = self.signal(signal.SIGKILL)
        self.process.join(10.0)
        return t


class Launcher:
    """Starts gripd commands from the preloaded forkserver; cleans up whatever is left."""

    def __init__(self) -> None:
        # OpenBLAS threads and fork do not mix; one thread is all these runs use
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        self.ctx = multiprocessing.get_context("forkserver")
        self.ctx.set_forkserver_preload(PRELOAD)
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str], log: Path, program: str = "gripd") -> Proc:
        """``program``'s ``main(argv)`` (gripd or gripctl) in a process of its own."""
        log.parent.mkdir(parents=True, exist_ok=True)
        process = self.ctx.Process(
            target=_child, args=(argv, str(log), program), name=name, daemon=False
        )
        process.start()
        proc = Proc(name, argv, log, process)
        self.procs.append(proc)
        return proc

    def cleanup(self) -> None:
        for p in self.procs:
            if p.process.is_alive():
                p.process.kill()
                p.process.join(5.0)


def load_json(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data
