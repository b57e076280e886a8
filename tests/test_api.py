"""The Zenoh API between real processes over loopback: `gripd run` daemons, gripctl, clients.

No test depends on another or on their order (the suite runs in random order):

* ``alpha`` (tcp and mutual-TLS endpoints) and ``beta`` (connected to alpha as the
  operator account ``rig-beta``, so one client on alpha sees two rigs) are started once
  for the module, active and idle, and shared only by tests that read them, are refused
  by them, or put back what they change: each such test gets them through a fixture
  that asserts, when the test ends, that it left them as it found them (mode, step,
  faults, references, setpoint counters);
* ``gamma`` runs the paper's grasp cycle, driven by ``gripctl grasp --wait`` in the
  background from the start of the module (nothing else talks to it) and checked by one
  test;
* a test that changes or stops a rig gets a fresh daemon of its own: the command reply,
  the streamed setpoints, the fuzzing (stops it to check its recording), the stalled
  loop, the liveliness test (SIGSTOP, SIGKILL).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gripd.api import telemetry
from gripd.api.protocol import ARGUMENTS, Keys
from gripd.commands import MUTATING_VERBS, VERBS
from gripd.errors import ApiRefusedError, ApiUnreachableError
from gripd.recording import read_recording
from tests.api_helpers import (
    PASSWORDS,
    RIG_ACCOUNTS,
    Daemon,
    Secrets,
    free_port,
    gripd_api,
    make_certs,
    replies,
    run_gripctl,
    run_gripd,
    wait_alive,
    wait_until,
    write_secrets,
)

pytestmark = pytest.mark.timeout(180)

#: a deadline for what must happen (the daemons answer in milliseconds): generous, so
#: that only a missing behaviour, never a slow host, runs into it
WAIT_S = 30.0


# ---------------------------------------------------------------------- daemons


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Secrets:
    return write_secrets(tmp_path_factory.mktemp("secrets"))


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"))


def call(d: Daemon, verb: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    """One command to ``d`` as the operator, on a session of its own."""
    c = d.client()
    try:
        return c.call(d.name, verb, args)
    finally:
        c.close()


def snapshot(d: Daemon) -> dict[str, Any]:
    """What a test that shares ``d`` must leave as it found it.

    The status's mode follows the events, its references the last tick row the I/O
    side has seen, and on a loaded host that row can predate an ``activate`` just
    answered (a snapshot showed ``None`` where the next showed 0.0): two statuses in a
    row that agree, with ticks taken between them.
    """

    def pick(st: dict[str, Any]) -> dict[str, Any]:
        return {
            "mode": st["mode"],
            "step": st["step"],
            "faults": st["faults"],
            "arm_reference_rad": st["arm"]["reference_rad"],
            "torque_reference_nm": st["finger"]["reference_nm"],
            "setpoints": st["api"]["setpoints"],
            "setpoints_refused": st["api"]["setpoints_refused"],
        }

    def settled() -> dict[str, Any] | None:
        first, second = call(d, "status"), call(d, "status")
        if first["tick"] is None or second["tick"] is None or second["tick"] <= first["tick"]:
            return None
        return pick(second) if pick(first) == pick(second) else None

    result: dict[str, Any] = wait_until(settled, f"two status replies of {d.name} that agree")
    return result


@contextmanager
def left_as_found(d: Daemon) -> Iterator[Daemon]:
    before = snapshot(d)
    yield d
    after = snapshot(d)
    assert after == before, f"the test left {d.name} changed: {before} -> {after}"


@pytest.fixture(scope="module")
def shared_alpha(
    tmp_path_factory: pytest.TempPathFactory, secrets: Secrets, certs: Path
) -> Iterator[Daemon]:
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    with gripd_api(
        tmp_path_factory.mktemp("alpha"),
        "alpha",
        secrets,
        "api.tls.enabled=true",
        f"api.tls.ca_file={certs / 'ca.pem'}",
        f"api.tls.cert_file={certs / 'server.pem'}",
        f"api.tls.key_file={certs / 'server.key'}",
        listen=[tcp, tls],
    ) as d:
        assert call(d, "activate")["ok"]
        yield d


@pytest.fixture
def alpha(shared_alpha: Daemon) -> Iterator[Daemon]:
    with left_as_found(shared_alpha) as d:
        yield d


@pytest.fixture(scope="module")
def shared_beta(
    tmp_path_factory: pytest.TempPathFactory, secrets: Secrets, shared_alpha: Daemon
) -> Iterator[Daemon]:
    with gripd_api(
        tmp_path_factory.mktemp("beta"),
        "beta",
        secrets,
        f"api.connect=[{shared_alpha.endpoint}]",
        "api.auth.user=rig-beta",
        f"api.auth.password_file={secrets.password_files['rig-beta']}",
    ) as d:
        assert call(d, "activate")["ok"]
        yield d


@pytest.fixture
def beta(shared_beta: Daemon) -> Iterator[Daemon]:
    with left_as_found(shared_beta) as d:
        yield d


@pytest.fixture
def rig(tmp_path: Path, secrets: Secrets) -> Iterator[Daemon]:
    """A fresh daemon of this test's own, active and idle."""
    with gripd_api(tmp_path, "delta", secrets) as d:
        assert call(d, "activate")["ok"]
        yield d


class Cycle:
    """`gripctl activate` then `gripctl grasp --wait` against a daemon, in a thread."""

    def __init__(self, d: Daemon) -> None:
        self.daemon = d
        self.started: AssertionError | None = None
        self.results: list[subprocess.CompletedProcess[str]] = []
        self.grasp_s = 0.0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            wait_alive(self.daemon)
        except AssertionError as exc:
            self.started = exc  # the cycle's test fails with it, and only that test
            return
        self.results.append(self.daemon.gripctl("activate"))
        if self.results[0].returncode == 0:
            t = time.monotonic()
            self.results.append(
                self.daemon.gripctl("grasp", "--wait", "--wait-timeout", "90", timeout_s=120)
            )
            self.grasp_s = time.monotonic() - t


@pytest.fixture(scope="module", autouse=True)
def cycle(tmp_path_factory: pytest.TempPathFactory, secrets: Secrets) -> Iterator[Cycle]:
    """Started with the module, so that the cycle's ~30 s pass while the other tests run.

    ``realtime`` keeps the rig's SCHED_FIFO loop: a SCHED_OTHER loop on this VM wakes up
    to ~20 ms late now and then, which the arm's velocity check can mistake for a jump.
    """
    gamma = tmp_path_factory.mktemp("gamma")
    with gripd_api(gamma, "gamma", secrets, realtime=True, wait=False) as d:
        yield Cycle(d)


class Inbox:
    """What a subscriber's callback received, and a wait on it (a condition, no polling)."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cv = threading.Condition()

    def put(self, item: Any) -> None:
        with self._cv:
            self.items.append(item)
            self._cv.notify_all()

    def wait(self, predicate: Callable[[list[Any]], Any], what: str) -> Any:
        with self._cv:
            v = self._cv.wait_for(lambda: predicate(self.items), WAIT_S)
        if not v:
            raise AssertionError(f"not within {WAIT_S} s: {what}")
        return v


# ---------------------------------------------------------------------- reading


def test_status_faults_config_answer_once_from_the_io_side(alpha: Daemon) -> None:
    c = alpha.client("viewer")
    try:
        (st,) = replies(c, Keys("alpha").cmd("status"), None)
        assert st["ok"] and st["rig"] == "alpha"
        assert set(st["arm"]) == {"position_rad", "reference_rad", "voltage_v", "homed"}
        assert st["arm"]["homed"] is True  # the simulated rig knows its absolute position
        assert set(st["finger"]) == {"torque_nm", "reference_nm", "voltage_v", "contact"}
        assert {"wake_p99_s", "overruns"} <= set(st["loop"])
        (faults,) = replies(c, Keys("alpha").cmd("faults"), None)
        assert faults["ok"] and faults["active"] == []
        (cfg,) = replies(c, Keys("alpha").cmd("config"), None)
        assert cfg["config"]["rig"]["name"] == "alpha"
        assert cfg["clock"]["period_s"] == 0.002
        assert cfg["telemetry"]["row_size"] == telemetry.ROW_SIZE
    finally:
        c.close()


def test_status_needs_no_control_tick(tmp_path: Path, secrets: Secrets) -> None:
    """`status` is answered on the I/O side from the mirrored state: it still answers while
    the control thread is blocked (the sim driver's stall knob, a hung bus) and no tick
    runs. (How fast it answers is a benchmark: `make bench`, zenoh_api.)"""
    with gripd_api(
        tmp_path,
        "lambda",
        secrets,
        "recording.enabled=false",
        "driver.faults.stall_after_s=1.0",
        "driver.faults.stall_s=6",
    ) as d:
        c = d.client("operator")
        try:

            def stalled() -> Any:
                a = c.call("lambda", "status")
                b = c.call("lambda", "status")
                return a["ok"] and b["ok"] and a["tick"] is not None and a["tick"] == b["tick"]

            wait_until(stalled, "two status replies with no tick between them", WAIT_S)
        finally:
            c.close()


def test_viewer_receives_state_telemetry_and_events(alpha: Daemon) -> None:
    c = alpha.client("viewer")
    got = {"state": Inbox(), "telemetry": Inbox(), "events": Inbox()}
    k = Keys("alpha")
    subs = [
        c.subscribe(getattr(k, name), lambda s, name=name: got[name].put(s.payload.to_bytes()))
        for name in got
    ]
    try:
        got["state"].wait(lambda items: len(items) >= 10, "10 state messages")
        got["telemetry"].wait(lambda items: len(items) >= 8, "8 telemetry messages")
        state = json.loads(got["state"].items[-1])
        assert state["rig"] == "alpha" and isinstance(state["seq"], int)
        rows = np.concatenate([telemetry.decode(m)[1] for m in got["telemetry"].items])
        assert np.all(np.diff(rows["tick"]) >= 1), "in order, no duplicates"
        assert telemetry.gaps(rows)[0] == 0, "no tick lost (the loop's own overruns aside)"
        assert len(got["telemetry"].items[0]) == telemetry.HEADER_SIZE + 25 * telemetry.ROW_SIZE
    finally:
        del subs
        c.close()


# ---------------------------------------------------------------------- security


def denied(c: Any, key: str) -> bool:
    """The query ends at once with no reply: the access control drops it, so it does not
    wait out its (here very long) timeout; a deadline far below that tells them apart."""
    got: list[dict[str, Any]] = []
    done = threading.Event()

    def query() -> None:
        got.extend(replies(c, key, b"{}", timeout_s=10 * WAIT_S))
        done.set()

    threading.Thread(target=query, daemon=True).start()
    return done.wait(WAIT_S) and got == []


def test_viewer_is_denied_every_mutating_command(alpha: Daemon) -> None:
    viewer = alpha.client("viewer")
    op = alpha.client("operator")
    try:
        before = op.call("alpha", "status")
        k = Keys("alpha")
        for verb in sorted(MUTATING_VERBS):
            assert denied(viewer, k.cmd(verb)), verb
            with pytest.raises(ApiRefusedError, match="access control"):
                viewer.call("alpha", verb)
        # wildcards do not sneak past: no mutating handler runs for them
        for key in ("gripd/alpha/cmd/*", "gripd/*/cmd/estop", "gripd/**"):
            for r in replies(viewer, key, b"{}"):
                assert r["ok"] is False or "applied_tick" not in r
        viewer.session.put(k.setpoint, b'{"arm_position_rad": 0.0}')
        after = op.call("alpha", "status")
        assert after["mode"] == before["mode"], "the viewer changed nothing"
        assert after["api"]["setpoints"] == before["api"]["setpoints"]
    finally:
        viewer.close()
        op.close()
    r = alpha.gripctl("move", "--position-rad", "0.1", "--duration-s", "1", user="viewer")
    assert r.returncode == 1 and "refused" in r.stderr and "access control" in r.stderr
    r = alpha.gripctl("--json", "status", user="viewer")
    assert r.returncode == 0 and json.loads(r.stdout)["rig"] == "alpha"


def test_user_without_a_role_sees_nothing(alpha: Daemon) -> None:
    c = alpha.client("guest")
    try:
        assert c.rigs(0.5) == []
        with pytest.raises(ApiUnreachableError):
            c.call("alpha", "status", timeout_s=0.5)
    finally:
        c.close()
    assert alpha.gripctl("status", user="guest").returncode == 3


def test_wrong_password_or_no_credentials_are_refused(alpha: Daemon, tmp_path: Path) -> None:
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    for auth in (["--user", "operator", "--password-file", str(wrong)], []):
        r = run_gripctl("--connect", alpha.endpoint, "--timeout", "1", *auth, "status")
        assert r.returncode == 1, r
        assert "refused the Zenoh session" in r.stderr
    # nobody there: a clear exit 3 (a hang would run into run_gripctl's deadline)
    r = run_gripctl("--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", "status")
    assert r.returncode == 3 and "no daemon reachable" in r.stderr
    assert run_gripctl("frobnicate").returncode == 2


def test_tls_with_client_certificates(alpha: Daemon, certs: Path) -> None:
    tls = next(e for e in _listen(alpha) if e.startswith("tls/"))
    good = {
        "tls_ca": str(certs / "ca.pem"),
        "tls_cert": str(certs / "client.pem"),
        "tls_key": str(certs / "client.key"),
    }
    c = alpha.client("viewer", endpoint=tls, **good)
    try:
        assert c.call("alpha", "status")["ok"]
    finally:
        c.close()
    bad = [
        {"tls_ca": good["tls_ca"]},  # no client certificate
        {**good, "tls_cert": str(certs / "rogue.pem"), "tls_key": str(certs / "rogue.key")},
        {**good, "tls_ca": str(certs / "rogue-ca.pem")},  # the server is not trusted
    ]
    for kw in bad:
        with pytest.raises(ApiRefusedError, match="refused the Zenoh session"):
            alpha.client("viewer", endpoint=tls, timeout_s=1.0, **kw)
    r = run_gripctl(
        "--connect", tls, "--tls-ca", good["tls_ca"], "--tls-cert", good["tls_cert"],
        "--tls-key", good["tls_key"], "--user", "viewer",
        "--password-file", str(alpha.secrets.password_files["viewer"]), "--rig", "alpha",
        "status",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr


def _listen(d: Daemon) -> list[str]:
    c = d.client("viewer")
    try:
        return list(c.call(d.name, "config")["config"]["api"]["listen"])
    finally:
        c.close()


# ---------------------------------------------------------------------- two rigs


def test_two_rigs_one_network_commands_go_to_the_named_one(alpha: Daemon, beta: Daemon) -> None:
    r = alpha.gripctl("--json", "list")
    assert r.returncode == 0, r.stderr
    listed = {row["rig"]: row["status"] for row in json.loads(r.stdout)}
    assert set(listed) == {"alpha", "beta"}
    assert listed["beta"]["mode"] == "active"
    c = alpha.client("operator")  # connected to alpha only: beta is reached through it
    try:
        r1 = c.call("beta", "deactivate")
        assert r1["ok"] and r1["mode"] == "inactive"
        assert c.call("beta", "status")["mode"] == "inactive"
        assert c.call("alpha", "status")["mode"] == "active", "only the named rig changed"
        assert c.call("beta", "activate")["ok"]  # put back (the fixture checks it)
    finally:
        c.close()
    # the first daemon enforces roles for the rigs behind it too
    v = alpha.client("viewer")
    try:
        with pytest.raises(ApiRefusedError):
            v.call("beta", "deactivate")
        assert v.call("beta", "status")["mode"] == "active"
    finally:
        v.close()


# ---------------------------------------------------------------------- bad input

#: (verb, payload, expected error code); beta is active and idle
BAD: list[tuple[str, bytes, str]] = [
    ("move", b'{"position_rad": 3.0, "duration_s": 1}', "out_of_range"),
    ("move", b'{"position_rad": 1.0, "duration_s": 0}', "out_of_range"),
    ("move", b'{"position_rad": 1.0}', "bad_argument"),
    ("torque", b'{"torque_nm": 0.5}', "out_of_range"),
    ("release", b'{"voltage_v": 0.2}', "out_of_range"),
    ("tare", b'{"ticks": 0}', "out_of_range"),
    ("tare", b'{"ticks": 2.5}', "bad_argument"),
    ("setpoint", b'{"arm_position_rad": -3}', "out_of_range"),
    ("setpoint", b'{"torque_nm": 1}', "out_of_range"),
    ("grasp", b'{"object_position_rad": 7}', "out_of_range"),
    ("grasp", b'{"grasp_torque_nm": 0.5}', "out_of_range"),
    ("grasp", b'{"hold_s": -1}', "out_of_range"),
    ("estop", b'{"reason": 5}', "bad_argument"),
]
for _verb in sorted(VERBS):
    BAD += [
        (_verb, b'{"x": 1', "bad_json"),
        (_verb, b"\xff\x00", "bad_json"),
        (_verb, b"[1, 2]", "bad_argument"),
        (_verb, b'{"not_an_argument": 1}', "bad_argument"),
        (_verb, b"x" * (65536 + 1), "too_large"),
    ]
    for _arg, _kind in ARGUMENTS[_verb].items():
        BAD += [
            (_verb, f'{{"{_arg}": NaN}}'.encode(), "bad_json"),
            (_verb, f'{{"{_arg}": Infinity}}'.encode(), "bad_json"),
            (_verb, f'{{"{_arg}": -1e999}}'.encode(), "bad_json"),
            (
                _verb,
                f'{{"{_arg}": {"1" if _kind == "string" else chr(34) + "1" + chr(34)}}}'.encode(),
                "bad_argument",
            ),
            (_verb, f'{{"{_arg}": null}}'.encode(), "bad_argument"),
        ]


def test_bad_input_for_every_verb_gets_exactly_one_error_reply(beta: Daemon) -> None:
    c = beta.client()
    k = Keys("beta")
    try:
        for verb, payload, code in BAD:
            got = replies(c, k.cmd(verb), payload)
            assert len(got) == 1, (verb, payload[:40], got)
            assert got[0]["ok"] is False, (verb, payload[:40], got)
            assert got[0]["error"]["code"] == code, (verb, payload[:40], got)
            assert got[0]["error"]["message"]
        for key in ("gripd/beta/cmd/launch", "gripd/beta/cmd/move/fast", "gripd/beta/cmd"):
            (got,) = replies(c, key, b"{}")
            assert got["error"]["code"] == "unknown_verb", key
        # a wildcard key: every verb it covers answers once; the commands refuse it
        got = replies(c, "gripd/beta/cmd/*", b"{}")
        assert len(got) == len(VERBS), got
        refused = [r for r in got if not r["ok"]]
        assert [r["error"]["code"] for r in refused] == ["bad_key"] * len(MUTATING_VERBS)
        assert all("applied_tick" not in r for r in got)
        st = c.call("beta", "status")
        assert st["mode"] == "active" and st["step"] == "idle" and st["faults"] == []
    finally:
        c.close()
    print(f"{len(BAD)} bad requests, each answered once")


def test_a_command_replies_once_after_the_control_thread_applied_it(rig: Daemon) -> None:
    c = rig.client()
    try:
        tick0 = c.call(rig.name, "status")["tick"]
        (r,) = replies(c, Keys(rig.name).cmd("move"), b'{"position_rad": 0.2, "duration_s": 0.5}')
        assert r["ok"] and r["applied_tick"] > tick0 and r["to_rad"] == 0.2
    finally:
        c.close()


def test_streamed_setpoints_reach_the_loop_and_the_deadman_holds(rig: Daemon) -> None:
    c = rig.client()
    k = Keys(rig.name)
    events = Inbox()
    sub = c.subscribe(k.events, lambda s: events.put(json.loads(s.payload.to_bytes())))
    try:
        n0 = c.call(rig.name, "status")["api"]
        for i in range(50):
            c.session.put(k.setpoint, json.dumps({"arm_position_rad": 0.001 * i}).encode())

        def at_the_last_setpoint() -> Any:
            s = c.call(rig.name, "status")
            return abs(s["arm"]["reference_rad"] - 0.049) < 1e-9 and s

        # the last setpoint is the arm's reference (the state mirror lags a tick or so)
        st = wait_until(at_the_last_setpoint, "the last setpoint applied", WAIT_S)
        assert st["api"]["setpoints"] == n0["setpoints"] + 50
        assert st["api"]["setpoints_refused"] == n0["setpoints_refused"], st["api"]
        # the stream stopped: the deadman (0.2 s of control time) holds the last setpoint
        events.wait(
            lambda items: any(e["kind"] == "info" and e["name"] == "deadman" for e in items),
            "the deadman's event",
        )
        assert at_the_last_setpoint()["mode"] == "active"
        c.session.put(k.setpoint, b'{"arm_position_rad": NaN}')
        wait_until(
            lambda: (
                c.call(rig.name, "status")["api"]["setpoints_refused"]
                == n0["setpoints_refused"] + 1
            ),
            "the NaN setpoint counted as refused",
            WAIT_S,
        )
    finally:
        sub.undeclare()
        c.close()


def test_config_is_redacted(beta: Daemon) -> None:
    c = beta.client("viewer")
    try:
        raw = json.dumps(c.call("beta", "config"))
    finally:
        c.close()
    auth = json.loads(raw)["config"]["api"]["auth"]
    assert auth["password_file"] == "<redacted>" and auth["user"] == "rig-beta"
    for secret in (*PASSWORDS.values(), *RIG_ACCOUNTS.values()):
        assert secret not in raw


# ---------------------------------------------------------------------- fuzzing

_ARG_NAMES = sorted({a for spec in ARGUMENTS.values() for a in spec})
_number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-3.0, 3.0),
    st.floats(0.0, 1.5),  # inside every range: such requests get applied
    st.floats(0.0, 1.5),
    st.integers(-(2**70), 2**70),
    st.sampled_from([-0.5, 2.0, 0.1, -0.1, 0.3, -0.3, 10.0, 0.05, 600.0]),
)
_value = st.one_of(
    _number, st.booleans(), st.none(), st.text(max_size=8), st.lists(_number, max_size=3)
)
_payload = st.one_of(
    st.binary(max_size=80),
    st.dictionaries(st.sampled_from(_ARG_NAMES), _value, max_size=4).map(
        lambda d: json.dumps(d, allow_nan=True).encode()
    ),
    st.dictionaries(st.text(max_size=6), _value, max_size=3).map(
        lambda d: json.dumps(d, allow_nan=True).encode()
    ),
    st.none(),
)


@st.composite
def _request(draw: st.DrawFn) -> tuple[str, bytes | None]:
    verb = draw(st.sampled_from([*sorted(VERBS), "launch", "setpoint-stream"]))
    spec = ARGUMENTS.get(verb.replace("-stream", ""), {})
    # a well-formed request with edge-heavy numbers (it may be applied), or anything
    shaped = st.fixed_dictionaries(
        {}, optional={name: _number for name, kind in spec.items() if kind != "string"}
    ).map(lambda d: json.dumps(d, allow_nan=True).encode())
    return verb, draw(st.one_of(shaped, shaped, _payload))


@settings(
    max_examples=200,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(request=_request())
def fuzz_once(c: Any, rig: str, request: tuple[str, bytes | None]) -> None:
    verb, payload = request
    k = Keys(rig)
    if verb == "setpoint-stream":
        c.session.put(k.setpoint, payload or b"")
        return
    got = replies(c, k.cmd(verb), payload)
    assert len(got) == 1, (verb, payload, got)
    assert "ok" in got[0]
    if not got[0]["ok"]:
        assert got[0]["error"]["code"] and got[0]["error"]["message"]
    st_ = c.call(rig, "status")
    if st_["mode"] == "fault":
        c.call(rig, "reset")
    if c.call(rig, "status")["mode"] == "inactive":
        c.call(rig, "activate")


def test_fuzzing_every_verb_never_crashes_and_never_exceeds_the_limits(rig: Daemon) -> None:
    c = rig.client()
    try:
        fuzz_once(c, rig.name)
        assert c.call(rig.name, "status")["ok"], "the daemon still answers"
    finally:
        c.close()
    rc, err, stats = rig.stop()
    assert rc == 0, err
    assert stats["io_closed_cleanly"]
    for secret in (*PASSWORDS.values(), *RIG_ACCOUNTS.values()):
        assert secret not in err
    rec = read_recording(rig.out / "recording.mcap")
    rows = rec.rows
    assert len(rows) == stats["loop"]["ticks"] + 1, "every tick recorded (+ the shutdown tick)"
    assert np.all(np.abs(rows["arm_voltage_v"]) <= 10.0)
    assert np.all(np.abs(rows["finger_voltage_v"]) <= 0.3)
    ref = rows["arm_reference_rad"]
    assert np.all((ref >= -0.5) & (ref <= 2.0)), (ref.min(), ref.max())
    assert np.all(np.abs(rows["torque_reference_nm"]) <= 0.1)
    commands = [e for e in rec.events if e["kind"] == "command"]
    print(f"fuzz: {len(commands)} commands applied, θ* in [{ref.min():.3f}, {ref.max():.3f}] rad")


# ---------------------------------------------------------------------- liveliness


def test_liveliness_vanishes_when_the_daemon_hangs_or_dies(
    tmp_path: Path, secrets: Secrets
) -> None:
    """SIGSTOP (hung, not dead: only the transport lease, api.lease_s, can tell), SIGCONT,
    SIGKILL: the token goes, comes back, goes. (How soon: `make bench`, zenoh_api.)"""
    with gripd_api(tmp_path, "kappa", secrets, "recording.enabled=false") as d:
        c = d.client("viewer")
        seen = Inbox()
        sub = c.watch_alive(lambda rig, up: seen.put(up) if rig == "kappa" else None)
        try:
            seen.wait(lambda ups: ups and ups[-1], "kappa alive")
            pids = d.pids()
            n = len(seen.items)
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            seen.wait(lambda ups: False in ups[n:], "kappa gone while stopped")
            n = len(seen.items)
            for pid in pids:
                os.kill(pid, signal.SIGCONT)
            seen.wait(lambda ups: True in ups[n:], "kappa back")
            n = len(seen.items)
            d.proc.send_signal(signal.SIGKILL)
            seen.wait(lambda ups: False in ups[n:], "kappa gone once killed")
        finally:
            sub.undeclare()
            c.close()


# ---------------------------------------------------------------------- start-up checks


@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ("api.auth.users_file=null", "api.auth.users_file: required"),
        ("api.auth.users_file=/nonexistent/users.txt", "cannot read /nonexistent/users.txt"),
        ("api.tls.enabled=true", "enabled TLS needs ca_file"),
    ],
)
def test_the_daemon_refuses_to_start_without_its_secrets(setting: str, needle: str) -> None:
    r = run_gripd("run", "--config", "configs/sim.yaml", "--set", setting, "--duration", "1")
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------- gripctl streams


def test_gripctl_watch_and_record(alpha: Daemon, tmp_path: Path) -> None:
    r = alpha.gripctl("--json", "watch", "--duration", "1", user="viewer")
    assert r.returncode == 0, r.stderr
    states = [json.loads(line) for line in r.stdout.splitlines()]
    seqs = [s["seq"] for s in states]
    assert len(seqs) >= 2 and seqs == sorted(set(seqs)), "a stream, in order, no duplicates"
    out = tmp_path / "rec.mcap"
    r = alpha.gripctl("--json", "record", "--duration", "1.5", "--out", str(out), user="viewer")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["lost"] == 0 and summary["ticks"] > 0, summary
    rec = read_recording(out)  # the format `gripd plot` reads
    assert len(rec.rows) == summary["ticks"] and telemetry.gaps(rec.rows)[0] == 0
    assert rec.config is not None and rec.config["rig"]["name"] == "alpha"


# ---------------------------------------------------------------------- the cycle ends


def exited(d: Daemon) -> str:
    """Why ``d`` is gone, if it is (for a failure's message)."""
    if d.proc.poll() is None:
        return ""
    _, err = d.proc.communicate(timeout=WAIT_S)
    return f"\ngripd {d.name} exited {d.proc.returncode}: {err[-2000:]}"


def test_full_paper_cycle_by_gripctl_activate_and_grasp_wait(cycle: Cycle) -> None:
    cycle.thread.join(180)
    assert not cycle.thread.is_alive(), "gripctl grasp --wait did not return"
    assert cycle.started is None, cycle.started
    activate = cycle.results[0]
    assert activate.returncode == 0, activate.stderr + exited(cycle.daemon)
    assert "activate: done at tick" in activate.stdout
    assert len(cycle.results) == 2
    grasp = cycle.results[1]
    assert grasp.returncode == 0, grasp.stdout + grasp.stderr + exited(cycle.daemon)
    out = grasp.stdout
    steps = re.findall(r"step\s+(\w+)", out)
    assert steps[0] in ("move_to_object", "approach"), out
    assert steps[-1] == "done" and "grasp_hold" in steps and "carry" in steps, out
    assert "grasp: held at t" in out
    path = cycle.daemon.out / "summary.json"  # written by the daemon when the cycle ended
    wait_until(path.exists, "the cycle's summary.json", WAIT_S)
    summary = json.loads(path.read_text())
    assert summary["impact_time_s"] is not None, summary
    assert summary["outcome"] == "held", summary
    # from the events: the I/O side may finish the cycle before the DONE tick's row
    assert summary["completed"] is True, summary
    assert math.isfinite(summary["torque_rms_error_rel"]), summary
    print(f"paper cycle by `gripctl grasp --wait`: {cycle.grasp_s:.1f} s")
