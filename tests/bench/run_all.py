"""`make bench`: every benchmark in turn, figures printed, JSON kept under build/bench/.

    python -m tests.bench.run_all [--quick] [--only NAME ...]

Last, issue 12's figures of this run in one table (tests.bench.summary): old and
new real-time factors with their reference workloads, the control thread's compute
p50/p99 with the same run's cyclictest, batch cycles per minute.

--quick shortens the timed runs (for a smoke test); the figures in the
issue notes come from the full run.
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import time
from pathlib import Path

from tests.bench.summary import summary

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "build" / "bench"

#: (module, arguments for a full run, arguments for --quick)
BENCHES: list[tuple[str, list[str], list[str]]] = [
    ("tests.bench.sim_rtf", ["--runs", "5", "--batch", "200"], ["--runs", "2"]),
    ("tests.bench.robustness", [], []),
    ("tests.bench.loop_latency", ["--duration", "60"], ["--duration", "10"]),
    ("tests.bench.shutdown", ["--runs", "30"], ["--runs", "3", "--fuzz-steps", "10"]),
    ("tests.bench.zenoh_api", ["--duration", "60"], ["--duration", "10"]),
    ("tests.bench.recording_rate", [], ["--rows", "50000"]),
    ("tests.bench.blackbox", ["--runs", "3"], ["--runs", "1", "--files", "3"]),
    ("tests.bench.recover", [], ["--runs", "10"]),
    ("tests.bench.fleet", ["--duration", "30"], ["--duration", "10"]),
    ("tests.bench.zenoh_shm", [], ["--queries", "300"]),
    ("tests.bench.api_soak", ["--duration", "600"], ["--duration", "30"]),
    ("tests.bench.can_roundtrip", [], ["--quick"]),
    ("tests.bench.hil_realtime", [], ["--quick"]),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", action="append", default=[], help="run only these (module tail)")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    failed = []
    started = time.time()
    for module, full, quick in BENCHES:
        name = module.rsplit(".", 1)[-1]
        if args.only and name not in args.only:
            continue
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            print(f"\n=== {name}: not available ({exc})")
            failed.append(name)
            continue
        print(f"\n=== {name}", flush=True)
        t0 = time.monotonic()
        cmd = [
            sys.executable,
            "-m",
            module,
            *(quick if args.quick else full),
            "--json",
            str(OUT / f"{name}.json"),
        ]
        (OUT / f"{name}.json").unlink(missing_ok=True)  # a failed run leaves none
        rc = subprocess.call(cmd, cwd=REPO)
        print(f"=== {name}: exit {rc} in {time.monotonic() - t0:.0f} s", flush=True)
        if rc != 0:
            failed.append(name)
    lines, missing = summary(OUT, since=started)
    print("\n" + "\n".join(lines))
    if missing:
        print(f"  (not in this run: {', '.join(missing)})")
    if failed:
        print(f"\nbenchmarks that failed or are missing: {', '.join(failed)}")
        return 1
    print(f"\nall benchmarks ran; JSON in {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
