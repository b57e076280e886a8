"""The control loop's wake-up latency against cyclictest, measured side by side.

    python -m tests.bench.loop_latency [--duration 60] [--json PATH]

For each scheduling policy (SCHED_FIFO 80, then SCHED_OTHER) it starts
`gripd run` on the simulated rig (2 ms loop, recording on, the grasp cycle
running) and, at the same time, Debian's cyclictest with one thread at the
same 2 ms interval and the same policy, so both see the same machine noise.
Each is pinned to its own CPU (gripd's control thread to the last, cyclictest
to the first): at equal FIFO priority on one CPU, gripd's pre-deadline spin
would otherwise delay cyclictest and flatter the comparison.
It prints both wake-up latency distributions, their p99 ratio (goal <= 1.5),
the ticks late by a whole period (goal: no more than cyclictest), and the
per-tick compute time (goal p99 <= 50 µs, issue 12).  The SCHED_FIFO run is repeated with
the rehearsal off (``loop.rehearse: false``, gripd.rehearsal: no twin tick in the spin)
and with the live Foxglove view on and a Foxglove WebSocket client (tests.bench.live_client,
its own process) subscribed to every channel, each against its own same-run
cyclictest, so they sit side by side.  A last run puts the I/O worker
(recorder) in a thread of the control process instead of its own process, to
show what the GIL does to the loop.

cyclictest runs with --default-system (no /dev/cpu_dma_latency tuning), the
same conditions gripd has.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from tests.bench.common import free_port, write_json
from tests.bench.cyclictest import CyclictestResult, ensure_cyclictest, run_cyclictest
from tests.bench.live_client import LiveClient

REPO = Path(__file__).resolve().parents[2]
CPUS = sorted(os.sched_getaffinity(0))
GRIPD_CPU, CYCLIC_CPU = CPUS[-1], CPUS[0]


def _gripd(
    duration_s: float, priority: int, io: str, tmp: Path, extra: tuple[str, ...] = ()
) -> dict[str, Any]:
    stats = tmp / f"stats-{priority}-{io}.json"
    out = tmp / f"out-{priority}-{io}"
    cmd = [
        sys.executable,
        "-m",
        "gripd.cli",
        "run",
        "--config",
        str(REPO / "configs/sim.yaml"),
        "--cycle",
        "--duration",
        str(duration_s),
        "--out",
        str(out),
        "--stats-json",
        str(stats),
        "--no-status",
        "--set",
        f"loop.priority={priority}",
        "--set",
        f"loop.io={io}",
        "--set",
        f"loop.cpu={GRIPD_CPU}",
        *extra,
    ]
    r = subprocess.run(
        cmd, cwd=REPO, capture_output=True, text=True, timeout=duration_s + 120, check=False
    )
    if r.returncode != 0:
        raise RuntimeError(f"gripd run failed ({r.returncode}): {r.stderr[-2000:]}")
    data: dict[str, Any] = json.loads(stats.read_text())
    return data


def side_by_side(
    duration_s: float,
    priority: int,
    io: str = "process",
    extra: tuple[str, ...] = (),
    live: bool = False,
) -> dict[str, Any]:
    """gripd and cyclictest at the same time, same policy; both results (and, with
    ``live``, what a Foxglove client subscribed to everything received)."""
    result: dict[str, Any] = {}
    client = None
    if live:
        port = free_port()
        extra = (*extra, "--set", "live.foxglove.enabled=true",
                 "--set", f"live.foxglove.listen=127.0.0.1:{port}")  # fmt: skip
        client = LiveClient(f"ws://127.0.0.1:{port}", duration_s + 60)

    def cyclic() -> None:
        result["cyclictest"] = run_cyclictest(
            duration_s, fifo_priority=priority or None, default_system=True, cpu=CYCLIC_CPU
        )

    with tempfile.TemporaryDirectory(prefix="gripd-bench-") as tmp:
        t = threading.Thread(target=cyclic)
        t.start()
        result["gripd"] = _gripd(duration_s, priority, io, Path(tmp), extra)
        t.join()
    if client is not None:
        result["live_client"] = client.result()
    return result


def _row(
    name: str, p50: float, p99: float, p999: float, mx: float, late: int, extra: str = ""
) -> str:
    return f"  {name:<22} {p50:8.0f} {p99:8.0f} {p999:9.0f} {mx:9.0f} {late:6d}  {extra}"


def report(label: str, r: dict[str, Any]) -> dict[str, Any]:
    c: CyclictestResult = r["cyclictest"]
    g = r["gripd"]["loop"]
    w = g["wake_latency"]
    comp = g["compute"]
    fifo = r["gripd"]["realtime"]["sched_fifo"]
    ratio = w["p99_us"] / c["p99_us"] if c["p99_us"] else float("inf")
    print(f"\n{label}  (gripd SCHED_FIFO: {fifo['ok']}, {fifo['detail']})")
    print(
        f"  {'wake-up latency (µs)':<22} {'p50':>8} {'p99':>8} {'p99.9':>9} {'max':>9} "
        f"{'late':>6}  (late = a whole period or more)"
    )
    print(
        _row("cyclictest", c["p50_us"], c["p99_us"], c["p999_us"], c["max_us"], c["late_samples"])
    )
    print(
        _row(
            "gripd",
            w["p50_us"],
            w["p99_us"],
            w["p99_9_us"],
            w["max_us"],
            g["late_by_a_period"],
            f"overruns (skipped ticks) {g['overruns']}",
        )
    )
    print(
        f"  p99 ratio gripd/cyclictest {ratio:.2f} (goal <= 1.5); "
        f"late ticks {g['late_by_a_period']} vs {c['late_samples']} (goal: not more)"
    )
    print(
        f"  gripd compute per tick: p50 {comp['p50_us']:.0f} µs, p99 {comp['p99_us']:.0f} µs, "
        f"p99.9 {comp['p99_9_us']:.0f} µs, max {comp['max_us']:.0f} µs (goal p99 <= 50 µs)"
    )
    reh = g.get("rehearsal") or {}
    if reh.get("on"):
        print(
            f"  rehearsals (gripd.rehearsal): {reh['ran']} ran, {reh['skipped']} skipped "
            f"(less than half the spin left), {reh['late']} ended after the deadline"
            + (f", ended by {reh['error']}" if reh["error"] else "")
        )
    if "run_thread_minor_faults" in g:
        print(
            f"  gripd control thread's page faults in the loop: minor "
            f"{g['run_thread_minor_faults']}, major {g['run_thread_major_faults']} "
            f"(mlockall: {r['gripd']['realtime'].get('mlockall', {}).get('detail')})"
        )
    cyc = r["gripd"].get("cycle") or {}
    if cyc:
        print(
            f"  cycle: completed {cyc.get('completed')}, arm max |err| "
            f"{cyc.get('arm_max_abs_error_rad', float('nan')):.3g} rad"
        )
    live = r.get("live_client")
    if live:
        n = live["messages"]
        print(
            f"  live client: {n.get('/gripd/ticks', 0)} tick messages "
            f"({live['tick_gaps']} gaps), {sum(n.values())} messages in all, "
            f"{sum(live['bytes'].values()) / 1e6:.1f} MB"
        )
    return {
        "label": label,
        "live_client": live,
        "cyclictest": c,
        "gripd_loop": g,
        "p99_ratio": ratio,
        "realtime": r["gripd"]["realtime"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument(
        "--thread-duration",
        type=float,
        default=None,
        help="duration of the I/O-in-a-thread comparison (default: half)",
    )
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    ensure_cyclictest()
    out = []
    print(f"control loop at 2 ms for {args.duration:g} s, recording on, grasp cycle running")
    off = report("SCHED_FIFO 80, I/O in its own process", side_by_side(args.duration, 80))
    on = report(
        "SCHED_FIFO 80, I/O in its own process, live Foxglove view on, a client subscribed",
        side_by_side(args.duration, 80, live=True),
    )
    plain = report(
        "SCHED_FIFO 80, I/O in its own process, no rehearsal (loop.rehearse false)",
        side_by_side(args.duration, 80, extra=("--set", "loop.rehearse=false")),
    )
    out += [off, plain, on]
    print("\nlive view off vs on (SCHED_FIFO 80), each against its own cyclictest:")
    for name, r in (("off", off), ("on", on)):
        w = r["gripd_loop"]["wake_latency"]
        print(
            f"  {name:<4} gripd p99 {w['p99_us']:6.0f} µs  max {w['max_us']:7.0f} µs  "
            f"cyclictest p99 {r['cyclictest']['p99_us']:6.0f} µs  ratio {r['p99_ratio']:.2f}  "
            f"late {r['gripd_loop']['late_by_a_period']}  overruns {r['gripd_loop']['overruns']}"
        )
    out.append(report("SCHED_OTHER, I/O in its own process", side_by_side(args.duration, 0)))
    td = args.thread_duration or args.duration / 2
    out.append(
        report(
            f"SCHED_FIFO 80, I/O as a thread of the control process ({td:g} s)",
            side_by_side(td, 80, io="thread"),
        )
    )
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
