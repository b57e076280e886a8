"""Compare two HIL runs' recordings tick by tick.

    python -m tests.hil.compare DIR_A DIR_B     # e.g. two copies of build/hil-out

For every scenario folder that both hold (``<scenario>/out/*.mcap``) the tick rows
must be equal bit for bit in every column but the two wall-clock ones
(:data:`WALL_COLUMNS`: how long the tick waited for the boards, and its compute
time), and the events (time, kind, name, detail) equal but those the I/O side announces
when it has written a file (:data:`WALL_EVENTS`: when that is, and the file's name, are
wall-clock).  Scenarios whose end is a
wall-clock moment by design (``kill_*``: a process is killed when a frame shows on
the bus) are left out, and those where an outside client's command arrives when it
arrives (``bus_fault``'s `gripctl reset`: the scenario's ``client_moment``, which its
folder's ``client_moment.txt`` names) are compared up to the first of the two runs'
moments.  Prints one line per scenario; exit 1 on any
difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from gripd import blackbox
from gripd.recording import Recording, read_recording
from gripd.ring import FIELD_NAMES
from tests.hil.lanes import CLIENT_MOMENT

#: the columns that are wall-clock measurements, not plant or control values
WALL_COLUMNS = ("wake_latency_s", "compute_s")
COMPARED = tuple(name for name in FIELD_NAMES if name not in WALL_COLUMNS)
#: events whose tick and detail are wall-clock: the black box's file, written by the I/O
#: side after the episode and announced through the control thread's next tick
WALL_EVENTS = frozenset({blackbox.WRITTEN, blackbox.FAILED})


def until(r: Recording, t_s: float) -> Recording:
    """The recording's ticks and events before control time ``t_s``."""
    return dataclasses.replace(
        r,
        rows=r.rows[r.rows["t_s"] < t_s],
        events=[e for e in r.events if e.get("t_s", 0.0) < t_s],
    )


def moment(r: Recording, name: str) -> float:
    """Control time of the first event ``name`` (infinity without one)."""
    return min((float(e["t_s"]) for e in r.events if e.get("name") == name), default=np.inf)


def differences(a: Recording, b: Recording) -> list[str]:
    """Where two recordings differ (empty when they are the same run tick by tick)."""
    ra, rb = a.rows, b.rows
    out: list[str] = []
    if len(ra) != len(rb):
        out.append(f"{len(ra)} rows against {len(rb)}")
    n = min(len(ra), len(rb))
    for col in COMPARED:
        # bytes, not values: NaN == NaN, and -0.0 != 0.0
        xa = np.ascontiguousarray(ra[col][:n])
        xb = np.ascontiguousarray(rb[col][:n])
        same = (xa.view(np.uint8).reshape(n, -1) == xb.view(np.uint8).reshape(n, -1)).all(axis=1)
        if not same.all():
            i = int(np.argmin(same))
            out.append(
                f"{col}: first differs at tick {ra['tick'][i]}: {xa[i]!r} against {xb[i]!r} "
                f"({int(np.count_nonzero(~same))} rows differ)"
            )
    ea, eb = _events(a), _events(b)
    if ea != eb:
        i = next((j for j, (x, y) in enumerate(zip(ea, eb, strict=False)) if x != y), len(ea))
        out.append(
            f"events differ at #{i}: {ea[i] if i < len(ea) else None} "
            f"against {eb[i] if i < len(eb) else None}"
        )
    return out


def _events(r: Recording) -> list[tuple[object, ...]]:
    return [
        (e.get("t_s"), e.get("kind"), e.get("name"), e.get("detail"))
        for e in r.events
        if e.get("name") not in WALL_EVENTS
    ]


def client_moment(run_dir: Path) -> str | None:
    """The event that marks the tick of the run's client command (lanes.CLIENT_MOMENT),
    None when no client commanded it."""
    try:
        return (run_dir / CLIENT_MOMENT).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        return None


def _recording(run_dir: Path) -> Path | None:
    found = sorted((run_dir / "out").glob("*.mcap"))
    return found[-1] if found else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    names = sorted(
        d.name
        for d in args.a.iterdir()
        if d.is_dir() and not d.name.startswith("kill_") and _recording(d) is not None
    )
    bad = 0
    compared = 0
    for name in names:
        pa, pb = _recording(args.a / name), _recording(args.b / name)
        if pa is None or pb is None:
            print(f"{name}: only in {args.a}")
            bad += 1
            continue
        ra, rb = read_recording(pa), read_recording(pb)
        upto = ""
        client = client_moment(args.a / name)
        if client is not None:
            # a client's command arrives at a wall-clock moment: the same tick by tick before it
            t_s = min(moment(ra, client), moment(rb, client))
            ra, rb = until(ra, t_s), until(rb, t_s)
            upto = f" up to {client} at {t_s:g} s (a client's command)"
        diff = differences(ra, rb)
        compared += 1
        if diff:
            bad += 1
            print(f"{name}: DIFFERENT")
            for line in diff:
                print(f"  {line}")
        else:
            print(f"{name}: identical{upto}, {len(ra.rows)} ticks, {len(ra.events)} events")
    print(
        f"{compared} scenarios compared on {len(COMPARED)} columns "
        f"({', '.join(COMPARED)}) and the events; left out: {', '.join(WALL_COLUMNS)}"
    )
    return 1 if bad or not compared else 0


if __name__ == "__main__":
    sys.exit(main())
