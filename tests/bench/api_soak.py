"""The API under 20 hostile and careless sessions: memory, the loop, one reply per query.

    python -m tests.bench.api_soak [--duration 600] [--sessions 20] [--rate 20]
        [--set PATH=VALUE] [--json PATH] [--png PATH]

`gripd run` on the simulated rig as shipped (configs/sim.yaml: authentication, access
control, recording on; the control thread at SCHED_FIFO 80 on the last CPU), and at
the same time Debian's cyclictest at the same priority and period on the first CPU:
the same-run reference for the loop's wake-up latency.  ``--sessions`` Zenoh sessions
(half viewers, half operators, in four client processes, each session as Zenoh ships
it, shared memory on) send for ``--duration`` seconds, each about ``--rate`` requests a
second (each waits for its replies first):

* viewers: status, faults and config; 70 kB payloads (``too_large``); malformed JSON,
  bytes that are not UTF-8, lone surrogates, 70 kB of white space; queries on every
  verb through ``gripd/<rig>/cmd/*``; mutating queries and setpoint puts (denied by the
  access control: no reply); now and then a 300 kB payload, which Zenoh drops (no
  reply); subscribers to telemetry, state and events declared and dropped;
* operators: the same reads and bad input, plus gentle moves, setpoint queries and
  puts (on the rig's key and on wildcard keys, refused), activate, tare, short grasps,
  out-of-range arguments, and one of them an e-stop and reset about every 30 s.

Every query is counted against the replies it must get: exactly one for a verb's own
key, one per verb for ``cmd/*``, none for what the access control or Zenoh drops; and
every error code against the ones docs/api.md lists for the verb (gripd.commands).
The daemon's two processes are sampled every ``--every`` seconds (VmRSS, VmLck,
RssShmem from /proc; the CPU time of the I/O process's pump thread and how long it
was runnable but waiting for a CPU, which tells a starved pump on a busy host), drawn
as a figure (``--png``) and checked against the bounds below; the loop's figures come
from the daemon's ``--stats-json`` at the end, next to cyclictest's, with the faults it
raised and the stall watch's longest pause (``io.longest_stall_s``).  Each session also
watches the rig's liveliness: a query that got nothing near a moment its link closed
(the daemon's lease, ``api.lease_s``: nothing from the daemon for that long) is counted
as lost with the link, apart from the rest.  The clients run on the I/O process's CPU
(on a rig they are other machines): their CPU time and the host's load are printed with
the rest.  ``--pause S`` starves the host on demand: the I/O process (or, with
``--pause-target client``, each client process in turn) SIGSTOPped for S seconds every
``--pause-every`` seconds; a pause shorter than the lease must cost no reply.
tests/test_api_soak.py runs a short version (memory and replies only).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.bench.common import free_port, write_json
from tests.daemon_helpers import io_process, memory

REPO = Path(__file__).resolve().parents[2]
CPUS = sorted(os.sched_getaffinity(0))
GRIPD_CPU, CYCLIC_CPU = CPUS[-1], CPUS[0]
RIG = "soak"
CLIENT_PROCESSES = 4
#: requests a second per session (each waits for its replies first)
RATE_HZ = 20.0

#: the documented bounds (docs/api.md, "Limits"), MB: what the I/O process (which hosts
#: the API) may hold above its idle size for each session, how much more it may hold in
#: the soak's second half than in its first (no growth once warmed up), what it may
#: lock; and how much more the control process may lock than at its start
IO_PER_SESSION_MB = 6.0
IO_LATE_GROWTH_MB = 8.0
IO_LOCKED_MB = 0.0
CONTROL_GROWTH_MB = 2.0
WARMUP_S = 10.0


# ---------------------------------------------------------------------- clients


@dataclass
class Tally:
    """What one client process saw."""

    queries: int = 0
    puts: int = 0
    #: queries whose replies were not the number they must be: (what, expected, got,
    #: seconds waited, when sent (monotonic s), the codes that came)
    wrong: list[tuple[str, int, int, float, float, list[str]]] = field(default_factory=list)
    #: when (monotonic s) a session saw the rig's liveliness token go: its link to the
    #: daemon closed (nothing from the daemon for its lease, api.lease_s), which ends every
    #: query in flight on it without a reply, and the next ones until it reconnects
    rig_lost: list[float] = field(default_factory=list)
    #: error replies whose code the verb does not declare (docs/api.md): (verb, code)
    undeclared: list[tuple[str, str]] = field(default_factory=list)
    codes: Counter[str] = field(default_factory=Counter)
    subscriptions: int = 0
    samples: int = 0


def _allowed() -> dict[str, tuple[str, ...]]:
    from gripd.commands import VERB_TABLE, possible_errors

    return {v.name: possible_errors(v) for v in VERB_TABLE if not v.internal}


#: the error codes each verb may answer (gripd.commands, the table docs/api.md lists)
ALLOWED = _allowed()


def _payloads() -> dict[str, bytes]:
    return {
        "large": b'{"reason": "' + b"x" * 70_000 + b'"}',
        "blank": b" " * 70_000,
        "bad_json": b'{"position_rad": 1.0',
        "not_utf8": b"\xff\xfe\x00",
        "surrogate": b'{"reason": "\\ud800"}',
        "nan": b'{"position_rad": NaN, "duration_s": 1}',
        "array": b"[1, 2, 3]",
        "unknown": b'{"speed": 1}',
        "out_of_range": b'{"position_rad": 9.0, "duration_s": 1}',
        "oversize": b" " * 300_000,
    }


class Session:
    """One Zenoh session's traffic: a viewer's or an operator's."""

    def __init__(
        self,
        endpoint: str,
        role: str,
        seed: int,
        tally: Tally,
        lock: Any,
        password: str | None = None,
        reply_timeout_s: float = 15.0,
        rig: str = RIG,
    ) -> None:
        from gripd.api.client import Client
        from gripd.api.protocol import Keys
        from gripd.api.zconfig import ClientOptions, read_password

        self.role = role
        self.rng = random.Random(seed)
        self.tally = tally
        self.lock = lock
        self.rig = rig
        self.keys = Keys(rig)
        self.reply_timeout_s = reply_timeout_s
        if password is None:  # the shipped development secrets (configs/sim.yaml)
            password = read_password(REPO / f"configs/sim-{role}.password")
        opts = ClientOptions(
            connect=(endpoint,), user=role, password=password, timeout_s=reply_timeout_s
        )
        self.client = Client(opts)
        self.client.open()
        self.session = self.client.session
        self.payloads = _payloads()
        self.subs: list[Any] = []
        self.estops = seed % 10 == 1 and role == "operator"  # one operator e-stops now and then
        self.last_estop = time.monotonic()
        # with the token's history: a subscriber without it is not told when a link drop
        # takes a token it was never sent, so a session's first drop went uncounted
        self.alive = self.client.watch_alive(self._alive)

    def _alive(self, rig: str, up: bool) -> None:
        if rig == self.rig and not up:
            with self.lock:
                self.tally.rig_lost.append(round(time.monotonic(), 1))

    # what to send, and how many replies it must get -----------------------------

    def query(self, what: str, key: str, payload: bytes | None, expect: int) -> None:
        # what must get no reply is given a second: a refusal does not depend on it
        timeout = 1.0 if expect == 0 else self.reply_timeout_s
        got = 0
        codes = []
        undeclared = []
        t_sent = time.monotonic()
        for r in self.session.get(key, payload=payload, timeout=timeout):
            if r.ok is None:
                codes.append("zenoh_error")
                continue
            got += 1
            reply = json.loads(r.ok.payload.to_bytes())
            code = "ok" if reply.get("ok") else reply["error"]["code"]
            codes.append(code)
            verb = str(r.ok.key_expr).rsplit("/", 1)[-1]
            if code != "ok" and code not in ALLOWED.get(verb, ()):
                undeclared.append((verb, code))
        with self.lock:
            self.tally.queries += 1
            self.tally.codes.update(f"{what}:{c}" for c in codes)
            if got != expect:
                waited_s = round(time.monotonic() - t_sent, 2)
                self.tally.wrong.append((what, expect, got, waited_s, round(t_sent, 1), codes))
            self.tally.undeclared += undeclared

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)
        with self.lock:
            self.tally.puts += 1

    def step(self) -> None:
        from gripd.commands import MUTATING_VERBS, VERBS

        k, p, rng = self.keys, self.payloads, self.rng
        n_verbs = len(VERBS)
        r = rng.random()
        viewer = self.role == "viewer"
        if r < 0.25:
            self.query("status", k.cmd("status"), None, 1)
        elif r < 0.30:
            self.query("faults", k.cmd(rng.choice(["faults", "config"])), None, 1)
        elif r < 0.38:
            verbs = ["status", "config"] if viewer else ["status", "estop", "move"]
            self.query("large", k.cmd(rng.choice(verbs)), p["large"], 1)
        elif r < 0.50:
            name = rng.choice(["blank", "bad_json", "not_utf8", "surrogate", "nan", "array"])
            verb = rng.choice(sorted(VERBS)) if not viewer else rng.choice(["status", "faults"])
            self.query(name, k.cmd(verb), p[name], 1)
        elif r < 0.54:
            self.query("wildcard", f"gripd/{self.rig}/cmd/*", p["bad_json"], n_verbs)
        elif r < 0.545:
            self.query("oversize", k.cmd("status"), p["oversize"], 0)
        elif r < 0.60:
            self._subscriptions()
        elif viewer:
            if r < 0.80:
                verb = rng.choice(sorted(MUTATING_VERBS))
                self.query("denied", k.cmd(verb), b"{}", 0)
            else:
                key = rng.choice([k.setpoint, "gripd/*/setpoint", "gripd/**"])
                self.put(key, b'{"arm_position_rad": 0.1}')
        else:
            self._operator(r)

    def _operator(self, r: float) -> None:
        k, rng = self.keys, self.rng
        target = round(rng.uniform(-0.3, 0.3), 3)
        if self.estops and time.monotonic() - self.last_estop > 30.0:
            self.last_estop = time.monotonic()
            self.query("estop", k.cmd("estop"), b'{"reason": "soak"}', 1)
            self.query("reset", k.cmd("reset"), None, 1)
        elif r < 0.66:
            arg = json.dumps({"position_rad": target, "duration_s": rng.uniform(1.0, 3.0)})
            self.query("move", k.cmd("move"), arg.encode(), 1)
        elif r < 0.72:
            arg = json.dumps({"arm_position_rad": target})
            self.query("setpoint", k.cmd("setpoint"), arg.encode(), 1)
        elif r < 0.80:
            self.put(k.setpoint, json.dumps({"arm_position_rad": target}).encode())
        elif r < 0.83:
            self.put(rng.choice(["gripd/*/setpoint", "gripd/**"]), b'{"arm_position_rad": 0}')
        elif r < 0.86:
            self.query("activate", k.cmd("activate"), None, 1)
        elif r < 0.87:
            self.query("reset", k.cmd("reset"), None, 1)
        elif r < 0.89:
            self.query("tare", k.cmd("tare"), b'{"ticks": 20}', 1)
        elif r < 0.91:
            grasp = {"object_position_rad": 0.2, "move_duration_s": 1.0, "hold_s": 0.5,
                     "return_duration_s": 1.0}  # fmt: skip
            self.query("grasp", k.cmd("grasp"), json.dumps(grasp).encode(), 1)
        elif r < 0.93:
            self.query("release", k.cmd("release"), None, 1)
        else:
            self.query("out_of_range", k.cmd("move"), self.payloads["out_of_range"], 1)

    def _subscriptions(self) -> None:
        if self.subs and (len(self.subs) >= 3 or self.rng.random() < 0.5):
            self.subs.pop(0).undeclare()
            return
        self.subscribe()

    def subscribe(self) -> None:
        """One more subscriber: to telemetry, state or events."""
        key = self.rng.choice([self.keys.telemetry, self.keys.state, self.keys.events])

        def count(_sample: Any) -> None:
            self.tally.samples += 1  # a torn count is fine: it only shows data flowed

        self.subs.append(self.session.declare_subscriber(key, count))
        with self.lock:
            self.tally.subscriptions += 1

    def close(self) -> None:
        self.alive.undeclare()
        for s in self.subs:
            s.undeclare()
        self.client.close()


def drive(
    sessions: list[Session], until: float | None = None, steps: int = 0, rate_hz: float = RATE_HZ
) -> None:
    """Each session in a thread of its own: until a monotonic time, about RATE_HZ
    requests a second (the bench), or a number of steps each, as fast as the replies
    come (the unit test: the same traffic whatever the host's speed)."""

    def run(s: Session) -> None:
        if until is None:
            for _ in range(steps):
                s.step()
            return
        t_next = time.monotonic()
        while time.monotonic() < until:
            s.step()
            t_next = max(t_next + 1.0 / rate_hz, time.monotonic() - 1.0)
            time.sleep(max(0.0, t_next - time.monotonic()))  # the request rate

    threads = [threading.Thread(target=run, args=(s,)) for s in sessions]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def client_main(
    endpoint: str, roles: list[str], duration_s: float, seed: int, rate_hz: float
) -> int:
    """One client process: a thread per session; its Tally as JSON on stdout.

    At the lowest priority (nice 19): the clients stand for machines elsewhere, and the
    daemon's I/O process (off the control CPU) must not be starved of the one CPU it may
    use by the load generator itself.  In the bench's session (one autogroup: this
    host's kernel shares the CPU between sessions first, by nice inside one) the
    clients' threads at nice 19 took that CPU from the I/O process's at nice 10: its pump
    runnable and waiting 35-38 s of 120, up to 2.2 s at a time, and io_stalled at 3 s;
    at nice 0 (gripd.io_worker.io_nice, the control thread on a CPU of its own) 10 s,
    0.8 s at most.  A session of their own at autogroup nice 19 starved the clients
    instead: they took the daemon's keep-alives too late for its lease (then 0.5 s) and
    closed their links 131 times in 2 minutes.
    """
    os.nice(19 - os.nice(0))
    tally = Tally()
    lock = threading.Lock()
    sessions = [Session(endpoint, role, seed + i, tally, lock) for i, role in enumerate(roles)]
    print("ready", flush=True)
    sys.stdin.readline()  # go
    drive(sessions, until=time.monotonic() + duration_s, rate_hz=rate_hz)
    for s in sessions:
        s.close()
    out = {**vars(tally), "codes": dict(tally.codes)}
    print(json.dumps(out), flush=True)
    return 0


# ---------------------------------------------------------------------- the daemon


def start_daemon(
    tmp: Path, realtime: bool, extra: tuple[str, ...] = ()
) -> tuple[subprocess.Popen[str], str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    loop = (
        [f"loop.cpu={GRIPD_CPU}"]
        if realtime
        else ["loop.priority=0", "loop.spin_s=0", "loop.mlock=false"]
    )
    cmd = [
        sys.executable, "-m", "gripd.cli", "run", "--config", str(REPO / "configs/sim.yaml"),
        "--out", str(tmp / "out"), "--stats-json", str(tmp / "stats.json"), "--no-status",
    ]  # fmt: skip
    for s in (f"rig.name={RIG}", f"api.listen=[{endpoint}]", *loop, *extra):
        cmd += ["--set", s]
    # into files, not pipes: nobody reads a pipe during the soak, and a daemon whose
    # pipe filled (64 kB: a line for each black box, one every e-stop) would block in
    # its next print, which the control side takes for a stalled I/O process
    with (tmp / "gripd.stdout").open("w") as out, (tmp / "gripd.stderr").open("w") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err, text=True)
    return proc, endpoint


def _stderr(tmp: Path) -> str:
    return (tmp / "gripd.stderr").read_text(errors="replace")[-3000:]


def wait_ready(
    proc: subprocess.Popen[str], endpoint: str, tmp: Path, timeout_s: float = 60.0
) -> None:
    """Until the rig is inactive (sensors verified) and answers an operator."""
    from gripd.api.client import Client
    from gripd.api.zconfig import ClientOptions, read_password
    from gripd.errors import ApiError

    opts = ClientOptions(
        connect=(endpoint,),
        user="operator",
        password=read_password(REPO / "configs/sim-operator.password"),
        timeout_s=10.0,
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"gripd exited {proc.wait()}: {_stderr(tmp)}")
        try:
            with Client(opts) as c:
                if RIG in c.rigs(1.0) and c.call(RIG, "status")["mode"] == "inactive":
                    assert c.call(RIG, "activate")["ok"]
                    return
        except ApiError:
            pass
        time.sleep(0.1)  # a poll interval: the port and the sensors give no event
    raise RuntimeError(f"gripd not ready within {timeout_s} s")


def sample(pids: dict[str, int]) -> dict[str, dict[str, float]]:
    """MB of RSS, locked memory and shared memory of each process; and the seconds its
    threads have run (``cpu_s``) and waited on a run queue for a CPU (``wait_s``)."""
    out = {}
    for name, pid in pids.items():
        m = memory(pid)
        out[name] = {k: v / 1024 for k, v in m.items()} | cpu_and_wait_s(pid)
    return out


def cpu_and_wait_s(pid: int) -> dict[str, float]:
    """/proc/<pid>/task/*/schedstat: time on a CPU and time runnable but waiting, of
    the main thread (the I/O process's pump, the control process's start-up thread)
    and summed over all threads."""
    run_ns = wait_ns = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "schedstat").read_text().split()
        except OSError:  # a thread that just ended
            continue
        run_ns += int(fields[0])
        wait_ns += int(fields[1])
    main = Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()
    return {
        "cpu_s": run_ns / 1e9,
        "wait_s": wait_ns / 1e9,
        "main_cpu_s": int(main[0]) / 1e9,
        "main_wait_s": int(main[1]) / 1e9,
    }


# ---------------------------------------------------------------------- the soak


def soak(
    duration_s: float,
    sessions: int,
    tmp: Path,
    realtime: bool,
    every_s: float,
    rate_hz: float,
    extra: tuple[str, ...] = (),
    pauses: Pauses | None = None,
) -> Any:
    """Run the soak; its figures (memory curve, tallies, the daemon's stats)."""
    proc, endpoint = start_daemon(tmp, realtime, extra)
    clients: list[subprocess.Popen[str]] = []
    paused: list[tuple[float, str]] = []
    stop_pausing = threading.Event()
    pauser: threading.Thread | None = None
    try:
        wait_ready(proc, endpoint, tmp)
        pids = {"control": proc.pid, "io": io_process(proc.pid)}
        curve: list[dict[str, Any]] = []
        t0 = time.monotonic()

        def take(label: str) -> None:
            if proc.poll() is not None:
                raise RuntimeError(f"gripd exited {proc.wait()} during the soak: {_stderr(tmp)}")
            point = {"t_s": time.monotonic() - t0, "phase": label, **sample(pids)}
            point["clients"] = _clients_cpu(clients)
            curve.append(point)
            if len(curve) % 5 == 1:  # progress, about every 10 s
                io = curve[-1]["io"]
                print(
                    f"  {curve[-1]['t_s']:5.0f} s {label}: I/O process RSS {io['rss']:.1f} MB, "
                    f"VmLck {io['locked']:.1f} MB; its pump thread on a CPU "
                    f"{io['main_cpu_s']:.1f} s, runnable and waiting for one "
                    f"{io['main_wait_s']:.1f} s (all threads {io['cpu_s']:.1f} s, "
                    f"{io['wait_s']:.1f} s)",
                    flush=True,
                )

        take("idle")
        load_start = os.getloadavg()[0]
        roles = ["viewer" if i % 2 == 0 else "operator" for i in range(sessions)]
        for n in range(CLIENT_PROCESSES):
            mine = roles[n::CLIENT_PROCESSES]
            if not mine:
                continue
            cmd = [sys.executable, "-m", "tests.bench.api_soak", "--client", endpoint,
                   "--roles", ",".join(mine), "--duration", str(duration_s),
                   "--seed", str(100 * n), "--rate", str(rate_hz)]  # fmt: skip
            clients.append(
                subprocess.Popen(
                    cmd, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
                )
            )
        for c in clients:
            assert c.stdout is not None and c.stdout.readline().strip() == "ready"
        take("connected")
        t_go = time.monotonic()
        for c in clients:
            assert c.stdin is not None
            c.stdin.write("go\n")
            c.stdin.flush()
        if pauses is not None:
            targets = [pids["io"]] if pauses.target == "io" else [c.pid for c in clients]
            args = (pauses, targets, t_go + duration_s, stop_pausing, paused)
            pauser = threading.Thread(target=_pause_now_and_then, args=args)
            pauser.start()
        while any(c.poll() is None for c in clients):
            time.sleep(every_s)  # the sampling period: what this loop is for
            label = "warmup" if time.monotonic() - t_go < WARMUP_S else "soak"
            take(label)
        tallies = []
        for c in clients:
            out, _ = c.communicate(timeout=60)
            if c.returncode != 0:
                raise RuntimeError(f"a client process exited {c.returncode}")
            tallies.append(json.loads(out.strip().splitlines()[-1]))
        take("after")
        load_end = os.getloadavg()[0]
        status = _status(endpoint)
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
        err = _stderr(tmp)
        out_bytes = (tmp / "gripd.stdout").stat().st_size
        stats = json.loads((tmp / "stats.json").read_text())
    finally:
        stop_pausing.set()
        if pauser is not None:
            pauser.join()  # every process it stopped continued
        for c in clients:
            if c.poll() is None:
                c.kill()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    return {
        "duration_s": duration_s,
        "sessions": sessions,
        "rate_hz": rate_hz,
        "settings": list(extra),
        "curve": curve,
        "tallies": tallies,
        "api": status.get("api", {}),
        "load": (load_start, load_end),
        "exit_code": proc.returncode,
        "stderr_tail": err[-2000:],
        "stdout_bytes": out_bytes,
        "stats": stats,
        "pauses": paused,
    }


@dataclass(frozen=True)
class Pauses:
    """A starved host on demand: every ``every_s``, one process SIGSTOPped for
    ``seconds`` (the I/O process, or the client processes in turn), then continued."""

    seconds: float
    every_s: float
    target: str  # "io" or "client"


def _pause_now_and_then(
    pauses: Pauses,
    targets: list[int],
    until: float,
    stop: threading.Event,
    paused: list[tuple[float, str]],
) -> None:
    n = 0
    while not stop.wait(pauses.every_s) and time.monotonic() + pauses.seconds < until:
        pid = targets[n % len(targets)]
        n += 1
        t = time.monotonic()
        try:
            os.kill(pid, signal.SIGSTOP)
            stop.wait(pauses.seconds)  # the pause itself
        except ProcessLookupError:  # it ended: the soak says why
            return
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        paused.append((round(t, 1), f"{pauses.target} {pid}"))


def _clients_cpu(clients: list[subprocess.Popen[str]]) -> dict[str, float]:
    """The client processes' CPU time and run-queue wait so far, summed (s): the load
    generator shares this host's CPUs with the daemon, where on a rig it would not."""
    total = {"cpu_s": 0.0, "wait_s": 0.0}
    for c in clients:
        try:
            t = cpu_and_wait_s(c.pid)
        except OSError:  # exited (the last sample after the soak)
            continue
        total["cpu_s"] += t["cpu_s"]
        total["wait_s"] += t["wait_s"]
    return total


def _status(endpoint: str) -> dict[str, Any]:
    from gripd.api.client import Client
    from gripd.api.zconfig import ClientOptions, read_password

    opts = ClientOptions(
        connect=(endpoint,),
        user="viewer",
        password=read_password(REPO / "configs/sim-viewer.password"),
        timeout_s=10.0,
    )
    with Client(opts) as c:
        return c.call(RIG, "status")


def summary(result: dict[str, Any]) -> dict[str, Any]:
    """The soak's verdict: memory against the bounds, replies, the daemon's exit."""
    curve = result["curve"]
    idle = curve[0]["io"]["rss"]
    during = [s for s in curve if s["phase"] in ("warmup", "soak", "after")] or curve
    half = during[len(during) // 2]["t_s"]
    first = max(s["io"]["rss"] for s in during if s["t_s"] <= half)
    second = max(s["io"]["rss"] for s in during if s["t_s"] >= half)
    io_max = max(first, second)
    io_locked = max(s["io"]["locked"] for s in curve)
    ctl_locked = [s["control"]["locked"] for s in curve]
    wrong = [w for t in result["tallies"] for w in t["wrong"]]
    queries = sum(t["queries"] for t in result["tallies"])
    puts = sum(t["puts"] for t in result["tallies"])
    bound = idle + IO_PER_SESSION_MB * result["sessions"]
    problems = []
    if io_max > bound:
        problems.append(f"the I/O process held {io_max:.1f} MB, over {bound:.1f}")
    if second - first > IO_LATE_GROWTH_MB:
        problems.append(f"the I/O process grew {second - first:.1f} MB in the second half")
    if io_locked > IO_LOCKED_MB:
        problems.append(f"the I/O process locked {io_locked:.1f} MB")
    if max(ctl_locked) - ctl_locked[0] > CONTROL_GROWTH_MB:
        problems.append(f"the control process locked {max(ctl_locked) - ctl_locked[0]:.1f} MB more")
    drops = sorted(t_s for t in result["tallies"] for t_s in t["rig_lost"])
    with_link = [w for w in wrong if _lost_with_link(w, drops)]
    if wrong:
        problems.append(
            f"{len(wrong)} of {queries} queries had the wrong replies ({len(with_link)} of them "
            f"lost with a session's link, {len(drops)} link drops): {wrong[:5]}"
        )
    undeclared = sorted({(v, c) for t in result["tallies"] for v, c in t["undeclared"]})
    if undeclared:
        problems.append(f"error codes docs/api.md does not list for the verb: {undeclared}")
    if result["exit_code"] != 0:
        problems.append(f"gripd exited {result['exit_code']}: {result['stderr_tail']}")
    return {
        "queries": queries,
        "puts": puts,
        "wrong_replies": len(wrong),
        "lost_with_link": len(with_link),
        "link_drops": len(drops),
        "link_drop_times": drops,
        "wrong": wrong,
        "undeclared_codes": undeclared,
        "io_rss_mb": {
            "idle": idle,
            "first_half_max": first,
            "second_half_max": second,
            "bound": bound,
        },
        "io_locked_max_mb": io_locked,
        "control_rss_mb": {
            "idle": curve[0]["control"]["rss"],
            "max": max(s["control"]["rss"] for s in curve),
        },
        "control_locked_mb": {"idle": ctl_locked[0], "max": max(ctl_locked)},
        "problems": problems,
    }


#: how close (s) to a link drop a query without any reply counts as lost with it: the
#: client gives up the link a lease (api.lease_s) after the daemon went silent, reconnects
#: within about a second after (a query sent meanwhile finds no queryable and ends at once)
LINK_DROP_WINDOW_S = 3.0


def _lost_with_link(w: list[Any], drops: list[float]) -> bool:
    """A query that got nothing, not even Zenoh's timeout, near a session's link drop."""
    _what, _expect, got, waited_s, t_sent, codes = w
    lo, hi = t_sent - LINK_DROP_WINDOW_S, t_sent + waited_s + LINK_DROP_WINDOW_S
    return got == 0 and not codes and any(lo <= d <= hi for d in drops)


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = result["curve"]
    t = [s["t_s"] for s in curve]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for proc, colour in (("control", "tab:blue"), ("io", "tab:orange")):
        top.plot(t, [s[proc]["rss"] for s in curve], color=colour, label=f"{proc} RSS")
        bottom.plot(t, [s[proc]["locked"] for s in curve], color=colour, label=f"{proc} VmLck")
    top.set_ylabel("RSS (MB)")
    bottom.set_ylabel("VmLck (MB)")
    bottom.set_xlabel("time since the daemon was ready (s)")
    top.set_title(
        f"gripd under {result['sessions']} API sessions for {result['duration_s']:g} s "
        "(hostile, malformed and valid traffic)"
    )
    for ax in (top, bottom):
        ax.legend(loc="center right")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--sessions", type=int, default=20)
    ap.add_argument("--rate", type=float, default=RATE_HZ, help="requests/s per session")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="a setting of the daemon's besides configs/sim.yaml (e.g. loop.io_stall_s=15)",
    )
    ap.add_argument("--every", type=float, default=2.0, help="memory sampling period (s)")
    ap.add_argument(
        "--pause",
        type=float,
        metavar="S",
        help="a starved host on demand: SIGSTOP the --pause-target for S seconds now and then",
    )
    ap.add_argument("--pause-every", type=float, default=10.0, metavar="S")
    ap.add_argument("--pause-target", choices=("io", "client"), default="io")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--png", type=Path, default=REPO / "build" / "bench" / "api_soak.png")
    ap.add_argument("--client", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--roles", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.client:
        return client_main(args.client, args.roles.split(","), args.duration, args.seed, args.rate)
    from tests.bench.cyclictest import ensure_cyclictest, run_cyclictest

    ensure_cyclictest()
    # a SIGTERM (a timeout, Ctrl-C's cousin) ends the soak through its clean-up
    signal.signal(signal.SIGTERM, lambda _sig, _frame: sys.exit(143))
    # the clients and cyclictest keep off the control thread's CPU
    os.sched_setaffinity(0, set(CPUS) - {GRIPD_CPU} or set(CPUS))
    reference: dict[str, Any] = {}

    def cyclic() -> None:
        reference["cyclictest"] = run_cyclictest(
            args.duration + 15.0, fifo_priority=80, default_system=True, cpu=CYCLIC_CPU
        )

    print(
        f"API soak: {args.sessions} sessions for {args.duration:g} s; control thread FIFO 80 "
        f"on CPU {GRIPD_CPU}, cyclictest FIFO 80 on CPU {CYCLIC_CPU}",
        flush=True,
    )
    t = threading.Thread(target=cyclic, daemon=True)  # a failed soak does not wait for it
    t.start()
    with tempfile.TemporaryDirectory(prefix="gripd-bench-soak-") as tmp:
        sets = tuple(args.set)
        pauses = (
            None if args.pause is None else Pauses(args.pause, args.pause_every, args.pause_target)
        )
        result = soak(
            args.duration, args.sessions, Path(tmp), True, args.every, args.rate, sets, pauses
        )
    t.join()
    verdict = summary(result)
    plot(result, args.png)
    c = reference["cyclictest"]
    lp = result["stats"]["loop"]
    w = lp["wake_latency"]
    ratio = w["p99_us"] / c["p99_us"] if c["p99_us"] else float("inf")
    codes: Counter[str] = Counter()
    for tally in result["tallies"]:
        codes.update(tally["codes"])
    io, ctl = verdict["io_rss_mb"], verdict["control_rss_mb"]
    print(
        f"\n{verdict['queries']} queries and {verdict['puts']} puts; queries with the wrong "
        f"number of replies: {verdict['wrong_replies']}, of them lost with a session's link "
        f"to the daemon {verdict['lost_with_link']} (links dropped, seen as the rig's "
        f"liveliness gone: {verdict['link_drops']})"
    )
    print(
        f"I/O process RSS: idle {io['idle']:.1f} MB, max in the first half "
        f"{io['first_half_max']:.1f} MB, in the second {io['second_half_max']:.1f} MB (bounds: "
        f"idle + {IO_PER_SESSION_MB:g} MB a session = {io['bound']:.1f} MB; second half "
        f"<= first + {IO_LATE_GROWTH_MB:g}); VmLck max {verdict['io_locked_max_mb']:.1f} MB "
        f"(bound {IO_LOCKED_MB:g})"
    )
    cl = verdict["control_locked_mb"]
    print(
        f"control process RSS: idle {ctl['idle']:.1f} MB, max {ctl['max']:.1f} MB; "
        f"VmLck idle {cl['idle']:.1f} MB, max {cl['max']:.1f} MB "
        f"(bound: + {CONTROL_GROWTH_MB:g})"
    )
    print(
        f"loop wake-up latency: gripd p50 {w['p50_us']:.0f} µs p99 {w['p99_us']:.0f} µs "
        f"max {w['max_us']:.0f} µs, late {lp['late_by_a_period']}, overruns {lp['overruns']}; "
        f"cyclictest p50 {c['p50_us']:.0f} µs p99 {c['p99_us']:.0f} µs max {c['max_us']} µs, "
        f"late {c['late_samples']}; p99 ratio {ratio:.2f} (goal <= 1.5)"
    )
    a, b = result["curve"][0]["io"], result["curve"][-1]["io"]
    print(
        f"the I/O process's pump thread during the soak: {b['main_cpu_s'] - a['main_cpu_s']:.1f} s "
        f"on a CPU, {b['main_wait_s'] - a['main_wait_s']:.1f} s runnable and waiting for one "
        f"(the host's load: a starved pump stops the rig, io_stalled)"
    )
    busy = [p for p in result["curve"] if p["clients"]["cpu_s"]]
    if busy:
        # the last sample with every client still running (they end one by one)
        first, last = result["curve"][0], max(busy, key=lambda p: p["clients"]["cpu_s"])
        wall = last["t_s"] - first["t_s"]
        print(
            f"CPU time over the soak's {wall:.0f} s: the client processes "
            f"{last['clients']['cpu_s']:.1f} s (nice 19), the I/O process "
            f"{last['io']['cpu_s'] - first['io']['cpu_s']:.1f} s (runnable and waiting for a "
            f"CPU {last['io']['wait_s'] - first['io']['wait_s']:.1f} s, summed over its threads)"
        )
    io_stats = result["stats"].get("io", {})
    print(
        f"the I/O process's longest pause with ticks waiting: "
        f"{io_stats.get('longest_stall_s')} s (io_stalled at {io_stats.get('stall_limit_s')} s); "
        f"the host's load average at the start {result['load'][0]:.1f}, at the end "
        f"{result['load'][1]:.1f}"
    )
    raised = {
        r["code"]: r["count"]
        for r in [
            *result["stats"]["faults"]["faults"],
            *result["stats"]["faults"]["warning_records"],
        ]
    }
    print(f"faults and warnings the daemon raised (count): {raised}")
    if args.pause is not None:
        drops = [d for t in result["tallies"] for d in t["rig_lost"]]
        after = [d for d in drops if any(0 <= d - t <= args.pause + 1 for t, _ in result["pauses"])]
        print(
            f"pauses: {len(result['pauses'])} of {args.pause:g} s ({args.pause_target}, one every "
            f"{args.pause_every:g} s); link drops during or just after one: {len(after)}, "
            f"elsewhere: {len(drops) - len(after)}"
        )
    print(f"the daemon's API counters: {result['api']}")
    print(f"the daemon wrote {result['stdout_bytes']} bytes to stdout")
    print(f"figure: {args.png}")
    problems = verdict["problems"]
    print("bounds: " + ("met" if not problems else "NOT met: " + "; ".join(problems)))
    write_json(
        args.json,
        {
            **verdict,
            "loop": {"gripd": lp, "cyclictest": c, "p99_ratio": ratio},
            "codes": dict(codes),
            "api": result["api"],
            "faults": result["stats"].get("faults", {}),
            "io": result["stats"].get("io", {}),
            "load": result["load"],
            "curve": result["curve"],
            "png": str(args.png),
        },
    )
    return 0 if not verdict["problems"] else 1


if __name__ == "__main__":
    sys.exit(main())
