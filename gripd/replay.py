"""`gripd replay`: a recording's measurements through a controller, tick by tick.

The replay runs the real :class:`~gripd.supervisor.Supervisor` (safety, lifecycle,
sequence, impact detector, controllers, missed-reading prediction) with a driver that
reads the recording instead of a rig.  What the controller's state depends on, and
where the replay finds it in the recording:

* the measurements: the tick rows' arm position (on a tick with ``ARM_FRESH``), torque
  (``FINGER_FRESH``) and ``sensor_status``; a tick without a fresh reading repeats the
  last one, as every driver does, and the supervisor extrapolates it again itself;
* a reading sampled before deadlines the loop skipped (a board driver after an
  overrun): the row holds its extrapolation, the ``late_reading`` info event the
  reading and its age;
* the tick indices (an overrun skips some: control time jumps with them) and the
  ``OVERRUN`` flag;
* the commands: each ``command`` event, with its arguments and whether it was taken in
  a tick's first stage (the API's, through the command ring) or between two ticks (a
  loop hook's, such as `gripd run --cycle`'s start);
* what came from outside the control thread: a SIGUSR1 e-stop, the I/O process's
  faults (``io_died``, ``io_stalled``), a driver's read or write failure, and the
  shutdown (its last tick).

With the recording's own config the replay reproduces every recorded voltage to the
last bit (``tests/test_replay.py`` checks it on ``tests/golden/replay-cycle.mcap`` and
on a fresh `gripd run`); with another config the voltages are the what-if ones: what
that controller would have commanded on the same measurements (open loop: the plant
does not answer them).  Streamed setpoints are not recorded (a 500 Hz stream would
flood the events), so a recording with them replays exactly up to the first one.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gripd.commands import Request
from gripd.config import Config
from gripd.drivers.base import Command, Driver, Measurement
from gripd.errors import DriverIOError, GripdError, OutputError
from gripd.files import save_figure
from gripd.recording import Recording
from gripd.ring import Flags, TickRing

#: the tick columns the replay compares (what the controller decides)
COMPARED = (
    "arm_voltage_v",
    "finger_voltage_v",
    "arm_voltage_desired_v",
    "finger_voltage_desired_v",
    "arm_reference_rad",
    "torque_reference_nm",
    "arm_position_rad",
    "mode",
    "step",
)
#: flag bits the controller sets (the rest are measurement and timing)
CONTROL_FLAGS = int(Flags.IP | Flags.FP | Flags.IMPACT | Flags.FAULT | Flags.ESTOP)
_ARM_FRESH, _FINGER_FRESH = int(Flags.ARM_FRESH), int(Flags.FINGER_FRESH)
_OVERRUN = int(Flags.OVERRUN)
_HOMED = int(Flags.HOMED)


class ReplayError(GripdError):
    """The recording cannot be replayed (no config, no command arguments, a split part)."""


class ReplayDriver(Driver):
    """Reads a recording's measurements; what it is told to write is the replay's."""

    kind = "replay"

    def __init__(
        self,
        cfg: Config,
        rows: np.ndarray,
        *,
        late: dict[int, tuple[int, float]],
        read_fails: set[int],
        write_fails: set[int],
    ) -> None:
        super().__init__(cfg)
        self._rows = rows
        self._late = late
        self._read_fails = read_fails
        self._write_fails = write_fails
        #: the row the next read serves (the replay loop sets it)
        self.row = 0

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read(self, meas: Measurement) -> None:
        i = self.row
        if i in self._read_fails:
            raise DriverIOError("recorded read failure")
        r = self._rows[i]
        flags = int(r["flags"])
        meas.arm_fresh = bool(flags & _ARM_FRESH)
        meas.finger_fresh = bool(flags & _FINGER_FRESH)
        meas.status = int(r["sensor_status"])
        meas.arm_homed = bool(flags & _HOMED)
        late = self._late.get(i)
        if late is not None:
            meas.age_ticks, meas.arm_position_rad = late
        else:
            meas.age_ticks = 0
            if meas.arm_fresh:
                meas.arm_position_rad = float(r["arm_position_rad"])
        if meas.finger_fresh:
            meas.finger_torque_nm = float(r["torque_nm"])

    def _write(self, command: Command) -> None:
        if self.row in self._write_fails:
            raise DriverIOError("recorded write failure")


@dataclass
class _Inputs:
    """What the replay feeds the supervisor besides the measurements, by row."""

    in_tick: dict[int, list[Request]] = field(default_factory=lambda: defaultdict(list))
    #: after a row's tick: a loop hook's command, or a fault raised outside the loop
    between: dict[int, list[Request | tuple[str, str]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    estop: set[int] = field(default_factory=set)
    late: dict[int, tuple[int, float]] = field(default_factory=dict)
    read_fails: set[int] = field(default_factory=set)
    write_fails: set[int] = field(default_factory=set)
    #: the row that is the shutdown's last tick, and its reason
    shutdown: dict[int, str] = field(default_factory=dict)
    commands: int = 0


def _inputs(rec: Recording, period_s: float) -> _Inputs:
    from gripd.supervisor import ESTOP_SIGNAL_MESSAGE

    rows = rec.rows
    ticks = rows["tick"]
    row_of = {int(k): i for i, k in enumerate(ticks.tolist())}
    out = _Inputs()
    for ev in sorted(rec.events, key=lambda e: (e.get("seq", 0), e["t_s"])):
        kind, name = ev.get("kind"), str(ev.get("name"))
        detail = str(ev.get("detail", ""))
        data = ev.get("data") or {}
        i = row_of.get(round(float(ev["t_s"]) / period_s))
        if i is None:
            continue  # before the first row (a split part) or an I/O-side event
        if kind == "command":
            if "args" not in data:
                raise ReplayError(
                    f"command {name!r} at {ev['t_s']:.3f} s carries no arguments: the "
                    "recording was made by a gripd that did not record them"
                )
            req = Request(name, dict(data["args"]))
            out.commands += 1
            if data.get("in_tick"):
                out.in_tick[i].append(req)
            else:
                out.between[i].append(req)
        elif kind == "fault" and data.get("what", "raised") == "raised":
            if name == "estop" and detail == ESTOP_SIGNAL_MESSAGE:
                out.estop.add(i)
            elif name in ("io_died", "io_stalled"):
                out.between[i].append((name, detail))
            elif name == "driver_io":
                (out.read_fails if detail.startswith("read") else out.write_fails).add(i)
        elif kind == "info" and name == "late_reading":
            out.late[i] = (int(data["age_ticks"]), float(data["arm_rad"]))
        elif kind == "mode" and name == "shutdown" and i + 1 < len(rows):
            out.shutdown[i + 1] = detail
    return out


@dataclass
class Difference:
    """Where one column of the replay differs from the recording."""

    column: str
    ticks: int
    first_tick: int
    first_t_s: float
    max_abs: float


@dataclass
class ReplayResult:
    """The replayed rows next to the recorded ones, and where they differ."""

    recorded: np.ndarray
    replayed: np.ndarray
    events: list[dict[str, Any]]
    differences: list[Difference]
    commands: int

    @property
    def exact(self) -> bool:
        return not self.differences

    def summary(self) -> dict[str, Any]:
        return {
            "ticks": len(self.replayed),
            "commands": self.commands,
            "exact": self.exact,
            "differences": [vars(d) for d in self.differences],
        }


def recorded_config(rec: Recording) -> Config:
    """The config the recording was made with (its ``config.json`` attachment)."""
    from gripd.config import validate

    if rec.config is None:
        raise ReplayError("the recording holds no config: give one with --config")
    return validate(rec.config, "the recording's config")


def replay(rec: Recording, cfg: Config) -> ReplayResult:
    """Run the recording's measurements and commands through a supervisor built on ``cfg``."""
    from gripd.supervisor import Supervisor

    rows = rec.rows
    if not len(rows):
        raise ReplayError("the recording has no ticks")
    own = recorded_config(rec) if rec.config is not None else cfg
    period = own.rig.period_s
    if cfg.rig.period_s != period:
        raise ReplayError(
            f"rig.period_s {cfg.rig.period_s:g} s is not the recording's {period:g} s"
        )
    if int(rows["mode"][0]) != 0:
        raise ReplayError(
            f"the recording starts at tick {int(rows['tick'][0])} in mode "
            f"{int(rows['mode'][0])}, not unconfigured: a replay starts where the run did "
            "(the first part of a split recording, or its folder)"
        )
    inputs = _inputs(rec, period)
    driver = ReplayDriver(
        cfg,
        rows,
        late=inputs.late,
        read_fails=inputs.read_fails,
        write_fails=inputs.write_fails,
    )
    ring = TickRing.in_memory(len(rows) + 8)
    events: list[dict[str, Any]] = []
    sup = Supervisor(cfg, driver, ring, on_event=events.append)
    driver.open()
    ticks = rows["tick"].tolist()
    flags = rows["flags"].tolist()
    for i, k in enumerate(ticks):
        driver.row = i
        reason = inputs.shutdown.get(i)
        if reason is not None:
            sup.shutdown(reason)  # its one last tick
            break
        for req in inputs.in_tick.get(i, ()):
            sup.commands.put(req)
        if i in inputs.estop:
            sup.estop_requested = True
        sup.tick(k, overrun=bool(flags[i] & _OVERRUN))
        for action in inputs.between.get(i, ()):
            if isinstance(action, Request):
                sup.apply(action)
            else:
                sup.fault(*action)
    driver.close()
    replayed, _, _ = ring.read_since(0)
    return ReplayResult(
        rows, replayed, events, compare(rows, replayed, period), commands=inputs.commands
    )


def compare(recorded: np.ndarray, replayed: np.ndarray, period_s: float) -> list[Difference]:
    """Every compared column where the two differ at all (bit for bit; NaN equals NaN)."""
    n = min(len(recorded), len(replayed))
    out: list[Difference] = []
    if len(recorded) != len(replayed):
        out.append(
            Difference("ticks", abs(len(recorded) - len(replayed)), n, n * period_s, math.nan)
        )
    a, b = recorded[:n], replayed[:n]
    columns: list[tuple[str, np.ndarray, np.ndarray]] = [(c, a[c], b[c]) for c in COMPARED]
    columns.append(("flags", a["flags"] & CONTROL_FLAGS, b["flags"] & CONTROL_FLAGS))
    for name, x, y in columns:
        if x.dtype.kind == "f":
            same = (x == y) | (np.isnan(x) & np.isnan(y))
            delta = np.abs(np.where(same, 0.0, x - y))
        else:
            same = x == y
            delta = (x != y).astype(float)
        bad = np.flatnonzero(~same)
        if len(bad):
            first = int(bad[0])
            out.append(
                Difference(
                    name,
                    len(bad),
                    int(a["tick"][first]),
                    float(a["t_s"][first]),
                    float(np.nanmax(delta)),
                )
            )
    return out


# --------------------------------------------------------------------------- outputs


def write_comparison(result: ReplayResult, out_dir: Path, title: str = "") -> dict[str, Path]:
    """what-if.csv (the recorded voltages next to the replay's) and what-if.png."""
    paths = {"csv": out_dir / "what-if.csv", "plot": out_dir / "what-if.png"}
    a, b = result.recorded, result.replayed
    n = min(len(a), len(b))
    cols = {
        "tick": a["tick"][:n],
        "t_s": a["t_s"][:n],
        "arm_voltage_v": a["arm_voltage_v"][:n],
        "arm_voltage_v_what_if": b["arm_voltage_v"][:n],
        "finger_voltage_v": a["finger_voltage_v"][:n],
        "finger_voltage_v_what_if": b["finger_voltage_v"][:n],
        "arm_reference_rad": a["arm_reference_rad"][:n],
        "arm_reference_rad_what_if": b["arm_reference_rad"][:n],
        "torque_reference_nm": a["torque_reference_nm"][:n],
        "torque_reference_nm_what_if": b["torque_reference_nm"][:n],
        "step": a["step"][:n],
        "step_what_if": b["step"][:n],
    }
    try:
        with open(paths["csv"], "w", encoding="utf-8") as fh:
            fh.write(",".join(cols) + "\n")
            for row in zip(*(c.tolist() for c in cols.values()), strict=True):
                fh.write(",".join(repr(v) for v in row) + "\n")
    except OSError as exc:
        raise OutputError(f"cannot write {paths['csv']}: {exc.strerror or exc}") from None
    _plot(a[:n], b[:n], paths["plot"], title)
    return paths


def _plot(a: np.ndarray, b: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = a["t_s"]
    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    for ax, col, label in (
        (axes[0], "arm_voltage_v", "arm voltage (V)"),
        (axes[1], "finger_voltage_v", "finger voltage (V)"),
    ):
        ax.plot(t, a[col], color="0.55", lw=0.8, label="recorded")
        ax.plot(t, b[col], "tab:red", lw=0.8, ls="--", label="what-if")
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right")
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, Path(path), dpi=110)


def report_text(result: ReplayResult, label: str) -> str:
    lines = [f"replayed {len(result.replayed)} ticks and {result.commands} commands with {label}"]
    if result.exact:
        lines.append("every voltage, reference, mode and step equals the recording's, bit for bit")
        return "\n".join(lines)
    lines.append(f"{'column':<26} {'ticks':>7} {'first at':>12} {'max |Δ|':>12}")
    for d in result.differences:
        lines.append(f"{d.column:<26} {d.ticks:>7} {d.first_t_s:>10.3f} s {d.max_abs:>12.4g}")
    return "\n".join(lines)


def label_of(sources: Sequence[str] | None, overrides: Sequence[str] = ()) -> str:
    """What the replay ran with, in words."""
    base = " + ".join(sources) if sources else "the recording's own config"
    return base + "".join(f" --set {o}" for o in overrides)


# --------------------------------------------------------------------------- publishing


def config_for(
    rec: Recording, sources: Sequence[str] | None, overrides: Sequence[str] = ()
) -> Config:
    """The replay's config: the files given, else the recording's own; overrides last."""
    from gripd import config as config_mod

    if sources:
        return config_mod.load(sources, overrides)
    if rec.config is None:
        raise ReplayError("the recording holds no config: give one with --config")
    data = config_mod.apply_overrides(rec.config, overrides)
    return config_mod.validate(data, "the recording's config")


def publish(
    rec: Recording,
    cfg: Config,
    *,
    speed: float = 1.0,
    hold: bool = False,
    say: Callable[[str], None] = print,
    stop: Callable[[], bool] = lambda: False,
) -> int:
    """Serve the recording over the Zenoh API (state, telemetry, events) at ``speed``.

    The rows and events go into the same rings `gripd run`'s control thread fills, and
    the I/O worker that serves a live rig serves them (thread mode): clients see a rig
    named ``cfg.rig.name``.  Commands are answered ``read_only``.  Ends after the last
    row, or with ``hold`` keeps serving the last state until ``stop()`` says so (a
    client that starts late still sees the rig and its end); returns the exit code.
    """
    import json
    import os
    import threading
    import time

    from gripd.commands import error
    from gripd.io_worker import IoSpec, IoWorker
    from gripd.ipc import Channels, EventWriter, Layout, ShmCommandQueue, Wakeup

    rows = rec.rows
    if not len(rows):
        raise ReplayError("the recording has no ticks")
    period = cfg.rig.period_s
    layout = Layout(ticks=cfg.loop.ring_ticks)
    channels = Channels(memoryview(bytearray(layout.size)), layout, init=True)
    wake = Wakeup()
    spec = IoSpec(
        shm=None,
        layout=layout,
        wake=None,
        parent_pid=os.getpid(),
        config=cfg.model_dump(mode="json"),
        period_s=period,
        start_ns=time.time_ns(),
        api=True,
    )
    worker = IoWorker(spec, channels, wake.r)
    thread = threading.Thread(target=worker.run, name="gripd-replay-io", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60.0
    while worker.api is None:
        if not thread.is_alive() or time.monotonic() > deadline:
            wake.close()
            return 1  # the worker printed why (endpoint in use, ...)
        time.sleep(0.01)
    endpoints = ", ".join(cfg.api.listen + cfg.api.connect)
    say(
        f"gripd replay: serving rig {cfg.rig.name!r} on {endpoints}: {len(rows)} ticks "
        f"({len(rows) * period:.1f} s) at {speed:g}x, read-only"
    )
    events = EventWriter(channels, wake.poke)
    commands = ShmCommandQueue(channels, wake.poke)
    refusal = error("read_only", f"rig {cfg.rig.name!r} is a recording played back: no commands")
    evs = sorted(
        (e for e in rec.events if e.get("kind") != "internal"),
        key=lambda e: (e.get("seq", 0), e["t_s"]),
    )
    ticks = rows["tick"].tolist()
    push = channels.ticks.push
    t_first = float(rows["t_s"][0])
    start = time.monotonic()
    ev_i = 0
    i = 0
    told = False
    try:
        while (i < len(rows) or hold) and not stop():
            if i == len(rows):  # holding: the API goes on serving the last state
                for ev in evs[ev_i:]:
                    events(ev)
                ev_i = len(evs)
                if not told:
                    told = True
                    say(f"gripd replay: {i} ticks published; holding the last state")
                time.sleep(0.01)
                req = commands.poll()
                while req is not None:
                    req.reply(refusal)
                    req = commands.poll()
                continue
            now = time.monotonic()
            due = start + (float(rows["t_s"][i]) - t_first) / speed
            if due > now:
                time.sleep(min(due - now, 0.01))
            else:
                # everything due: each tick's events before its row, as the loop sends them
                while i < len(rows) and start + (float(rows["t_s"][i]) - t_first) / speed <= now:
                    while ev_i < len(evs) and round(evs[ev_i]["t_s"] / period) <= ticks[i]:
                        events(evs[ev_i])
                        ev_i += 1
                    push(*rows[i].item())
                    i += 1
                wake.poke()
            req = commands.poll()
            while req is not None:
                req.reply(refusal)
                req = commands.poll()
        for ev in evs[ev_i:]:
            events(ev)
        ev_i = len(evs)
    finally:
        shutdown = json.dumps({"seq": -1, "t_s": 0.0, "kind": "internal", "name": "shutdown"})
        while not channels.events.push(shutdown.encode()) and thread.is_alive():
            events.retry()
            time.sleep(0.005)
        wake.poke()
        thread.join(10.0)
        wake.close()
    say(f"gripd replay: {i} ticks published")
    return 0
