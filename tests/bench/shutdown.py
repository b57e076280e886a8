"""SIGTERM to a running `gripd run`: when zero is written, when all is closed, when it exits.

    python -m tests.bench.shutdown [--runs 30] [--sessions 6] [--fuzz-steps 40] [--cycle]
        [--against TREE [--group 5]] [--json PATH]

Each run starts `gripd run` on the simulated rig as shipped (configs/sim.yaml: the Zenoh
API on, here on a free loopback port; recording on; with ``--cycle`` the paper's cycle
running), waits for READY=1, opens ``--sessions`` Zenoh client sessions (half viewers,
half operators, shared memory on as Zenoh ships it), has them send ``--fuzz-steps``
requests each of the API soak's hostile, malformed and valid traffic
(tests/bench/api_soak.py: operators move the arm, grasp, tare, e-stop), then, with every
session still connected and its subscribers declared, sends SIGTERM and measures, from
this process, the time until the process has exited (a blocking ``waitpid`` returns)
and until every process it had is gone (pidfds: what systemd's stop waits for);
the daemon's ``--stats-json`` gives when, after the signal, zero was written to the
driver and when the driver, the recording and the I/O process were closed; just before
the signal, each process's memory from /proc (VmRSS, VmLck, and Locked from smaps_rollup:
the resident pages of locked mappings, where VmLck counts the mappings' whole size).

``--against TREE`` compares with another checkout of gripd (its own ``.venv``, made by
``make venv`` there): ``--runs`` of each, interleaved ``--group`` at a time so both see
the same host; the 1-minute load average is printed for each side.  Goal
(docs/architecture.md): exit 0 within 100 ms of the signal, p99 over the runs.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.bench.api_soak import Session, Tally, drive
from tests.bench.common import free_port, write_json
from tests.daemon_helpers import children, memory

REPO = Path(__file__).resolve().parents[2]


def one_run(
    tree: Path, tmp: Path, i: int, sessions: int, fuzz_steps: int, cycle: bool
) -> dict[str, Any]:
    """One daemon of ``tree`` (its own venv's Python), fuzzed, then SIGTERMed."""
    notify = tmp / f"notify-{i}.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    stats = tmp / f"stats-{i}.json"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    clients: list[Session] = []
    pidfds: list[int] = []
    cmd = [
        _python(tree), "-m", "gripd.cli", "run", "--config", str(tree / "configs/sim.yaml"),
        "--out", str(tmp / f"out-{i}"), "--stats-json", str(stats), "--no-status",
        "--set", f"api.listen=[{endpoint}]", *(["--cycle"] if cycle else []),
    ]  # fmt: skip
    env = dict(os.environ, NOTIFY_SOCKET=str(notify))
    proc = subprocess.Popen(
        cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        sock.settimeout(1.0)
        while b"READY=1" not in _recv(sock):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("gripd never sent READY=1")
        clients, tally = _fuzz(endpoint, sessions, fuzz_steps, seed=1000 * i)
        kids = children(proc.pid)
        io = next(k for k in kids if b"resource_tracker" not in _cmdline(k))
        mem = {"control": _memory(proc.pid), "io": _memory(io)}
        # every process of the daemon's, as systemd's stop waits for them all
        pidfds = [os.pidfd_open(k) for k in kids]
        load = os.getloadavg()[0]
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
        waiting = list(pidfds)
        while waiting:
            ready, _, _ = select.select(waiting, [], [], 30.0)
            if not ready:
                raise RuntimeError("a process of gripd's outlived it by 30 s")
            waiting = [fd for fd in waiting if fd not in ready]
        all_gone_s = time.perf_counter() - t0
        err = proc.stderr.read() if proc.stderr else ""
    finally:
        for fd in pidfds:
            os.close(fd)
        for c in clients:
            c.close()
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
        "all_gone_after_signal_s": all_gone_s,
        "processes": 1 + len(kids),
        "zero_after_signal_s": st["shutdown"]["zero_after_signal_s"],
        "closed_after_signal_s": st["shutdown"]["closed_after_signal_s"],
        "last_voltages_v": [
            st["driver"]["last_arm_voltage_v"],
            st["driver"]["last_finger_voltage_v"],
        ],
        "io_closed_cleanly": st["io_closed_cleanly"],
        "queries": tally.queries,
        "wrong_replies": len(tally.wrong),
        "memory_kb": mem,
        "load_1min": load,
    }


def _python(tree: Path) -> str:
    """The tree's own venv (its editable install maps gripd.drivers and gripd.sim there)."""
    if tree == REPO:
        return sys.executable
    python = tree / ".venv/bin/python"
    if not python.exists():
        raise SystemExit(f"{python} is missing: run `make venv` in {tree}")
    return str(python)


def _cmdline(pid: int) -> bytes:
    return Path(f"/proc/{pid}/cmdline").read_bytes()


def _memory(pid: int) -> dict[str, int]:
    """VmRSS and VmLck (/proc/PID/status) and Locked (smaps_rollup), kB."""
    out = memory(pid)
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Locked:"):
            out["locked_resident"] = int(line.split()[1])
    return out


def _fuzz(endpoint: str, n: int, steps: int, seed: int) -> tuple[list[Session], Tally]:
    """``n`` sessions, each through ``steps`` requests of the soak's traffic; left open."""
    from gripd.api.client import Client
    from gripd.api.zconfig import ClientOptions, read_password
    from gripd.errors import ApiError

    opts = ClientOptions(
        connect=(endpoint,),
        user="viewer",
        password=read_password(REPO / "configs/sim-viewer.password"),
        timeout_s=30.0,
    )
    deadline = time.monotonic() + 120.0
    while True:  # until the API answers (READY=1 may come first; a busy host is slow)
        try:
            with Client(opts) as c:
                c.call("sim", "status")
            break
        except ApiError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)  # a poll interval: the API's start gives no event
    tally, lock = Tally(), threading.Lock()
    roles = ["viewer" if k % 2 == 0 else "operator" for k in range(n)]
    sessions = [Session(endpoint, r, seed + k, tally, lock, rig="sim") for k, r in enumerate(roles)]
    try:
        drive(sessions, steps=steps)
        for s in sessions:  # each with a subscriber declared when the signal comes
            while len(s.subs) < 2:
                s.subscribe()
    except BaseException:
        for s in sessions:
            s.close()
        raise
    return sessions, tally


def _recv(sock: socket.socket) -> bytes:
    try:
        return sock.recv(4096)
    except TimeoutError:
        return b""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--sessions", type=int, default=6, help="client sessions connected")
    ap.add_argument("--fuzz-steps", type=int, default=40, help="requests per session first")
    ap.add_argument(
        "--cycle",
        action="store_true",
        help="run the paper's cycle too (a SIGTERM while its plot is drawn waits for it)",
    )
    ap.add_argument(
        "--against", type=Path, help="another gripd checkout (with its .venv) to compare with"
    )
    ap.add_argument("--group", type=int, default=5, help="runs of one tree before the other's")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    trees = [REPO] if args.against is None else [REPO, args.against.resolve()]
    runs: dict[Path, list[dict[str, Any]]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory(prefix="gripd-bench-shutdown-") as tmp:
        i = 0
        while any(len(r) < args.runs for r in runs.values()):
            for tree in trees:
                for _ in range(min(args.group, args.runs - len(runs[tree]))):
                    r = one_run(tree, Path(tmp), i, args.sessions, args.fuzz_steps, args.cycle)
                    runs[tree].append(r)
                    i += 1
                    print(
                        f"  {_label(tree)} run {len(runs[tree])}: exit "
                        f"{r['exit_after_signal_s'] * 1e3:.1f} ms (load {r['load_1min']:.1f})",
                        flush=True,
                    )
    out = _report(runs[REPO], args, _label(REPO))
    if args.against is not None:
        out["against"] = {"tree": str(trees[1]), **_report(runs[trees[1]], args, str(trees[1]))}
    write_json(args.json, out)
    return 0


def _label(tree: Path) -> str:
    return "this tree" if tree == REPO else str(tree)


def _report(runs: list[dict[str, Any]], args: argparse.Namespace, label: str) -> dict[str, Any]:
    loads = [r["load_1min"] for r in runs]
    print(
        f"{label}: SIGTERM{' during the cycle' if args.cycle else ''}, API and recording on, "
        f"{args.sessions} sessions connected "
        f"after {args.fuzz_steps} requests each of the soak's traffic, {len(runs)} runs, "
        f"load average {min(loads):.1f}-{max(loads):.1f} (ms):"
    )
    out: dict[str, Any] = {"runs": runs}
    for key, label_ in (
        ("zero_after_signal_s", "zero written to the driver"),
        ("closed_after_signal_s", "driver, recording, I/O process closed"),
        ("exit_after_signal_s", "process exited (seen by waitpid)"),
        ("all_gone_after_signal_s", "every process of it gone (systemd)"),
    ):
        a = np.array([r[key] for r in runs]) * 1e3
        p50, p90, p99 = np.percentile(a, [50, 90, 99])
        out[key] = {
            "p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
            "max_ms": float(a.max()),
        }  # fmt: skip
        print(f"  {label_:<40} p50 {p50:6.1f}  p90 {p90:6.1f}  p99 {p99:6.1f}  max {a.max():6.1f}")
    for proc in ("control", "io"):
        mem = {k: np.median([r["memory_kb"][proc][k] for r in runs]) / 1024 for k in _MEM}
        out[f"{proc}_memory_mb"] = mem
        print(
            f"  {proc + ' process memory (median, MB)':<40} "
            + "  ".join(f"{name} {mem[k]:.1f}" for k, name in _MEM.items())
        )
    zero = all(r["last_voltages_v"] == [0.0, 0.0] for r in runs)
    clean = all(r["io_closed_cleanly"] for r in runs)
    p99 = out["exit_after_signal_s"]["p99_ms"]
    wrong = sum(r["wrong_replies"] for r in runs)
    procs = sorted({r["processes"] for r in runs})
    print(f"  processes of the daemon's: {', '.join(map(str, procs))}")
    print(
        f"  last voltages written all zero: {zero}; I/O process closed cleanly: {clean}; "
        f"queries with the wrong number of replies: {wrong} of {sum(r['queries'] for r in runs)}"
        f"; exit within 100 ms (p99): {'met' if p99 <= 100 else 'NOT met'} ({p99:.0f} ms)"
    )
    return out


#: the memory figures printed, by their key in :func:`_memory`
_MEM = {"rss": "VmRSS", "locked": "VmLck", "locked_resident": "Locked"}


if __name__ == "__main__":
    sys.exit(main())
