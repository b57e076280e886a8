"""Where the control thread's tick goes on the simulated rig, stage by stage, in one process.

    python -m tests.bench.tick_split [--ticks 10000] [--rounds 3] [--priority 80] [--json PATH]

A supervisor on the sim driver as `gripd run` builds it (configs/sim.yaml, the tick
ring and the command queue in one buffer as in shared memory, the grasp cycle
running), ticked at the loop's 2 ms with its sleep-then-spin, pinned to the last CPU
(SCHED_FIFO when ``--priority`` is allowed).  Each tick is timed in the supervisor's
stages, called as ``Supervisor.tick`` calls them (``perf_counter_ns`` between them):

* ``pre``: the e-stop flag, the fault registry's due repeats, the command queue's check;
* ``read``: ``driver.read`` (the plant's step and the readings);
* ``check``: the safety checks and the lifecycle on that reading;
* ``control``: the sequence, the controllers, tare/recovery, ``driver.write``;
* ``record``: the row into the tick ring.

``read`` and ``check`` split ``_read_and_check`` by a driver in Python around the
sim driver that times its ``read``, so their sum costs more than the unsplit stage
(and every stage pays the bench's own interpreted calls).  The ticks before the
cycle starts (sensor verification) are not counted.

Then the whole ``Supervisor.tick``, ``--rounds`` times, three ways interleaved:
run by gripd's ``ControlLoop`` (its compute histogram: tests.bench.loop_latency's
``compute``, here in-process and without the I/O process); paced the same by this
bench; and paced with a second supervisor on its own plant ticked 50 µs before each
deadline (its code warm, its data not: what share of the paced tick is the caches
the host's other processes took during the sleep).  Last, back to back (no sleep
between ticks: warm caches).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gripd import config
from gripd.commands import Request
from gripd.drivers.base import Command, Driver, Measurement
from gripd.drivers.sim import SimDriver
from gripd.ipc import Channels, Layout, ShmCommandQueue
from gripd.loop import ControlLoop, _wait_until
from gripd.supervisor import Mode, Supervisor
from tests.bench.common import write_json

REPO = Path(__file__).resolve().parents[2]
_ns = time.perf_counter_ns
STAGES = ("pre", "read", "check", "control", "record")


class TimedRead(Driver):
    """The sim driver (compiled, closed to subclasses) behind a ``read`` that is timed."""

    kind = "sim"

    def __init__(self, cfg: config.Config) -> None:
        super().__init__(cfg)
        self.inner = SimDriver(cfg)
        self.read_ns = 0

    def open(self) -> None:
        self.inner.open()

    def read(self) -> Measurement:
        t0 = _ns()
        m = self.inner.read()
        self.read_ns = _ns() - t0
        return m

    def write(self, command: Command) -> None:
        self.inner.write(command)

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read(self, meas: Measurement) -> None:
        raise NotImplementedError

    def _write(self, command: Command) -> None:
        raise NotImplementedError


def _supervisor(cfg: config.Config, driver: Driver) -> Supervisor:
    layout = Layout(ticks=cfg.loop.ring_ticks)
    channels = Channels(memoryview(bytearray(layout.size)), layout, init=True)
    driver.open()
    return Supervisor(cfg, driver, channels.ticks, commands=ShmCommandQueue(channels, lambda: None))


def _start(sup: Supervisor, tick: int) -> int:
    """Tick until the sensors are verified, then activate and grasp; the next tick."""
    while sup.mode is not Mode.INACTIVE:
        sup.tick(tick)
        tick += 1
    for verb in ("activate", "grasp"):
        reply = sup.apply(Request(verb))
        assert reply is not None and reply["ok"], reply
    return tick


def split(cfg: config.Config, ticks: int, period_s: float, spin_s: float) -> dict[str, Any]:
    driver = TimedRead(cfg)
    sup = _supervisor(cfg, driver)
    k = _start(sup, 0)
    out = np.zeros((ticks, len(STAGES)), dtype=np.int64)
    clock = time.perf_counter
    ring = sup.ring
    assert ring is not None
    deadline = clock() + period_s
    for i in range(ticks):
        _wait_until(deadline, spin_s, clock, time.sleep)
        t0 = _ns()
        t = k * sup.period_s
        sup.t_s = t
        sup.tick_index = k
        if sup.faults.pending:
            sup.faults.tell_due(t)
        if sup._has_pending():
            sup._take_commands()
        t1 = _ns()
        m = sup._read_and_check(k)
        t2 = _ns()
        sup._control(t, m)
        t3 = _ns()
        sup._record(ring, k, t, m, 0.0, 0.0, False)
        t4 = _ns()
        out[i] = (t1 - t0, driver.read_ns, t2 - t1 - driver.read_ns, t3 - t2, t4 - t3)
        k += 1
        deadline += period_s
    return {name: _pct(out[:, j]) for j, name in enumerate(STAGES)} | {
        "sum": _pct(out.sum(axis=1)),
        "completed_step": int(sup.sequence.step) if sup.sequence is not None else None,
    }


def in_loop(cfg: config.Config, ticks: int) -> dict[str, Any]:
    """The whole tick in gripd's own loop (its compute histogram, 1 µs bins)."""
    sup = _supervisor(cfg, SimDriver(cfg))
    _start(sup, 0)
    loop = ControlLoop(sup, cfg.loop, cfg.wall_period_s)
    loop.run(max_ticks=ticks)
    c = loop.compute.summary()
    return {"p50_us": c["p50_us"], "p99_us": c["p99_us"], "mean_us": c["mean_us"]}


def warmed(cfg: config.Config, ticks: int, twin: bool) -> dict[str, Any]:
    """The whole tick paced as the loop paces it; with ``twin``, a second supervisor on its
    own plant (the same cycle) ticks 50 µs before each deadline, inside the spin: the
    tick's code is then warm in the caches, its data not (the experiment that shows what
    share of the paced tick is the caches the host's other processes took meanwhile)."""
    period, spin = cfg.wall_period_s, cfg.loop.spin_s
    sup = _supervisor(cfg, SimDriver(cfg))
    k = _start(sup, 0)
    other = _supervisor(cfg, SimDriver(cfg))
    k_other = _start(other, 0)
    out = np.zeros(ticks, dtype=np.int64)
    clock = time.perf_counter
    tick = sup.tick
    deadline = clock() + period
    for i in range(ticks):
        if twin:
            _wait_until(deadline - 5e-5, spin, clock, time.sleep)
            other.tick(k_other)
            k_other += 1
        _wait_until(deadline, spin, clock, time.sleep)
        deadline += period
        t0 = _ns()
        tick(k)
        out[i] = _ns() - t0
        k += 1
    return _pct(out)


def back_to_back(cfg: config.Config, ticks: int) -> dict[str, Any]:
    """The whole tick with nothing between ticks: warm caches."""
    sup = _supervisor(cfg, SimDriver(cfg))
    k = _start(sup, 0)
    out = np.zeros(ticks, dtype=np.int64)
    tick = sup.tick
    for i in range(ticks):
        t0 = _ns()
        tick(k)
        out[i] = _ns() - t0
        k += 1
    return _pct(out)


def _pct(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    cfg = config.load(REPO / "configs/sim.yaml")
    os.sched_setaffinity(0, {args.cpu})
    fifo = "SCHED_OTHER"
    if args.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            fifo = f"SCHED_FIFO {args.priority}"
        except OSError as exc:
            fifo = f"SCHED_OTHER (FIFO refused: {exc.strerror})"
    import gripd

    period, spin = cfg.wall_period_s, cfg.loop.spin_s
    s = split(cfg, args.ticks, period, spin)
    rounds: dict[str, list[dict[str, Any]]] = {"ControlLoop": [], "paced": [], "twin": []}
    for _ in range(args.rounds):  # interleaved: the host's drift hits all alike
        rounds["ControlLoop"].append(in_loop(cfg, args.ticks))
        rounds["paced"].append(warmed(cfg, args.ticks, twin=False))
        rounds["twin"].append(warmed(cfg, args.ticks, twin=True))
    warm = back_to_back(cfg, args.ticks)
    print(
        f"tick split on the sim driver, {args.ticks} ticks of the grasp cycle at "
        f"{period * 1e3:g} ms, cpu {args.cpu}, {fifo}, compiled: {gripd.compiled()}"
    )
    print(f"  {'stage (µs)':<24} {'p50':>7} {'p99':>7} {'mean':>7}")
    for name in (*STAGES, "sum"):
        r = s[name]
        print(f"  {name:<24} {r['p50_us']:7.2f} {r['p99_us']:7.2f} {r['mean_us']:7.2f}")
    r = warm
    print(f"  {'tick, back to back':<24} {r['p50_us']:7.2f} {r['p99_us']:7.2f} {r['mean_us']:7.2f}")
    print(f"  the whole tick, {args.rounds} interleaved rounds (µs, p50/p99 per round):")
    labels = {
        "ControlLoop": "in ControlLoop",
        "paced": "paced, plain",
        "twin": "paced, code warm",
    }
    for name, runs in rounds.items():
        print(
            f"    {labels[name]:<20} "
            + "  ".join(f"{x['p50_us']:.0f}/{x['p99_us']:.0f}" for x in runs)
        )
    write_json(args.json, {"split": s, "loop": rounds, "back_to_back": warm, "sched": fifo})
    return 0


if __name__ == "__main__":
    sys.exit(main())
