"""The Zenoh API under load: round trips, command latency, the loop's timing, telemetry loss.

    python -m tests.bench.zenoh_api [--duration 60] [--rate 1000] [--kills 5] [--json PATH]
    python -m tests.bench.zenoh_api --liveliness-only [--kills 30]

`gripd run` on the simulated rig, one run after the other, with the API on (loopback,
authentication and access control as shipped), the control thread at SCHED_FIFO 80
pinned to the last CPU (the I/O process and this client keep off it):

* **light** (a third of ``--duration``, at most 10 s): ``status`` at 100 queries/s only;
* **idle** (``--duration``): the rig is activated, then no client talks to it;
* **loaded** (``--duration``): this process (a separate one, as any client) subscribes to
  ``telemetry``, sends ``status`` queries at ``--rate`` per second and, at 20 Hz,
  ``setpoint`` queries whose replies carry the tick that applied them.

* **loaded + live** (``--duration``): the same load with the live Foxglove view on and a
  Foxglove WebSocket client (tests.bench.live_client, its own process) subscribed to
  every channel: the view shares the I/O process (and its GIL) with the API;

* **floor** (like light, at ``--rate``): not gripd but a bare Zenoh queryable in its own
  process, with the daemon's session config (same auth and access control), replying a
  fixed payload of a status reply's size: the same-run reference for what Zenoh and this
  host give at best.
* **liveliness**: how soon a client's liveliness subscriber sees the daemon's token go
  when every gripd process is SIGSTOPped (hung: only the transport lease, ``api.lease_s``,
  can tell; three times, SIGCONT in between) and when the control process is SIGKILLed
  (``--kills`` daemons, one SIGKILL each; ``--liveliness-only`` runs just this).

Printed: the ``status`` round trip (goal p99 < 1 ms) next to the floor; the command
round trip, compared with the status round trip plus one tick (goal: not more); the
loop's wake-up latency p99 and overruns from each run's ``--stats-json`` (goal: loaded
no more than 10 % worse, no more overruns); telemetry delivered against the daemon's
own MCAP recording (goal 100 % of the ticks while subscribed); the liveliness times
(goal: SIGKILL < 1 s, SIGSTOP within ``api.lease_s`` + 0.1 s) and what the same client saw
of ``state`` (a faster sign of a hung daemon than the lease, docs/api.md).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from gripd.api import telemetry
from gripd.api.client import Client
from gripd.api.protocol import Keys
from gripd.api.zconfig import ClientOptions, read_password
from gripd.config import ApiConfig
from gripd.errors import ApiError
from gripd.recording import read_recording
from tests.bench.common import free_port, write_json
from tests.bench.live_client import LiveClient
from tests.daemon_helpers import children

REPO = Path(__file__).resolve().parents[2]
CPUS = sorted(os.sched_getaffinity(0))
CONTROL_CPU = CPUS[-1]
RIG = "bench"
#: how long the liveliness run watches ``state`` before each SIGSTOP (s)
STATE_WATCH_S = 5.0


def _start(
    duration_s: float, tmp: Path, name: str, extra: tuple[str, ...] = ()
) -> tuple[subprocess.Popen[str], str, Path]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp / name
    cmd = [
        sys.executable, "-m", "gripd.cli", "run", "--config", str(REPO / "configs/sim.yaml"),
        "--duration", str(duration_s), "--out", str(out),
        "--stats-json", str(out / "stats.json"), "--no-status",
        "--set", f"rig.name={RIG}", "--set", f"api.listen=[{endpoint}]",
        "--set", f"loop.cpu={CONTROL_CPU}", *extra,
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    return proc, endpoint, out


def serve_floor(endpoint: str, reply_bytes: int) -> int:
    """The reference: a bare queryable on gripd's session config, one fixed reply."""
    import zenoh

    from gripd import config
    from gripd.api.protocol import JSON_ENCODING
    from gripd.api.zconfig import server_config

    cfg = config.load(REPO / "configs/sim.yaml", [f"api.listen=[{endpoint}]", f"rig.name={RIG}"])
    conf = zenoh.Config.from_json5(json.dumps(server_config(cfg.api)))
    key = Keys(RIG).cmd("status")
    body = json.dumps({"ok": True, "pad": "x" * max(0, reply_bytes - 20)}).encode()

    def on_query(query: Any) -> None:
        query.reply(key, body, encoding=JSON_ENCODING)
        query.drop()

    with zenoh.open(conf) as session:
        # kept referenced: a dropped declaration is undeclared
        queryable = session.declare_queryable(key, on_query)
        token = session.liveliness().declare_token(Keys(RIG).alive)
        print("ready", flush=True)
        sys.stdin.read()  # until the bench closes our stdin
        token.undeclare()
        queryable.undeclare()
    return 0


def floor_run(duration_s: float, rate_hz: float, reply_bytes: int) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "tests.bench.zenoh_api", "--serve-floor", endpoint,
           "--reply-bytes", str(reply_bytes)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        c = _client(endpoint)
        rtt, _, _, _ = _queries(c.session, duration_s, rate_hz, 0.0)
        c.close()
    finally:
        proc.communicate(timeout=30)
    return {"status_rtt": _pct(rtt), "reply_bytes": reply_bytes}


def _client(endpoint: str) -> Client:
    opts = ClientOptions(
        connect=(endpoint,),
        user="operator",
        password=read_password(REPO / "configs/sim-operator.password"),
    )
    deadline = time.monotonic() + 30
    while True:
        try:
            c = Client(opts)
            c.open()
            if RIG in c.rigs(0.5):
                return c
            c.close()
        except ApiError:
            if time.monotonic() > deadline:
                raise
        time.sleep(0.05)


def _finish(proc: subprocess.Popen[str], out: Path) -> dict[str, Any]:
    _, err = proc.communicate(timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"gripd run failed ({proc.returncode}): {err[-2000:]}")
    stats: dict[str, Any] = json.loads((out / "stats.json").read_text())
    return stats


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values or [float("nan")]) * 1e3
    return {
        "n": len(a),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def idle_run(duration_s: float, tmp: Path) -> dict[str, Any]:
    proc, endpoint, out = _start(duration_s, tmp, "idle")
    c = _client(endpoint)
    c.call(RIG, "activate")
    c.close()
    return {"stats": _finish(proc, out)}


def _queries(
    session: Any, duration_s: float, rate_hz: float, setpoints_hz: float
) -> tuple[list[float], list[float], float, int]:
    """``status`` at ``rate_hz`` (``setpoint`` instead at ``setpoints_hz``).

    Returns the status and command round trips, the wall time and the size of the
    last status reply.
    """
    status_key = Keys(RIG).cmd("status")
    setpoint_key = Keys(RIG).cmd("setpoint")
    payload = json.dumps({"arm_position_rad": 0.0}).encode()
    every = max(1, round(rate_hz / setpoints_hz)) if setpoints_hz else 0
    status_rtt: list[float] = []
    command_rtt: list[float] = []
    sizes = {False: 0, True: 0}  # reply bytes of the last status / command
    period = 1.0 / rate_hz
    t_start = time.perf_counter()
    t_next = t_start
    n = 0
    while True:
        now = time.perf_counter()
        if now - t_start >= duration_s:
            break
        if now < t_next:
            time.sleep(max(0.0, t_next - now - 50e-6))
            continue
        t_next += period
        if t_next < now - 0.05:  # far behind (a stall): do not burst
            t_next = now
        n += 1
        command = every and n % every == 0
        t0 = time.perf_counter()
        rs = list(
            session.get(
                setpoint_key if command else status_key,
                payload=payload if command else None,
                timeout=2.0,
            )
        )
        dt = time.perf_counter() - t0
        body = rs[0].ok.payload.to_bytes() if rs and rs[0].ok is not None else b""
        if body and json.loads(body)["ok"]:
            sizes[command] = len(body)
            # a command's reply comes once the control thread applied it (it names the tick)
            (command_rtt if command else status_rtt).append(dt)
    return status_rtt, command_rtt, time.perf_counter() - t_start, sizes[False]


def light_run(duration_s: float, tmp: Path) -> dict[str, Any]:
    """``status`` at 100 queries/s and nothing else."""
    proc, endpoint, out = _start(duration_s + 6.0, tmp, "light")
    c = _client(endpoint)
    status_rtt, _, _, _ = _queries(c.session, duration_s, 100.0, 0.0)
    c.close()
    _finish(proc, out)
    return {"status_rtt": _pct(status_rtt)}


def loaded_run(duration_s: float, rate_hz: float, tmp: Path, live: bool = False) -> dict[str, Any]:
    extra: tuple[str, ...] = ()
    viewer = None
    if live:
        port = free_port()
        extra = ("--set", "live.foxglove.enabled=true",
                 "--set", f"live.foxglove.listen=127.0.0.1:{port}")  # fmt: skip
    proc, endpoint, out = _start(duration_s + 8.0, tmp, "loaded-live" if live else "loaded", extra)
    if live:
        viewer = LiveClient(f"ws://127.0.0.1:{port}", duration_s + 60)
    c = _client(endpoint)
    assert c.call(RIG, "activate")["ok"]
    ticks: list[np.ndarray] = []
    dropped = [0]
    lock = threading.Lock()

    def on_telemetry(sample: Any) -> None:
        head, rows = telemetry.decode(sample.payload.to_bytes())
        with lock:
            ticks.append(rows["tick"].copy())
            dropped[0] = head.dropped

    sub = c.subscribe(Keys(RIG).telemetry, on_telemetry)
    status_rtt, command_rtt, wall, status_bytes = _queries(c.session, duration_s, rate_hz, 20.0)
    time.sleep(0.5)  # the last batches in flight
    del sub
    c.close()
    stats = _finish(proc, out)
    rec = read_recording(out / "recording.mcap")
    got = np.unique(np.concatenate(ticks)) if ticks else np.zeros(0, dtype=np.int64)
    first, last = (int(got[0]), int(got[-1])) if len(got) else (0, -1)
    expected = rec.rows["tick"][(rec.rows["tick"] >= first) & (rec.rows["tick"] <= last)]
    missing = np.setdiff1d(expected, got)
    return {
        "stats": stats,
        "live_client": viewer.result() if viewer is not None else None,
        "queries_per_s": (len(status_rtt) + len(command_rtt)) / wall,
        "status_rtt": _pct(status_rtt),
        "status_bytes": status_bytes,
        "command_rtt": _pct(command_rtt),
        "telemetry": {
            "window_ticks": len(expected),
            "received": len(got),
            "missing": len(missing),
            "delivered_pct": 100.0 * (1 - len(missing) / max(1, len(expected))),
            "dropped_by_daemon": dropped[0],
            "seconds": len(expected) * 0.002,
        },
    }


def liveliness_run(tmp: Path, stops: int = 3, kills: int = 1) -> dict[str, Any]:
    """Seconds from SIGSTOP (every gripd process) and from SIGKILL to the token's removal,
    seen by a client's liveliness subscriber; ``kills`` daemons, one SIGKILL each (the
    first also SIGSTOPped ``stops`` times first).  The same client watches ``state``:
    the longest gap between two while the daemon ran (what a client that takes missing
    ``state`` for a hung daemon must wait longer than), and the last one's arrival
    after each SIGSTOP (what it would have waited from)."""
    stop_s: list[float] = []
    state: dict[str, list[float]] = {"gaps_s": [], "last_after_stop_s": []}
    kill_s = [_liveliness_one(tmp, k, stops if k == 0 else 0, stop_s, state) for k in range(kills)]
    return {
        "sigstop_s": stop_s,
        "sigkill_s": kill_s,
        "lease_s": ApiConfig().lease_s,
        "state_gap_max_s": max(state["gaps_s"], default=float("nan")),
        "state_last_after_stop_s": state["last_after_stop_s"],
    }


def _liveliness_one(
    tmp: Path, k: int, stops: int, stop_s: list[float], state: dict[str, list[float]]
) -> float:
    """One daemon: ``stops`` SIGSTOPs (their times appended to ``stop_s``), a SIGKILL."""
    proc, endpoint, _ = _start(120.0, tmp, f"liveliness-{k}")
    seen: queue.Queue[tuple[float, bool]] = queue.Queue()
    arrivals: list[float] = []
    c = _client(endpoint)
    sub = c.watch_alive(lambda rig, up: seen.put((time.perf_counter(), up)) if rig == RIG else None)
    states = c.session.declare_subscriber(
        Keys(RIG).state, lambda _s: arrivals.append(time.perf_counter())
    )

    def until(up: bool) -> float:
        while True:
            t, v = seen.get(timeout=60)
            if v is up:
                return t

    try:
        until(True)
        pids = [proc.pid, *children(proc.pid)]
        for _ in range(stops):
            t_up = time.perf_counter()
            time.sleep(STATE_WATCH_S)  # the daemon runs: its state to watch
            t0 = time.perf_counter()
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            t_gone = until(False)
            stop_s.append(t_gone - t0)
            got = [t for t in arrivals if t_up <= t <= t_gone]
            state["gaps_s"] += [b - a for a, b in itertools.pairwise(t for t in got if t <= t0)]
            state["last_after_stop_s"].append(got[-1] - t0 if got else float("nan"))
            for pid in pids:
                os.kill(pid, signal.SIGCONT)
            until(True)
        t0 = time.perf_counter()
        proc.kill()
        return until(False) - t0
    finally:
        states.undeclare()
        sub.undeclare()
        c.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=30)


def _loop(stats: dict[str, Any]) -> dict[str, Any]:
    lp = stats["loop"]
    return {
        "wake_p50_us": lp["wake_latency"]["p50_us"],
        "wake_p99_us": lp["wake_latency"]["p99_us"],
        "wake_max_us": lp["wake_latency"]["max_us"],
        "overruns": lp["overruns"],
        "late_by_a_period": lp["late_by_a_period"],
        "compute_p99_us": lp["compute"]["p99_us"],
        "sched_fifo": stats["realtime"]["sched_fifo"]["ok"],
    }


#: how much later than the lease a hung daemon may leave its clients' view (s)
STOP_MARGIN_S = 0.1


def _print_liveliness(alive: dict[str, Any]) -> None:
    kills = np.array(alive["sigkill_s"]) * 1e3
    lease_s = alive["lease_s"]
    met = kills.max() < 1e3 and max(alive["sigstop_s"], default=0.0) <= lease_s + STOP_MARGIN_S
    print(
        f"liveliness: gone after SIGKILL ({len(kills)} daemons) p50 {np.median(kills):.0f} ms, "
        f"min {kills.min():.0f}, max {kills.max():.0f} ms; after SIGSTOP "
        f"{', '.join(f'{s * 1e3:.0f}' for s in alive['sigstop_s'])} ms (api.lease_s "
        f"{lease_s:g} s; goal: SIGKILL < 1 s, SIGSTOP <= the lease + {STOP_MARGIN_S:g} s: "
        f"{'met' if met else 'NOT met'})"
    )
    last = ", ".join(f"{s * 1e3:+.0f}" for s in alive["state_last_after_stop_s"])
    print(
        f"state: the longest gap between two while the daemon ran "
        f"{alive['state_gap_max_s'] * 1e3:.0f} ms; the last one came {last} ms after SIGSTOP"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per run")
    ap.add_argument("--rate", type=float, default=1000.0, help="queries per second when loaded")
    ap.add_argument("--kills", type=int, default=5, help="daemons SIGKILLed (liveliness)")
    ap.add_argument(
        "--liveliness-only", action="store_true", help="only the SIGSTOP/SIGKILL liveliness runs"
    )
    ap.add_argument("--json", type=Path)
    ap.add_argument("--serve-floor", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--reply-bytes", type=int, default=1500, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve_floor:
        return serve_floor(args.serve_floor, args.reply_bytes)
    # this client keeps off the control thread's CPU, like the daemon's I/O process
    others = set(CPUS) - {CONTROL_CPU}
    if others:
        os.sched_setaffinity(0, others)
    print(
        f"gripd API benchmark: 2 × {args.duration:g} s, control thread on CPU {CONTROL_CPU}, "
        f"client on {sorted(others) or CPUS}",
        flush=True,
    )
    if args.liveliness_only:
        with tempfile.TemporaryDirectory(prefix="gripd-bench-api-") as tmp:
            alive = liveliness_run(Path(tmp), kills=args.kills)
        _print_liveliness(alive)
        write_json(args.json, {"liveliness": alive})
        return 0
    with tempfile.TemporaryDirectory(prefix="gripd-bench-api-") as tmp:
        light = light_run(min(10.0, args.duration / 3), Path(tmp))
        idle = idle_run(args.duration, Path(tmp))
        loaded = loaded_run(args.duration, args.rate, Path(tmp))
        loaded_live = loaded_run(args.duration, args.rate, Path(tmp), live=True)
        floor = floor_run(min(20.0, args.duration / 3), args.rate, loaded["status_bytes"])
        alive = liveliness_run(Path(tmp), kills=args.kills)
    li, ll = _loop(idle["stats"]), _loop(loaded["stats"])
    s, cmd, tel = loaded["status_rtt"], loaded["command_rtt"], loaded["telemetry"]
    tick_ms = 2.0
    ratio = ll["wake_p99_us"] / li["wake_p99_us"] if li["wake_p99_us"] else float("inf")
    lt = light["status_rtt"]
    print(
        f"\nstatus round trip at 100 queries/s, nothing else ({lt['n']}): p50 {lt['p50_ms']:.3f} ms"
        f"  p99 {lt['p99_ms']:.3f} ms  max {lt['max_ms']:.1f} ms"
    )
    print(
        f"status round trip with telemetry subscribed ({s['n']} queries, "
        f"{loaded['queries_per_s']:.0f} queries/s):"
    )
    print(
        f"  p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  max {s['max_ms']:.1f} ms"
        f"   (goal p99 < 1 ms: {'met' if s['p99_ms'] < 1.0 else 'NOT met'})"
    )
    fl = floor["status_rtt"]
    print(
        f"  floor: a bare Zenoh queryable, same session config, {floor['reply_bytes']} B reply "
        f"({fl['n']}): p50 {fl['p50_ms']:.3f} ms  p99 {fl['p99_ms']:.3f} ms  "
        f"max {fl['max_ms']:.1f} ms  (gripd/floor p99 {s['p99_ms'] / fl['p99_ms']:.2f})"
    )
    sl, lc = loaded_live["status_rtt"], loaded_live["live_client"]
    print(
        f"  the same with the live Foxglove view on and a client subscribed ({sl['n']}): "
        f"p50 {sl['p50_ms']:.3f} ms  p99 {sl['p99_ms']:.3f} ms  max {sl['max_ms']:.1f} ms  "
        f"(live/off p99 {sl['p99_ms'] / s['p99_ms']:.2f}; the client got "
        f"{lc['messages'].get('/gripd/ticks', 0)} tick messages, {lc['tick_gaps']} gaps)"
    )
    met = cmd["p50_ms"] <= s["p50_ms"] + tick_ms and cmd["p99_ms"] <= s["p99_ms"] + tick_ms
    print(f"command (setpoint) round trip until the reply of the applied tick ({cmd['n']}):")
    print(
        f"  p50 {cmd['p50_ms']:.3f} ms  p99 {cmd['p99_ms']:.3f} ms  max {cmd['max_ms']:.1f} ms"
        f"   vs status + one tick: p50 {s['p50_ms'] + tick_ms:.3f}, "
        f"p99 {s['p99_ms'] + tick_ms:.3f} ms ({'met' if met else 'NOT met'})"
    )
    print("control loop wake-up latency (from --stats-json):")
    for label, lp in (("idle", li), ("loaded", ll)):
        print(
            f"  {label:<7} p50 {lp['wake_p50_us']:6.0f} µs  p99 {lp['wake_p99_us']:6.0f} µs  "
            f"max {lp['wake_max_us']:7.0f} µs  overruns {lp['overruns']:3d}  "
            f"late ticks {lp['late_by_a_period']:3d}  compute p99 {lp['compute_p99_us']:4.0f} µs  "
            f"FIFO {lp['sched_fifo']}"
        )
    print(
        f"  loaded/idle p99 {ratio:.2f} (goal <= 1.10: {'met' if ratio <= 1.10 else 'NOT met'}); "
        f"overruns {ll['overruns']} vs {li['overruns']} "
        f"({'met' if ll['overruns'] <= li['overruns'] else 'NOT met'})"
    )
    print(
        f"telemetry: {tel['received']} of {tel['window_ticks']} ticks over {tel['seconds']:.1f} s "
        f"delivered ({tel['delivered_pct']:.3f} %), {tel['missing']} missing, "
        f"daemon-side dropped {tel['dropped_by_daemon']}"
    )
    _print_liveliness(alive)
    if args.json:
        result = {
            "liveliness": alive,
            "light": light,
            "floor": floor,
            "idle": {"loop": li},
            "loaded": {**loaded, "loop": ll},
            "loaded_live": {**loaded_live, "loop": _loop(loaded_live["stats"])},
            "wake_p99_ratio": ratio,
        }
        result["loaded"].pop("stats", None)
        result["loaded_live"].pop("stats", None)
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
