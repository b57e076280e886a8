"""Real `gripd run` daemons with the Zenoh API on free loopback ports, and clients for them.

Every daemon listens on 127.0.0.1 only (a port the kernel picked: bind to 0), with
multicast scouting off; clients connect to explicit endpoints.  The daemons of the
API tests run SCHED_OTHER without the pre-deadline spin: the tests are about the API,
and several daemons share this 2-core machine with the test process.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gripd.api.client import Client
from gripd.api.zconfig import ClientOptions
from gripd.errors import ApiError
from tests.daemon_helpers import LOADED_HOST, children, reap, set_on_exit

REPO = Path(__file__).resolve().parent.parent
GRIPCTL = [sys.executable, "-m", "gripd.gripctl"]
PASSWORDS = {"operator": "op-Secret-1", "viewer": "vw-Secret-2", "guest": "gu-Secret-3"}
#: accounts other daemons use to connect to this one (listed as operators)
RIG_ACCOUNTS = {"rig-beta": "rb-Secret-4"}
CHEAP_LOOP = ("loop.priority=0", "loop.spin_s=0", "loop.mlock=false")
#: how long a test's client (a session, or gripctl's --timeout) waits to connect or for a
#: reply: a deadline, not an expectation (answers take milliseconds), so that a busy host
#: is never taken for a missing answer; tests of a refusal pass a short one (a refused
#: session or query is refused whatever the timeout)
REPLY_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Secrets:
    users_file: Path
    password_files: dict[str, Path]


def write_secrets(d: Path) -> Secrets:
    d.mkdir(parents=True, exist_ok=True)
    users = d / "users.txt"
    everyone = {**PASSWORDS, **RIG_ACCOUNTS}
    users.write_text("".join(f"{u}:{p}\n" for u, p in everyone.items()))
    files = {}
    for u, p in everyone.items():
        f = d / f"{u}.password"
        f.write_text(p + "\n")
        files[u] = f
    return Secrets(users, files)


@dataclass
class Daemon:
    name: str
    endpoint: str
    proc: subprocess.Popen[str]
    out: Path
    stats: Path
    secrets: Secrets

    def client(self, user: str | None = "operator", **kw: Any) -> Client:
        opts = ClientOptions(
            connect=(kw.pop("endpoint", self.endpoint),),
            user=user,
            password=kw.pop("password", PASSWORDS.get(user or "")),
            timeout_s=kw.pop("timeout_s", REPLY_TIMEOUT_S),
            **kw,
        )
        c = Client(opts)
        c.open()
        return c

    def gripctl(
        self, *args: str, user: str | None = "operator", timeout_s: float = 120.0
    ) -> subprocess.CompletedProcess[str]:
        """gripctl against this daemon, naming its rig (other rigs may be up)."""
        auth = ["--user", user, "--password-file", str(self.secrets.password_files[user])]
        return subprocess.run(
            [
                *GRIPCTL,
                "--connect",
                self.endpoint,
                "--rig",
                self.name,
                "--timeout",
                str(REPLY_TIMEOUT_S),
                *(auth if user else []),
                *args,
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )

    def pids(self) -> list[int]:
        """The control process and its child, the I/O process."""
        return [self.proc.pid, *children(self.proc.pid)]

    def stop(self, timeout_s: float = 20.0) -> tuple[int, str, dict[str, Any]]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=timeout_s)
        stats = json.loads(self.stats.read_text()) if self.stats.exists() else {}
        return self.proc.returncode, err, stats


def run_gripctl(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    """gripctl with exactly these arguments (no endpoint or credentials added)."""
    return subprocess.run(
        [*GRIPCTL, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )


def run_gripd(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gripd.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


#: how long a daemon may take to start (imports, the driver, the API): a deadline; a
#: start takes 1-3 s on an idle 2-core host and was seen to take ~25 s at a load of 20
STARTUP_TIMEOUT_S = 120.0


def wait_until(predicate: Callable[[], Any], what: str, timeout_s: float = 60.0) -> Any:
    """``predicate()``'s first true value, polled every 10 ms until ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"not within {timeout_s} s: {what}")


#: while the daemon has not opened its port yet: how long one attempt to connect may
#: take, and the poll interval between attempts (a port that starts listening sends no
#: event); the liveliness that follows is waited for on a subscriber
CONNECT_TRY_S = 1.0
CONNECT_RETRY_S = 0.05


def wait_alive(d: Daemon, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
    """Until the daemon's liveliness token is visible to an operator (or it died)."""
    deadline = time.monotonic() + timeout_s
    woke = threading.Event()  # the token appeared, or the process ended
    set_on_exit(d.proc, woke)

    def died() -> AssertionError:
        _, err = d.proc.communicate()
        return AssertionError(f"gripd {d.name} exited {d.proc.returncode}: {err[-2000:]}")

    while True:
        if d.proc.poll() is not None:
            raise died()
        try:
            c = d.client(timeout_s=CONNECT_TRY_S)
            break
        except ApiError:
            if time.monotonic() > deadline:
                raise AssertionError(f"gripd {d.name}: no session within {timeout_s} s") from None
            woke.wait(CONNECT_RETRY_S)
    try:
        sub = c.watch_alive(lambda rig, up: woke.set() if rig == d.name and up else None)
        try:
            if not woke.wait(max(0.0, deadline - time.monotonic())):
                raise AssertionError(f"gripd {d.name} not alive within {timeout_s} s")
        finally:
            sub.undeclare()
        # the token comes with the API, and the loop starts after it (once the I/O side
        # takes ticks): its sensors are verified some ticks later (docs/api.md), and a
        # test's first command is then not refused for it
        while c.call(d.name, "status")["mode"] == "unconfigured":
            if time.monotonic() > deadline or d.proc.poll() is not None:
                raise AssertionError(f"gripd {d.name}: sensors not verified in {timeout_s} s")
    finally:
        c.close()
    if d.proc.poll() is not None:
        raise died()


@contextmanager
def gripd_api(
    tmp: Path,
    name: str,
    secrets: Secrets,
    *sets: str,
    listen: Sequence[str] | None = None,
    extra: Sequence[str] = (),
    wait: bool = True,
    realtime: bool = False,
) -> Iterator[Daemon]:
    """A `gripd run` of rig ``name`` with the API (authentication on) on a free port.

    ``realtime`` keeps the rig's SCHED_FIFO loop: a SCHED_OTHER loop on this VM wakes
    up to ~20 ms late now and then, which the arm's velocity check can mistake for a
    jump (a whole grasp cycle needs the real-time loop to finish reliably).
    """
    tmp.mkdir(parents=True, exist_ok=True)
    listen = list(listen) if listen is not None else [f"tcp/127.0.0.1:{free_port()}"]
    out, stats = tmp / "out", tmp / "stats.json"
    args = [
        sys.executable,
        "-m",
        "gripd.cli",
        "run",
        "--config",
        str(REPO / "configs/sim.yaml"),
        "--out",
        str(out),
        "--stats-json",
        str(stats),
        "--no-status",
        *extra,
    ]
    settings = [
        f"rig.name={name}",
        f"api.listen=[{','.join(listen)}]",
        f"api.auth.users_file={secrets.users_file}",
        "api.auth.operators=[operator,rig-beta]",
        "api.auth.viewers=[viewer]",
        *LOADED_HOST,
        *(() if realtime else CHEAP_LOOP),
        *sets,
    ]
    for s in settings:
        args += ["--set", s]
    proc = subprocess.Popen(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    d = Daemon(name, listen[0], proc, out, stats, secrets)
    try:
        if wait:
            wait_alive(d)
        yield d
    finally:
        reap(proc)


def replies(
    c: Client, key: str, payload: bytes | None, timeout_s: float = 2.0
) -> list[dict[str, Any]]:
    """Every reply to one query (to check there is exactly one)."""
    out = []
    for r in c.session.get(key, payload=payload, timeout=timeout_s):
        assert r.ok is not None, f"{key}: error reply {r.err.payload.to_string()}"
        out.append(json.loads(r.ok.payload.to_bytes()))
    return out


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certs(d: Path) -> Path:
    """A CA, a server certificate for 127.0.0.1, a client certificate, and a rogue pair."""
    d.mkdir(parents=True, exist_ok=True)
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    (d / "server.ext").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n"
    )
    (d / "client.ext").write_text("extendedKeyUsage=clientAuth\n")
    for ca in ("ca", "rogue-ca"):
        openssl(
            "req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2",
            "-subj", f"/CN=gripd test {ca}", "-addext", "basicConstraints=critical,CA:TRUE",
            cwd=d,
        )  # fmt: skip
    for name, ca, ext in (
        ("server", "ca", "server.ext"),
        ("client", "ca", "client.ext"),
        ("rogue", "rogue-ca", "client.ext"),
    ):
        openssl(
            "req",
            *ec,
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={name}",
            cwd=d,
        )
        openssl(
            "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", ext,
            cwd=d,
        )  # fmt: skip
    for key in d.glob("*.key"):
        os.chmod(key, 0o600)
    return d


# ---------------------------------------------------------------------- a router


def start_router(endpoint: str, secrets: Secrets, *sets: str) -> subprocess.Popen[str]:
    """`gripd router` with configs/router.yaml on ``endpoint``; returns once it listens."""
    args = [
        sys.executable,
        "-m",
        "gripd.cli",
        "router",
        "--config",
        str(REPO / "configs/router.yaml"),
    ]
    for s in (
        f"router.listen=[{endpoint}]",
        f"router.auth.users_file={secrets.users_file}",
        "router.auth.operators=[operator,rig-beta]",
        "router.auth.viewers=[viewer]",
        *sets,
    ):
        args += ["--set", s]
    proc = subprocess.Popen(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "router: listening on" not in line:
        reap(proc)
        raise AssertionError(
            f"router did not start: {line!r} {proc.stderr.read() if proc.stderr else ''}"
        )
    return proc


def behind(router: str, secrets: Secrets) -> tuple[str, ...]:
    """A daemon's settings to reach the API only through the router."""
    return (
        "api.mode=client",
        "api.listen=[]",
        f"api.connect=[{router}]",
        "api.auth.user=rig-beta",
        f"api.auth.password_file={secrets.password_files['rig-beta']}",
        "recording.enabled=false",
    )
