"""Campaigns: many trials with parameters swept, one table.

    gripd campaign --config F --sweep key=v1,v2,... [--sweep ...] --trials N --out DIR
    gripctl campaign --sweep sequence.key=v1,v2,... --trials N --out DIR

A campaign is the grid of every swept value (the Cartesian product of the sweeps),
each point run ``trials`` times with seeds ``seed``, ``seed + 1``, ... (the same seeds at
every point: the points differ by their values, not by their noise).  Every trial gets
its folder ``DIR/trials/<id>/`` (recording.mcap, summary.json) and a row in
``DIR/campaign.jsonl``, appended the moment it finishes; ``DIR/campaign.csv`` and the
plot ``DIR/campaign.png`` (each metric against the first swept parameter, one line per
value of the others) are written from those rows at the end.  A row holds the trial's
id, the swept values, the seed, the config hash, the code revision and every scalar
figure of its summary.

A campaign stopped half way (SIGINT) keeps every row written; the same command again
runs only the trials that have none (``DIR/campaign.json`` holds the campaign's spec:
another campaign in the same folder is refused).

`gripd campaign` runs the trials in virtual time (:func:`gripd.simulate.run_simulation`)
on a process pool, one worker per CPU; `gripctl campaign` (gripd.gripctl) runs them
on a live rig through the API, one cycle after another.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gripd.config import Config, apply_overrides, config_hash, load_data, parse_override, validate
from gripd.errors import ConfigError, GripdError, OutputError, UsageError
from gripd.files import save_figure
from gripd.recording import revision

TABLE_JSONL = "campaign.jsonl"
TABLE_CSV = "campaign.csv"
PLOT = "campaign.png"
SPEC = "campaign.json"
#: the row's own columns, before the swept values and the metrics
ID_COLUMNS = ("trial", "index", "repeat", "seed", "config_hash", "code_revision")


class CampaignError(GripdError):
    """The campaign cannot go on (its folder holds another campaign, a rig refused)."""


@dataclass(frozen=True)
class Sweep:
    """One swept key and its values (YAML scalars, as ``--set`` reads them)."""

    key: str
    values: tuple[Any, ...]

    @classmethod
    def parse(cls, text: str) -> Sweep:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise UsageError(f"--sweep {text!r}: expected key.path=v1,v2,...")
        values = tuple(parse_override(f"{key}={v.strip()}")[1] for v in raw.split(","))
        if len(set(map(repr, values))) != len(values):
            raise UsageError(f"--sweep {text!r}: a value is repeated")
        return cls(key, values)


@dataclass(frozen=True)
class Trial:
    """One run: a point of the grid and a repetition (its seed)."""

    index: int
    point: tuple[tuple[str, Any], ...]
    repeat: int
    seed: int | None

    @property
    def id(self) -> str:
        return f"t{self.index:04d}"

    def overrides(self) -> list[str]:
        sets = [f"{k}={json.dumps(v)}" for k, v in self.point]
        if self.seed is not None:
            sets.append(f"sim.seed={self.seed}")
        return sets


def plan(sweeps: Sequence[Sweep], trials: int, seed: int | None) -> list[Trial]:
    """Every trial of the campaign, in order: the grid's points, each ``trials`` times."""
    if trials < 1:
        raise UsageError(f"--trials must be >= 1, got {trials}")
    keys = [s.key for s in sweeps]
    if len(set(keys)) != len(keys):
        raise UsageError("a key is swept twice")
    out: list[Trial] = []
    for values in itertools.product(*(s.values for s in sweeps)):
        point = tuple(zip(keys, values, strict=True))
        for r in range(trials):
            out.append(Trial(len(out), point, r, None if seed is None else seed + r))
    return out


def scalars(summary: Mapping[str, Any]) -> dict[str, Any]:
    """A summary's figures that fit a table cell (numbers, booleans, strings; faults joined)."""
    out: dict[str, Any] = {}
    for k, v in summary.items():
        if isinstance(v, bool | int | float | str) or v is None:
            out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        elif k == "faults" and isinstance(v, list):
            out[k] = ";".join(map(str, v))
    return out


# --------------------------------------------------------------------------- the table


class Table:
    """The campaign's rows: appended to the JSON-lines file as they come, CSV at the end."""

    def __init__(self, out: Path, spec: dict[str, Any]) -> None:
        self.out = out
        self.path = out / TABLE_JSONL
        spec_path = out / SPEC
        if spec_path.exists():
            try:
                old = json.loads(spec_path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise CampaignError(f"{spec_path}: unreadable ({exc})") from None
            if old != spec:
                raise CampaignError(
                    f"{out} holds another campaign ({spec_path}): give another --out, or "
                    "the same sweeps, trials, seed and config to resume it"
                )
        else:
            _write(spec_path, json.dumps(spec, indent=2) + "\n")
        self.rows: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            lines = self.path.read_text(encoding="utf-8").splitlines()
            for n, line in enumerate(lines):
                try:
                    row = json.loads(line)
                    self.rows[str(row["trial"])] = row
                except (ValueError, KeyError, TypeError):
                    # the last line cut short by a kill: that trial runs again
                    if n < len(lines) - 1:
                        raise CampaignError(f"{self.path}: line {n + 1} is not a row") from None

    def add(self, row: dict[str, Any]) -> None:
        self.rows[str(row["trial"])] = row
        try:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OutputError(f"cannot write {self.path}: {exc.strerror or exc}") from None

    def ordered(self) -> list[dict[str, Any]]:
        return sorted(self.rows.values(), key=lambda r: int(r["index"]))

    def write_csv(self, keys: Sequence[str]) -> Path:
        import csv

        rows = self.ordered()
        metrics = sorted({k for r in rows for k in r} - set(ID_COLUMNS) - set(keys))
        cols = [*ID_COLUMNS, *keys, *metrics]
        path = self.out / TABLE_CSV
        try:
            with open(path, "w", encoding="utf-8", newline="") as fh:
                w = csv.DictWriter(fh, cols, extrasaction="ignore")
                w.writeheader()
                for r in rows:
                    w.writerow({c: r.get(c) for c in cols})
        except OSError as exc:
            raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
        return path


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


#: columns that are bookkeeping, not figures of merit (not plotted)
_NOT_PLOTTED = frozenset(
    {
        *ID_COLUMNS,
        "ticks",
        "simulated_s",
        "wall_s",
        "realtime_factor",
        "realtime_factor_with_recording",
        "recording_write_s",
        "substeps_per_tick",
        "impact_tick",
        "true_first_contact_tick",
    }
)


def plot(rows: Sequence[dict[str, Any]], keys: Sequence[str], path: Path, title: str) -> None:
    """Each numeric metric against the first swept key; one line (mean) per other point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if not rows:
        raise OutputError("no finished trial to plot")
    metrics = [
        m
        for m in sorted({k for r in rows for k in r} - _NOT_PLOTTED - set(keys))
        if any(isinstance(r.get(m), bool | int | float) and r.get(m) is not None for r in rows)
    ]
    x_key, others = keys[0], list(keys[1:])
    xs = list(dict.fromkeys(r[x_key] for r in rows))
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in xs)
    pos = {v: (float(v) if numeric else float(i)) for i, v in enumerate(xs)}
    series: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        series.setdefault(tuple(r[k] for k in others), []).append(r)
    ncol = 4
    nrow = max(1, math.ceil(len(metrics) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.8 * nrow), squeeze=False)
    for ax, m in zip(axes.flat, metrics, strict=False):
        for n, (label, group) in enumerate(sorted(series.items(), key=lambda kv: repr(kv[0]))):
            colour = f"C{n % 10}"
            pts = [(pos[r[x_key]], float(r[m])) for r in group if _number(r.get(m))]
            if not pts:
                continue
            px, py = zip(*pts, strict=True)
            ax.plot(px, py, ".", color=colour, alpha=0.5, ms=4)
            means = [(x, float(np.mean([y for xx, y in pts if xx == x]))) for x in sorted(set(px))]
            name = ", ".join(
                f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(others, label, strict=True)
            )
            ax.plot(*zip(*means, strict=True), "-", color=colour, lw=1, label=name or None)
        ax.set_title(m, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3)
        if not numeric:
            ax.set_xticks(list(pos.values()), [str(v) for v in xs], fontsize=7)
    for ax in axes.flat[len(metrics) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel(x_key, fontsize=8)
    if others:
        axes.flat[0].legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, Path(path), dpi=90)


def _number(v: Any) -> bool:
    return isinstance(v, bool | int | float) and v is not None and math.isfinite(float(v))


# --------------------------------------------------------------------------- virtual time


def run_trial(base: dict[str, Any], trial: Trial, out: str) -> dict[str, Any]:
    """One trial in virtual time (a worker process): its outputs, and its table row."""
    from gripd.simulate import prepare_out_dir, run_simulation, write_outputs

    cfg: Config = validate(apply_overrides(base, trial.overrides()), f"trial {trial.id}")
    result = run_simulation(cfg)
    write_outputs(cfg, result, prepare_out_dir(out), plot=False)
    return row_of(trial, cfg, result.summary)


def row_of(
    trial: Trial, cfg: Config | None, summary: Mapping[str, Any], **ids: Any
) -> dict[str, Any]:
    """A trial's table row: who it is, where it came from, its figures."""
    row: dict[str, Any] = {
        "trial": trial.id,
        "index": trial.index,
        "repeat": trial.repeat,
        "seed": trial.seed,
        "config_hash": config_hash(cfg) if cfg is not None else None,
        "code_revision": revision(),  # gripd.recording's
        **ids,
    }
    row.update(dict(trial.point))
    row.update({k: v for k, v in scalars(summary).items() if k not in row})
    return row


def _quiet_worker() -> None:
    # Ctrl-C reaches the whole process group: the parent decides (it lets the running
    # trials finish, so their rows are kept)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class Outcome:
    """How a campaign run ended."""

    table: Table
    keys: list[str]
    total: int
    ran: int
    interrupted: bool
    paths: dict[str, Path]


def run_virtual(
    base: dict[str, Any],
    sweeps: Sequence[Sweep],
    trials: int,
    out: Path,
    *,
    seed: int = 1,
    jobs: int | None = None,
    spec_extra: Mapping[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Outcome:
    """`gripd campaign`: every trial without a row yet, on a process pool."""
    import concurrent.futures as cf
    import multiprocessing

    from gripd.simulate import prepare_out_dir

    todo = plan(sweeps, trials, seed)
    # every point's config is checked before anything runs: all problems at once
    problems: list[str] = []
    for t in todo[::trials]:
        try:
            validate(apply_overrides(base, t.overrides()))
        except ConfigError as exc:
            problems.extend(
                f"{', '.join(f'{k}={v}' for k, v in t.point)}: {p}" for p in exc.problems
            )
    if problems:
        raise ConfigError(problems, "--sweep")
    out = prepare_out_dir(out)
    spec = {
        "sweeps": [[s.key, list(s.values)] for s in sweeps],
        "trials": trials,
        "seed": seed,
        "config": base,
        **(spec_extra or {}),
    }
    table = Table(out, spec)
    keys = [s.key for s in sweeps]
    left = [t for t in todo if t.id not in table.rows]
    done_before = len(todo) - len(left)
    if progress is not None:
        progress(done_before, len(todo))
    n = jobs or len(os.sched_getaffinity(0))
    interrupted = False
    ran = 0
    ctx = multiprocessing.get_context("fork")
    with cf.ProcessPoolExecutor(
        max_workers=max(1, min(n, len(left) or 1)), mp_context=ctx, initializer=_quiet_worker
    ) as pool:
        futures = {pool.submit(run_trial, base, t, str(out / "trials" / t.id)): t for t in left}
        try:
            for fut in cf.as_completed(futures):
                table.add(fut.result())
                ran += 1
                if progress is not None:
                    progress(done_before + ran, len(todo))
        except KeyboardInterrupt:
            interrupted = True
            pool.shutdown(wait=True, cancel_futures=True)
            for fut, t in futures.items():
                finished = fut.done() and not fut.cancelled() and fut.exception() is None
                if finished and t.id not in table.rows:
                    table.add(fut.result())
                    ran += 1
    return finish(table, keys, len(todo), ran, interrupted, title=f"gripd campaign: {out}")


def finish(
    table: Table, keys: list[str], total: int, ran: int, interrupted: bool, *, title: str
) -> Outcome:
    """The CSV and the plot from every row so far."""
    paths = {"table": table.path, "csv": table.write_csv(keys)}
    rows = table.ordered()
    if rows:
        paths["plot"] = table.out / PLOT
        plot(rows, keys, paths["plot"], f"{title} ({len(rows)} of {total} trials)")
    return Outcome(table, keys, total, ran, interrupted, paths)


def base_config(sources: Sequence[str], overrides: Iterable[str]) -> dict[str, Any]:
    """The campaign's base config as data (layered files and overrides, validated once)."""
    data = load_data(sources, overrides)
    validate(data, " + ".join(sources))
    return data


# --------------------------------------------------------------------------- a live rig

#: faults a grasp ends in by itself (the object, the sequence's own timeouts): with
#: ``reset_sequence_faults`` a live campaign resets them and goes on (the rig's reset
#: still refuses while a cause shows in the measurement)
SEQUENCE_FAULTS = frozenset({"no_object", "lost", "grasp_not_settled", "arm_not_arrived"})
#: after the final step event: how long the trial waits for the rows up to it (s)
_ROWS_GRACE_S = 5.0


def _hash_json(data: Any) -> str:
    import hashlib

    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class LiveRig:
    """One cycle at a time on a rig through the API (gripctl campaign)."""

    def __init__(self, client: Any, rig: str, *, trial_timeout_s: float, reset: bool) -> None:
        self.c = client
        self.rig = rig
        self.trial_timeout_s = trial_timeout_s
        self.reset = reset
        info = self._call("config")
        self.config: dict[str, Any] = info["config"]
        self.period_s = float(info["clock"]["period_s"])
        self.start_ns = int(info["clock"]["start_unix_ns"])

    def _call(self, verb: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        r: dict[str, Any] = self.c.call(self.rig, verb, args)
        if not r.get("ok"):
            err = r.get("error") or {}
            raise CampaignError(
                f"{verb} refused by {self.rig}: {err.get('code')}: {err.get('message')}"
            )
        return r

    def ready(self) -> None:
        """The rig's own checks before a cycle: no active fault, no grasp running; active."""
        st = self._call("status")
        faults = st.get("faults") or []
        if faults:
            raise CampaignError(
                f"rig {self.rig} has active faults ({', '.join(faults)}): see gripctl faults, "
                "reset when the cause is gone, then run the same command to resume"
            )
        if st.get("mode") == "inactive":
            self._call("activate")
        elif st.get("mode") != "active":
            raise CampaignError(f"rig {self.rig} is {st.get('mode')}: not ready for a cycle")

    def cycle(self, params: dict[str, Any], out: Path) -> dict[str, Any]:
        """One grasp with ``params``: its rows and events recorded to ``out``, its summary."""
        import queue
        import time

        import numpy as np

        from gripd.api import telemetry
        from gripd.api.protocol import Keys
        from gripd.control.sequence import FINAL_STEPS
        from gripd.metrics import grasp_metrics
        from gripd.recording import RecordingWriter
        from gripd.ring import TICK_DTYPE

        final = {s.name.lower() for s in FINAL_STEPS}
        keys = Keys(self.rig)
        inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        subs = [
            self.c.subscribe(keys.telemetry, lambda s: inbox.put(("t", s.payload.to_bytes()))),
            self.c.subscribe(keys.events, lambda s: inbox.put(("e", s.payload.to_bytes()))),
        ]
        chunks: list[np.ndarray] = []
        events: list[dict[str, Any]] = []
        try:
            reply = self._call("grasp", params)
            t0 = float(reply["applied_t_s"])
            first_tick = int(reply["applied_tick"])
            deadline = time.monotonic() + self.trial_timeout_s
            end: dict[str, Any] | None = None
            last_tick = first_tick - 1
            while True:
                now = time.monotonic()
                if now > deadline:
                    raise CampaignError(
                        f"the cycle did not end within {self.trial_timeout_s:g} s"
                        if end is None
                        else "the rows of the cycle's end did not arrive"
                    )
                try:
                    kind, data = inbox.get(timeout=min(0.2, deadline - now))
                except queue.Empty:
                    continue
                if kind == "t":
                    _, rows = telemetry.decode(data)
                    rows = rows[rows["tick"] > last_tick]
                    if len(rows):
                        chunks.append(rows.copy())
                        last_tick = int(rows["tick"][-1])
                else:
                    ev = json.loads(data)
                    if float(ev.get("t_s") or 0.0) >= t0:
                        events.append(ev)
                        if end is None and ev.get("kind") == "step" and ev.get("name") in final:
                            end = ev
                            deadline = time.monotonic() + _ROWS_GRACE_S
                if end is not None and last_tick >= round(float(end["t_s"]) / self.period_s):
                    break
        finally:
            for s in subs:
                s.undeclare()
        rows = np.concatenate(chunks) if chunks else np.zeros(0, dtype=TICK_DTYPE)
        rows = rows[rows["tick"] >= first_tick]
        grasp_nm = float(params.get("grasp_torque_nm", self.config["sequence"]["grasp_torque_nm"]))
        summary = grasp_metrics(rows, events, self.period_s, grasp_nm)
        summary["final_step"] = end["name"] if end else None
        faulted = end is not None and end["name"] == "fault"
        summary["fault"] = str(end.get("detail", "")).split(":")[0] if faulted else ""
        summary["ticks"] = len(rows)
        lost, _ = telemetry.gaps(rows)
        summary["telemetry_lost_ticks"] = lost
        out.mkdir(parents=True, exist_ok=True)
        rec = RecordingWriter(
            out / "recording.mcap",
            start_ns=self.start_ns,
            period_s=self.period_s,
            config=self.config,
        )
        try:
            rec.add_rows(rows)
            for ev in events:
                rec.add_event_record(ev)
        finally:
            rec.close()
        _write(out / "summary.json", json.dumps(scalars_and_events(summary), indent=2) + "\n")
        if end is not None and end["name"] == "fault" and self.reset:
            faults = self._call("status").get("faults") or []
            if faults and set(faults) <= SEQUENCE_FAULTS:
                self._call("reset")
        return summary


def scalars_and_events(summary: Mapping[str, Any]) -> dict[str, Any]:
    """A summary for summary.json: its figures and its event list."""
    out = scalars(summary)
    out["events"] = summary.get("events", [])
    return out


def run_live(
    rig: LiveRig,
    sweeps: Sequence[Sweep],
    trials: int,
    out: Path,
    *,
    fixed: Mapping[str, Any],
    progress: Callable[[int, int], None] | None = None,
) -> Outcome:
    """`gripctl campaign`: the trials one cycle after another on a live rig.

    Only the grasp's parameters (``sequence.*``) can change between two cycles of a
    running rig; ``fixed`` holds the ones set for every trial.
    """
    from gripd.simulate import prepare_out_dir

    for s in sweeps:
        if not s.key.startswith("sequence."):
            raise UsageError(
                f"--sweep {s.key}: a live campaign sweeps the grasp's parameters "
                "(sequence.*) only; other keys need `gripd campaign` (virtual time)"
            )
    todo = plan(sweeps, trials, None)
    problems: list[str] = []
    for t in todo[::trials]:
        params = {**fixed, **{k.removeprefix("sequence."): v for k, v in t.point}}
        try:
            validate({"sequence": {**rig.config["sequence"], **params}})
        except ConfigError as exc:
            problems.extend(
                f"{', '.join(f'{k}={v}' for k, v in t.point)}: {p}" for p in exc.problems
            )
    if problems:
        raise ConfigError(problems, "--sweep")
    out = prepare_out_dir(out)
    rig_hash = _hash_json(rig.config)
    spec = {
        "rig": rig.rig,
        "rig_config": rig_hash,
        "sweeps": [[s.key, list(s.values)] for s in sweeps],
        "trials": trials,
        "fixed": dict(fixed),
    }
    table = Table(out, spec)
    keys = [s.key for s in sweeps]
    left = [t for t in todo if t.id not in table.rows]
    if progress is not None:
        progress(len(todo) - len(left), len(todo))
    ran = 0
    interrupted = False
    try:
        for t in left:
            rig.ready()
            params = {**fixed, **{k.removeprefix("sequence."): v for k, v in t.point}}
            summary = rig.cycle(params, out / "trials" / t.id)
            table.add(
                row_of(t, None, summary, config_hash=_hash_json([rig.config, params]), rig=rig.rig)
            )
            ran += 1
            if progress is not None:
                progress(len(todo) - len(left) + ran, len(todo))
    except KeyboardInterrupt:
        interrupted = True
    return finish(table, keys, len(todo), ran, interrupted, title=f"gripctl campaign: {rig.rig}")
