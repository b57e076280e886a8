"""Issue 12's figures of one `make bench` run in one table, from the JSON its benches wrote.

    python -m tests.bench.summary [--dir build/bench]

Reads ``sim_rtf.json`` (old/new real-time factors, each run's reference workload,
batch cycles per minute) and ``loop_latency.json`` (the control thread's compute
per tick on the sim driver, with the same run's cyclictest) and prints them side by
side.  A bench that did not run (or failed) is named as missing; the table is
printed from whatever is there.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def _load(path: Path, since: float) -> Any:
    """The JSON at ``path`` if it was written at or after ``since`` (time.time()), else None."""
    try:
        if path.stat().st_mtime < since:
            return None
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _ints(xs: list[float], fmt: str = "{:.0f}") -> str:
    return ", ".join(fmt.format(x) for x in xs)


def sim_lines(r: dict[str, Any]) -> list[str]:
    rounds = r["rounds"]
    out = [
        f"  gripd simulate, the 20 s paper cycle ({len(rounds['new'])} rounds, one CPU)",
        f"    {'':<24} {'real-time factor':<30} {'reference workload (ms)'}",
    ]
    names = {"old": f"old ({r['baseline']})", "new": "new", "pure": "new, pure Python"}
    for kind in ("old", "new", "pure"):
        runs = rounds.get(kind) or []
        if not runs:
            continue
        rtf = [x["rtf"] for x in runs]
        label = names[kind]
        if kind == "new":
            label += ", compiled" if runs[0].get("compiled") else ", NOT compiled"
        med = f"{statistics.median(rtf):.0f}x ({_ints(rtf)})"
        out.append(f"    {label:<24} {med:<30} {_ints([x['ref_ms'] for x in runs])}")
    ratio = r["new_over_old"]
    out.append(
        f"    new/old per round {_ints(ratio, '{:.1f}')} "
        f"(median {statistics.median(ratio):.1f}; goal >= 5)"
    )
    return out


def latency_lines(runs: list[dict[str, Any]]) -> list[str]:
    w = max(len(r["label"]) for r in runs)
    out = [
        "  control thread's compute per tick, sim driver, 2 ms (goal p99 <= 50 µs at FIFO)",
        f"    {'':<{w}} {'compute µs':>13}   {'cyclictest wake µs':>18}",
        f"    {'':<{w}} {'p50':>6} {'p99':>6}   {'p50':>8} {'p99':>8}",
    ]
    for r in runs:
        comp = r["gripd_loop"]["compute"]
        cyc = r["cyclictest"]
        out.append(
            f"    {r['label']:<{w}} {comp['p50_us']:6.0f} {comp['p99_us']:6.0f}   "
            f"{cyc['p50_us']:8.0f} {cyc['p99_us']:8.0f}"
        )
    return out


def batch_lines(b: dict[str, Any]) -> list[str]:
    return [
        f"  batch: {b['cycles']} paper cycles ({b['completed']} completed) on "
        f"{b['workers']} processes in {b['wall_s']:.1f} s: "
        f"{b['cycles_per_minute']:.0f} cycles/min (goal >= 1000)"
    ]


def summary(folder: Path, since: float = 0.0) -> tuple[list[str], list[str]]:
    """The table's lines, and the benches whose JSON is missing (or older than ``since``)."""
    lines = ["issue 12, this run's figures side by side:"]
    missing = []
    sim = _load(folder / "sim_rtf.json", since)
    if sim is None:
        missing.append("sim_rtf")
    else:
        lines += sim_lines(sim)
    lat = _load(folder / "loop_latency.json", since)
    if lat is None:
        missing.append("loop_latency")
    else:
        lines += latency_lines(lat)
    if sim is not None and sim.get("batch"):
        lines += batch_lines(sim["batch"])
    elif sim is not None:
        lines.append("  batch: not run (--batch 0)")
    return lines, missing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=REPO / "build" / "bench")
    args = ap.parse_args(argv)
    lines, missing = summary(args.dir)
    print("\n".join(lines))
    if missing:
        print(f"  (no figures from {', '.join(missing)}: not run, or failed, in {args.dir})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
