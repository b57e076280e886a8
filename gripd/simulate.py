"""`gripd simulate`: the paper's experiment in virtual time, through the real code paths.

The simulated driver runs in lock-step: every tick advances the plant by
exactly one period, and nothing waits.  Supervisor, safety, controllers,
sequence and ring are the ones `gripd run` uses.  The first ``VERIFY_TICKS``
ticks (negative time) verify the sensors, as the daemon does; the grasp
sequence starts at t = 0.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gripd.commands import Request
from gripd.config import Config, dump
from gripd.control.report import gains_report
from gripd.drivers.base import Driver
from gripd.drivers.sim import SimDriver
from gripd.errors import OutputError
from gripd.loop import ControlLoop
from gripd.metrics import grasp_metrics
from gripd.recording import RecordingWriter
from gripd.ring import TickRing
from gripd.supervisor import Mode, Supervisor

VERIFY_TICKS = 10


@dataclass
class SimulationResult:
    rows: np.ndarray
    events: list[dict[str, Any]]
    summary: dict[str, Any]
    driver: SimDriver


def prepare_out_dir(out: str | os.PathLike[str]) -> Path:
    """Create the output folder (parents too) and check it is writable."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutputError(f"output path {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output directory {path}: {exc.strerror or exc}") from None
    if not path.is_dir():
        raise OutputError(f"output path {path} is not a directory")
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"output directory {path} is not writable")
    return path


def supervise(
    cfg: Config, driver: Driver, ring_ticks: int
) -> tuple[Supervisor, TickRing, list[dict[str, Any]]]:
    """A supervisor as `gripd simulate` runs it: an in-memory ring, its events as dicts."""
    ring = TickRing.in_memory(ring_ticks)
    events: list[dict[str, Any]] = []
    sup = Supervisor(
        cfg,
        driver,
        ring,
        verify_ticks=VERIFY_TICKS,
        on_event=events.append,
    )
    return sup, ring, events


def start_cycle(sup: Supervisor) -> None:
    """Queue what starts the paper's cycle once the sensors are verified."""
    sup.commands.put(Request("activate"))
    sup.commands.put(Request("grasp"))


def run_simulation(
    cfg: Config,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run the grasp-and-move cycle until DONE, a fault, or ``sequence.end_s``."""
    period = cfg.rig.period_s
    n_ticks = round(cfg.sequence.end_s / period) + 1
    driver = SimDriver(cfg)
    driver.open()
    sup, ring, events = supervise(cfg, driver, n_ticks + VERIFY_TICKS + 8)
    loop = ControlLoop(sup, cfg.loop, period, virtual=True)
    total = n_ticks + VERIFY_TICKS
    done = 0
    if progress is not None:
        loop.every(250, lambda k: progress(done + k, total))
    wall = 0.0
    try:
        # until the sensors are verified, then the cycle's commands (taken by the next
        # tick), then the rest: two runs, so no hook looks at the mode after every tick
        loop.run(max_ticks=total, until=lambda s: s.mode is Mode.INACTIVE, start_tick=-VERIFY_TICKS)
        done, wall = loop.ticks_run, loop.run_wall_s
        if sup.mode is Mode.INACTIVE:
            start_cycle(sup)
            loop.run(max_ticks=total - done, start_tick=done - VERIFY_TICKS)
            wall += loop.run_wall_s
    finally:
        driver.close()
    rows, _, _ = ring.read_since(0)
    rig = driver.rig
    summary = grasp_metrics(rows, events, period, cfg.sequence.grasp_torque_nm)
    first_tick = (
        (rig.first_contact_tick - VERIFY_TICKS) if rig.first_contact_tick is not None else None
    )
    impact_tick = summary.get("impact_tick")
    summary.update(
        true_first_contact_s=(first_tick * period) if first_tick is not None else None,
        true_first_contact_tick=first_tick,
        impact_detect_delay_ticks=(impact_tick - first_tick)
        if (impact_tick is not None and first_tick is not None)
        else None,
        released=bool(summary["completed"] and not rig.in_contact),
        in_contact_at_end=rig.in_contact,
        ticks=len(rows),
        simulated_s=float(len(rows) * period),
        wall_s=wall,
        realtime_factor=float(len(rows) * period / wall) if wall > 0 else math.inf,
        controller=cfg.controller.kind,
        discretisation=cfg.controller.discretisation,
        faults=sup.faults.active,
        final_mode=sup.mode.name.lower(),
        event_substep_ticks=rig.event_substep_ticks,
        substeps_per_tick=rig.substeps,
    )
    return SimulationResult(rows, events, summary, driver)


#: summary keys that time the run (they differ between two runs of the same trial)
TIMING_KEYS = frozenset({"wall_s", "realtime_factor"})


def _trial(cfg: Config) -> dict[str, Any]:
    return run_simulation(cfg).summary


def run_batch(configs: Sequence[Config], workers: int | None = None) -> list[dict[str, Any]]:
    """The cycle of each config, on ``workers`` processes (default: one per usable CPU).

    Each summary is the one :func:`run_simulation` gives for that config (same seed,
    same figures; only ``TIMING_KEYS`` time the run), in the order of ``configs``.
    """
    n = workers if workers is not None else len(os.sched_getaffinity(0))
    if n <= 1 or len(configs) <= 1:
        return [_trial(c) for c in configs]
    # fork: the workers start with gripd imported (a spawned one pays ~0.5 s of imports)
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(n, len(configs)), mp_context=ctx) as pool:
        return list(pool.map(_trial, configs, chunksize=max(1, len(configs) // (4 * n))))


def write_outputs(
    cfg: Config, result: SimulationResult, out_dir: Path, *, plot: bool = True
) -> dict[str, Path]:
    """recording.mcap, summary.json and fig8.png in ``out_dir``."""
    paths = {
        "recording": out_dir / "recording.mcap",
        "summary": out_dir / "summary.json",
        "plot": out_dir / "fig8.png",
    }
    t0 = time.perf_counter()
    rec = RecordingWriter(
        paths["recording"],
        start_ns=time.time_ns(),
        period_s=cfg.rig.period_s,
        config=cfg.model_dump(mode="json"),
        gains=gains_report(cfg),
    )
    try:
        rec.add_rows(result.rows)
        for ev in result.events:
            rec.add_event_record(ev)
        rec.add_metadata("summary", _jsonable(result.summary))
    finally:
        rec.close()
    result.summary["recording_write_s"] = time.perf_counter() - t0
    sim_and_write = result.summary["wall_s"] + result.summary["recording_write_s"]
    result.summary["realtime_factor_with_recording"] = result.summary["simulated_s"] / sim_and_write
    try:
        paths["summary"].write_text(
            json.dumps(_jsonable(result.summary), indent=2) + "\n", encoding="utf-8"
        )
    except OSError as exc:
        raise OutputError(f"cannot write {paths['summary']}: {exc.strerror or exc}") from None
    if plot:
        from gripd.plot import fig8

        fig8(
            result.rows,
            result.events,
            paths["plot"],
            title=f"gripd simulate: {cfg.rig.name} ({cfg.controller.kind})",
        )
    else:
        del paths["plot"]
    (out_dir / "config.yaml").write_text(dump(cfg), encoding="utf-8")
    return paths


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [fix(x) for x in v]
        if isinstance(v, np.generic):
            return v.item()
        return v

    return fix(d)  # type: ignore[no-any-return]
