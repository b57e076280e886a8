"""SIGTERM to a running `gripd run`: when zero is written, when all is closed, when it exits.

    python -m tests.bench.shutdown [--runs 10] [--json PATH]

Each run starts `gripd run` on the simulated rig as shipped (configs/sim.yaml: the Zenoh
API on, here on a free loopback port; recording on; the paper's cycle running), waits
for READY=1 and one second of the cycle, sends SIGTERM and measures, from this
process, the time until the process has exited (``waitpid`` returns); the daemon's
``--stats-json`` gives when, after the signal, zero was written to the driver and
when the driver, the recording and the I/O process were closed.  Goal: exit 0 within
100 ms of the signal.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.bench.common import free_port, write_json

REPO = Path(__file__).resolve().parents[2]


def one_run(tmp: Path, i: int) -> dict[str, Any]:
    notify = tmp / f"notify-{i}.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    stats = tmp / f"stats-{i}.json"
    cmd = [
        sys.executable, "-m", "gripd.cli", "run", "--config", str(REPO / "configs/sim.yaml"),
        "--cycle", "--out", str(tmp / f"out-{i}"), "--stats-json", str(stats), "--no-status",
        "--set", f"api.listen=[tcp/127.0.0.1:{free_port()}]",
    ]  # fmt: skip
    env = dict(os.environ, NOTIFY_SOCKET=str(notify))
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        sock.settimeout(1.0)
        while b"READY=1" not in _recv(sock):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("gripd never sent READY=1")
        ready = time.monotonic()
        while time.monotonic() - ready < 1.0:  # a second into the cycle
            _recv(sock)
        t0 = time.perf_counter()
        proc.send_signal(15)
        # a blocking waitpid, which returns as soon as the process has exited: Popen.wait
        # with a timeout polls with a back-off of up to 50 ms, and read a 40 ms exit as 64
        # or 115 ms; a timer kills a daemon that does not exit
        guard = threading.Timer(30.0, proc.kill)
        guard.start()
        try:
            proc.wait()
        finally:
            guard.cancel()
        exit_s = time.perf_counter() - t0
        err = proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc.stderr:
            proc.stderr.close()
        sock.close()
    if proc.returncode != 0:
        raise RuntimeError(f"gripd exited {proc.returncode}: {err[-1500:]}")
    st = json.loads(stats.read_text())
    return {
        "exit_after_signal_s": exit_s,
        "zero_after_signal_s": st["shutdown"]["zero_after_signal_s"],
        "closed_after_signal_s": st["shutdown"]["closed_after_signal_s"],
        "last_voltages_v": [
            st["driver"]["last_arm_voltage_v"],
            st["driver"]["last_finger_voltage_v"],
        ],
        "io_closed_cleanly": st["io_closed_cleanly"],
    }


def _recv(sock: socket.socket) -> bytes:
    try:
        return sock.recv(4096)
    except TimeoutError:
        return b""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="gripd-bench-shutdown-") as tmp:
        runs = [one_run(Path(tmp), i) for i in range(args.runs)]
    print(f"SIGTERM during the cycle, API and recording on, {args.runs} runs (ms):")
    out: dict[str, Any] = {"runs": runs}
    for key, label in (
        ("zero_after_signal_s", "zero written to the driver"),
        ("closed_after_signal_s", "driver, recording, I/O process closed"),
        ("exit_after_signal_s", "process exited (seen by waitpid)"),
    ):
        a = np.array([r[key] for r in runs]) * 1e3
        out[key] = {"p50_ms": float(np.median(a)), "max_ms": float(a.max())}
        print(f"  {label:<40} p50 {np.median(a):6.1f}  max {a.max():6.1f}")
    zero = all(r["last_voltages_v"] == [0.0, 0.0] for r in runs)
    clean = all(r["io_closed_cleanly"] for r in runs)
    worst = out["exit_after_signal_s"]["max_ms"]
    print(
        f"  last voltages written all zero: {zero}; I/O process closed cleanly: {clean}; "
        f"exit within 100 ms: {'met' if worst < 100 else 'NOT met'} (worst {worst:.0f} ms)"
    )
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
