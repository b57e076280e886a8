"""`gripd simulate`'s real-time factor, old and new side by side, and batch throughput.

    python -m tests.bench.sim_rtf [--runs 5] [--baseline REV] [--batch 40]

Each round runs the paper's 20 s experiment (the code path of `gripd simulate`) in
fresh processes pinned to one CPU, one after the other:

* **old**: the tree at ``--baseline`` (default: main when issue 12 started), taken
  out of git into ``build/bench/`` (no install: a package tree of links, run with
  this venv);
* **new**: this tree as installed (its control-thread modules compiled by mypyc
  when the build could, see setup.py);
* **pure**: this tree with ``GRIPD_PURE_PYTHON=1`` (the fallback without a compiler).

Each process times a fixed pure-Python reference workload just before its run, so a
slow run with a slow reference is the host, and the ratio new/old is measured under
the same conditions.  Then ``--batch`` cycles (seeds 1..N) go through
:func:`gripd.simulate.run_batch` on every CPU: cycles per minute, with the
reference.  The host is a shared VM whose speed drifts by 2x minute to minute:
compare figures from one run only.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tests.bench.common import write_json

REPO = Path(__file__).resolve().parents[2]
#: main when issue 12 started: the speed every figure here is compared with
BASELINE = "532831a"


def reference_workload_ms() -> float:
    """A fixed pure-Python workload (best of 3, ms): how fast this host runs Python now."""
    import math
    import time

    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        x = 0.0
        for i in range(200_000):
            x = 0.999 * x + abs(math.sin(i * 1e-3))
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


#: run in a child: the reference workload (the function above, its source), then one
#: simulation; prints JSON
CHILD = (
    inspect.getsource(reference_workload_ms)
    + r"""
import json, sys
import gripd
from gripd import config
from gripd.simulate import run_simulation
r = reference_workload_ms()
s = run_simulation(config.load(sys.argv[1])).summary
print(json.dumps({"ref_ms": r, "rtf": s["realtime_factor"], "file": gripd.__file__,
                  "compiled": getattr(gripd, "compiled", lambda: False)(),
                  "arm_max_abs_error_rad": s["arm_max_abs_error_rad"]}))
"""
)


def baseline_tree(rev: str) -> Path:
    """``rev`` of this repository as an importable package tree under build/bench."""
    root = REPO / "build" / "bench" / f"baseline-{rev}"
    pkg = root / "pkg"
    if (pkg / "gripd" / "__init__.py").exists():
        return pkg
    shutil.rmtree(root, ignore_errors=True)
    src = root / "src"
    src.mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", rev], capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    (pkg / "gripd").mkdir(parents=True)
    for f in (src / "gripd").iterdir():
        (pkg / "gripd" / f.name).symlink_to(f)
    (pkg / "gripd" / "drivers").symlink_to(src / "drivers")
    (pkg / "gripd" / "sim").symlink_to(src / "sim")
    return pkg


def child(kind: str, cpu: int, pkg: Path | None) -> dict[str, Any]:
    env = dict(os.environ)
    env.pop("GRIPD_PURE_PYTHON", None)
    if kind == "old":
        assert pkg is not None
        env["PYTHONPATH"] = str(pkg)
    elif kind == "pure":
        env["GRIPD_PURE_PYTHON"] = "1"
    cmd = ["taskset", "-c", str(cpu), sys.executable, "-c", CHILD]
    # each tree runs its own paper.yaml (the old schema knows none of the new keys)
    cmd.append(str((pkg.parent / "src" if kind == "old" and pkg else REPO) / "configs/paper.yaml"))
    # not from the repository: `-c` puts the working directory first on sys.path
    cwd = REPO / "build" / "bench"
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"{kind}: {r.stderr[-1500:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    if kind == "old" and not out["file"].startswith(str(pkg)):
        raise RuntimeError(f"the baseline imported {out['file']}, not the baseline tree")
    return out


def batch(n: int) -> dict[str, Any]:
    from gripd import config
    from gripd.simulate import run_batch

    base = REPO / "configs" / "paper.yaml"
    cfgs = [config.load(base, [f"sim.seed={seed}"]) for seed in range(1, n + 1)]
    t0 = time.perf_counter()
    summaries = run_batch(cfgs)
    wall = time.perf_counter() - t0
    done = sum(1 for s in summaries if s["completed"])
    return {
        "cycles": n,
        "completed": done,
        "wall_s": wall,
        "cycles_per_minute": 60.0 * n / wall,
        "workers": len(os.sched_getaffinity(0)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--batch", type=int, default=40)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    pkg = baseline_tree(args.baseline)
    rounds: dict[str, list[dict[str, Any]]] = {"old": [], "new": [], "pure": []}
    for _ in range(args.runs):
        for kind, done in rounds.items():
            done.append(child(kind, args.cpu, pkg))
    print(f"simulate: the 20 s experiment, {args.runs} rounds on cpu {args.cpu}")
    print(f"  {'':6} {'real-time factor per run':<40} reference workload (ms, lower = faster)")
    med = {}
    for kind, runs in rounds.items():
        rtf = [r["rtf"] for r in runs]
        med[kind] = statistics.median(rtf)
        label = {"old": f"old ({args.baseline})", "new": "new", "pure": "pure"}[kind]
        if kind == "new":
            label += " (compiled)" if runs[0]["compiled"] else " (NOT compiled)"
        print(
            f"  {label:<22} "
            + ", ".join(f"{x:.0f}x" for x in rtf)
            + "   ref "
            + ", ".join(f"{r['ref_ms']:.0f}" for r in runs)
        )
    ratio = [n["rtf"] / o["rtf"] for n, o in zip(rounds["new"], rounds["old"], strict=True)]
    print(
        f"  median: old {med['old']:.0f}x, new {med['new']:.0f}x, pure {med['pure']:.0f}x; "
        f"new/old per round {', '.join(f'{x:.1f}' for x in ratio)} "
        f"(median {statistics.median(ratio):.1f}, goal >= 5)"
    )
    b = batch(args.batch) if args.batch else None
    if b is not None:
        print(
            f"batch: {b['cycles']} cycles ({b['completed']} completed) on {b['workers']} "
            f"processes in {b['wall_s']:.1f} s: {b['cycles_per_minute']:.0f} cycles/min "
            "(goal >= 1000)"
        )
    write_json(
        args.json,
        {
            "baseline": args.baseline,
            "rounds": rounds,
            "median_rtf": med,
            "new_over_old": ratio,
            "batch": b,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
