"""Real-time factor of `gripd simulate` on the paper's 20 s experiment, on one core.

    python -m tests.bench.sim_rtf [--runs 5]

Pins itself to one CPU, runs the whole experiment several times in process
(the same code path as `gripd simulate`), and prints the loop-only real-time
factor (simulated time / wall time of the control loop) and the factor with
the MCAP recording written, per run and the median.  Goal: >= 200x.

The host is a VM whose speed drifts by up to 2x from minute to minute (the
hypervisor does not report it as steal time).  So before each run a fixed
pure-Python reference workload is timed on the same core, and its times are
printed next to the factors: a slow run with a slow reference is the host, a
slow run with a fast reference is the code.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from gripd import config
from gripd.simulate import run_simulation, write_outputs
from tests.bench.common import write_json

REPO = Path(__file__).resolve().parents[2]


def reference_workload_ms() -> float:
    """Wall time of a fixed float/attribute/call mix, best of 3 (ms)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        x = 0.0
        for i in range(200_000):
            x = 0.999 * x + abs(math.sin(i * 1e-3))
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def measure(runs: int, cpu: int) -> dict[str, object]:
    os.sched_setaffinity(0, {cpu})
    cfg = config.load(REPO / "configs" / "paper.yaml")
    loop_rtf: list[float] = []
    with_rec: list[float] = []
    ref_ms: list[float] = []
    for _ in range(runs):
        ref_ms.append(reference_workload_ms())
        res = run_simulation(cfg)
        with tempfile.TemporaryDirectory() as tmp:
            write_outputs(cfg, res, Path(tmp), plot=False)
        loop_rtf.append(res.summary["realtime_factor"])
        with_rec.append(res.summary["realtime_factor_with_recording"])
    return {
        "cpu": cpu,
        "runs": runs,
        "simulated_s": res.summary["simulated_s"],
        "realtime_factor_loop": loop_rtf,
        "realtime_factor_with_recording": with_rec,
        "median_loop": statistics.median(loop_rtf),
        "median_with_recording": statistics.median(with_rec),
        "reference_workload_ms": ref_ms,
        "goal": 200.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    r = measure(args.runs, args.cpu)
    print(f"simulate: 20 s experiment, {args.runs} runs on cpu {args.cpu}")
    print("  loop real-time factor:   " + ", ".join(f"{x:.0f}x" for x in r["realtime_factor_loop"]))
    print(
        "  with recording written:  "
        + ", ".join(f"{x:.0f}x" for x in r["realtime_factor_with_recording"])
    )
    print(
        "  host reference workload: "
        + ", ".join(f"{x:.1f}" for x in r["reference_workload_ms"])
        + " ms (same core, just before each run; lower = faster host)"
    )
    ok = r["median_loop"] >= 200.0
    print(
        f"  median {r['median_loop']:.0f}x loop, {r['median_with_recording']:.0f}x with "
        f"recording (goal >= 200x): {'met' if ok else 'NOT met'}"
    )
    write_json(args.json, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
