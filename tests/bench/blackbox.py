"""What the black box (gripd/blackbox.py) costs, and that the control thread does not pay.

    python -m tests.bench.blackbox [--runs 2] [--json PATH]

In process, at the defaults (5 s before, 1 s after, 2 ms ticks), against references
measured in the same run:

* the pump's share: ``BlackBox.add_rows`` per batch of 25 ticks (what the I/O worker
  hands it on every pass) next to the recording's ``RecordingWriter.add_rows`` of the
  same batch;
* one file: built in memory (3001 rows, the window's events) and written (one write,
  fsync, rename) on the writer thread, its size;
* what that writer thread does to the pump's thread (same process, one GIL): how late a
  thread that sleeps 1 ms at a time wakes while a file is built, against the same
  thread with nothing else running, and while the file is built in one piece (the
  writer given every row at once, as before ``blackbox._SLICE``).

On real `gripd run` processes (sim rig, recording on, a bridge fault at 4 s and a
second fault 0.4 s later, so one episode and one file): the black box on
(`recording.blackbox_s: 5`) and off (`0`), alternately, ``--runs`` of each.  Printed:
the control loop's wake-up latency and compute time (p99, max) and its overruns over
the whole run, and over the 0.5 s after the window's last tick (when the file is
built and written) from the recording's rows.
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gripd import blackbox
from gripd.blackbox import WRITTEN, BlackBox
from gripd.files import write_whole
from gripd.recording import RecordingWriter, read_recording
from gripd.ring import TICK_DTYPE
from tests.bench.common import write_json

REPO = Path(__file__).resolve().parents[2]
PERIOD_S = 0.002
BATCH = 25
FAULT_S = 4.0
AFTER_S = 1.0


def _rows(first: int, n: int) -> np.ndarray:
    rows = np.zeros(n, dtype=TICK_DTYPE)
    rows["tick"] = np.arange(first, first + n)
    rows["t_s"] = rows["tick"] * PERIOD_S
    rng = np.random.default_rng(first)
    for name in ("arm_position_rad", "arm_reference_rad", "torque_nm", "arm_voltage_v"):
        rows[name] = rng.standard_normal(n)
    return rows


def _fault(tick: int) -> dict[str, Any]:
    t = tick * PERIOD_S
    data = {"code": "estop", "level": "fault", "message": "bench", "what": "raised"}
    data |= {"count": 1, "first_s": t, "last_s": t, "active": True}
    return {"seq": 1, "t_s": t, "kind": "fault", "name": "estop", "detail": "bench", "data": data}


def _pct(a: list[float] | np.ndarray) -> dict[str, float]:
    x = np.asarray(a) * 1e6
    return {
        "p50_us": float(np.percentile(x, 50)),
        "p99_us": float(np.percentile(x, 99)),
        "max_us": float(x.max()),
    }


def _box(folder: Path) -> BlackBox:
    return BlackBox(
        folder, before_s=5.0, after_s=AFTER_S, period_s=PERIOD_S, start_ns=time.time_ns()
    )


def pump_share(tmp: Path, batches: int = 4000) -> dict[str, Any]:
    """add_rows per batch: the black box's ring vs the recording's writer."""
    box = _box(tmp / "pump")
    w = RecordingWriter(tmp / "ref.mcap", start_ns=time.time_ns(), period_s=PERIOD_S)
    ours, ref = [], []
    for i in range(batches):
        rows = _rows(i * BATCH, BATCH)
        t0 = time.perf_counter()
        box.add_rows(rows)
        t1 = time.perf_counter()
        w.add_rows(rows)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        ref.append(t2 - t1)
    w.close()
    return {"blackbox_add_rows": _pct(ours), "recording_add_rows": _pct(ref)}


def _sleeper(stop: threading.Event, lates: list[float]) -> None:
    while not stop.is_set():
        t0 = time.perf_counter()
        time.sleep(0.001)
        lates.append(time.perf_counter() - t0 - 0.001)


def _watched(fn: Callable[[], Any], lates: list[float]) -> Any:
    """``fn()`` while a 1 ms sleeper thread notes how late it wakes."""
    stop = threading.Event()
    t = threading.Thread(target=_sleeper, args=(stop, lates))
    t.start()
    try:
        return fn()
    finally:
        stop.set()
        t.join()


def one_file(tmp: Path, runs: int) -> dict[str, Any]:
    """Build and write one default-sized file ``runs`` times (in slices, and in one
    piece for reference); a 1 ms sleeper thread's lateness meanwhile, and alone."""
    built, written, sizes = [], [], []
    idle: list[float] = []
    busy: list[float] = []
    whole: list[float] = []
    for k in range(runs):
        _watched(lambda: time.sleep(0.05), idle)
        box = _box(tmp / f"file-{k}")
        fault = 10_000
        ticks = _rows(fault - 2600, 3101)
        box.add_rows(ticks[:2600])
        box.on_event(_fault(fault))
        box.add_rows(ticks[2600:])
        # what the writer thread does (BlackBox._write), timed in its two parts
        (ep,) = box._open
        events = [ev for _, ev in box._events]
        rows = np.concatenate(ep.chunks)
        t0 = time.perf_counter()
        data = _watched(functools.partial(box._encode, ep.path, rows, events, {}), busy)
        t1 = time.perf_counter()
        write_whole(ep.path, data, sync=True)
        t2 = time.perf_counter()
        built.append(t1 - t0)
        written.append(t2 - t1)
        sizes.append(len(data))
        assert len(read_recording(ep.path).rows) == len(rows) == 3001
        slice_, blackbox._SLICE = blackbox._SLICE, len(rows)
        try:
            _watched(functools.partial(box._encode, ep.path, rows, events, {}), whole)
        finally:
            blackbox._SLICE = slice_
    return {
        "rows": 3001,
        "build": _pct(built),
        "write_fsync": _pct(written),
        "kb": float(np.mean(sizes)) / 1e3,
        "sleeper_late_idle": _pct(idle),
        "sleeper_late_while_building": _pct(busy),
        "sleeper_late_one_piece": _pct(whole),
    }


def _daemon(tmp: Path, blackbox_s: float) -> dict[str, Any]:
    out = tmp / "out"
    stats = tmp / "stats.json"
    cmd = [
        sys.executable, "-m", "gripd.cli", "run", "--config", str(REPO / "configs/sim.yaml"),
        "--duration", str(FAULT_S + AFTER_S + 3.0), "--out", str(out),
        "--stats-json", str(stats), "--no-status",
        "--set", f"recording.blackbox_s={blackbox_s}",
        "--set", "driver.faults.bridge_fault=open",
        "--set", f"driver.faults.bridge_fault_after_s={FAULT_S}",
        "--set", f"driver.faults.write_fail_after_s={FAULT_S + 0.4}",
    ]  # fmt: skip
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"gripd run failed ({r.returncode}): {r.stderr[-2000:]}")
    loop = json.loads(stats.read_text())["loop"]
    rec = read_recording(out / "recording.mcap")
    files = sorted((out / "blackbox").glob("*.mcap")) if blackbox_s else []
    assert len(files) == (1 if blackbox_s else 0), files
    assert any(e["name"] == WRITTEN for e in rec.events) == bool(blackbox_s)
    t = rec.rows["t_s"]
    sel = rec.rows[(t > FAULT_S + AFTER_S) & (t <= FAULT_S + AFTER_S + 0.5)]
    return {
        "wake_p99_us": loop["wake_latency"]["p99_us"],
        "wake_max_us": loop["wake_latency"]["max_us"],
        "compute_p99_us": loop["compute"]["p99_us"],
        "compute_max_us": loop["compute"]["max_us"],
        "overruns": loop["overruns"],
        "ticks": loop["ticks"],
        "rows": len(rec.rows),
        "write_window": {
            "ticks": len(sel),
            "wake": _pct(sel["wake_latency_s"]),
            "compute": _pct(sel["compute_s"]),
        },
    }


def daemons(runs: int) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {"on": [], "off": []}
    for _ in range(runs):
        for name, s in (("on", 5.0), ("off", 0.0)):
            with tempfile.TemporaryDirectory(prefix="gripd-bench-bb-") as tmp:
                out[name].append(_daemon(Path(tmp), s))
    return out


def _line(label: str, p: dict[str, float], note: str = "", scale: float = 1.0) -> None:
    v = [p[k] * scale for k in ("p50_us", "p99_us", "max_us")]
    print(f"  {label:<20} p50 {v[0]:7.1f}  p99 {v[1]:7.1f}  max {v[2]:8.1f}  {note}".rstrip())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="daemon runs of each (on, off)")
    ap.add_argument("--files", type=int, default=10, help="files built in process")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="gripd-bench-bb-") as tmp:
        share = pump_share(Path(tmp))
        f = one_file(Path(tmp), args.files)
    res: dict[str, Any] = {"pump": share, "file": f}
    print(f"the pump's share, per batch of {BATCH} ticks (µs):")
    _line("black box add_rows", share["blackbox_add_rows"])
    _line("recording add_rows", share["recording_add_rows"], "(reference)")
    print(f"one file, {f['rows']} rows, {f['kb']:.0f} kB, {args.files} times (ms):")
    _line("built in memory", f["build"], scale=1e-3)
    _line("write+fsync+rename", f["write_fsync"], scale=1e-3)
    print("a 1 ms sleeper thread in the same process, how late it wakes (µs):")
    _line("alone", f["sleeper_late_idle"])
    _line("while a file builds", f["sleeper_late_while_building"])
    _line(
        "... in one piece",
        f["sleeper_late_one_piece"],
        f"(reference: {blackbox.__name__}._SLICE = all)",
    )
    if args.runs:
        d = daemons(args.runs)
        res["daemons"] = d
        print(
            f"\ngripd run, a fault at {FAULT_S:g} s, {args.runs} runs each, alternately "
            "(µs; 'after' = the 0.5 s after the window, while the file is written):"
        )
        print(
            f"  {'black box':<10} {'wake p99':>9} {'max':>7} {'compute p99':>12} {'max':>7} "
            f"{'overruns':>9} {'after: wake p99':>16} {'max':>7} {'compute p99':>12} {'max':>7}"
        )
        for name in ("on", "off"):
            for r in d[name]:
                ww = r["write_window"]
                print(
                    f"  {name:<10} {r['wake_p99_us']:9.0f} {r['wake_max_us']:7.0f} "
                    f"{r['compute_p99_us']:12.0f} {r['compute_max_us']:7.0f} {r['overruns']:9d} "
                    f"{ww['wake']['p99_us']:16.0f} {ww['wake']['max_us']:7.0f} "
                    f"{ww['compute']['p99_us']:12.0f} {ww['compute']['max_us']:7.0f}"
                )
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
