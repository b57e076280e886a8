"""The Zenoh API between real processes over loopback: `gripd run` daemons, gripctl, clients.

Three daemons serve the module (started once, honest to share: each test leaves them
as it found them or says what it changed):

* ``alpha``: tcp and mutual-TLS endpoints; runs the paper's grasp cycle, driven by
  ``gripctl grasp --wait`` in the background from the first test to the last;
* ``beta``: connects to alpha (as the operator account ``rig-beta``), so one client on
  alpha sees two rigs; takes the bad input and the fuzzing, then is stopped and its
  recording checked against the limits;
* ``kappa``: SIGSTOPped and SIGKILLed for the liveliness test.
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
from collections.abc import Iterator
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
    write_secrets,
)

pytestmark = pytest.mark.timeout(180)


# ---------------------------------------------------------------------- daemons


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Secrets:
    return write_secrets(tmp_path_factory.mktemp("secrets"))


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def alpha(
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
        realtime=True,
    ) as d:
        yield d


@pytest.fixture(scope="module")
def beta(
    tmp_path_factory: pytest.TempPathFactory, secrets: Secrets, alpha: Daemon
) -> Iterator[Daemon]:
    with gripd_api(
        tmp_path_factory.mktemp("beta"),
        "beta",
        secrets,
        f"api.connect=[{alpha.endpoint}]",
        "api.auth.user=rig-beta",
        f"api.auth.password_file={secrets.password_files['rig-beta']}",
    ) as d:
        c = d.client()
        assert c.call("beta", "activate")["ok"]
        c.close()
        yield d


class Cycle:
    """`gripctl activate` then `gripctl grasp --wait` against alpha, in a thread."""

    def __init__(self, alpha: Daemon) -> None:
        self.results: list[subprocess.CompletedProcess[str]] = []
        self.grasp_s = 0.0
        self.thread = threading.Thread(target=self._run, args=(alpha,), daemon=True)
        self.thread.start()

    def _run(self, alpha: Daemon) -> None:
        self.results.append(alpha.gripctl("activate"))
        if self.results[0].returncode == 0:
            t = time.monotonic()
            self.results.append(
                alpha.gripctl("grasp", "--wait", "--wait-timeout", "90", timeout_s=120)
            )
            self.grasp_s = time.monotonic() - t


@pytest.fixture(scope="module")
def cycle(alpha: Daemon) -> Cycle:
    return Cycle(alpha)


def wait_for(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"not within {timeout_s} s: {what}")


# ---------------------------------------------------------------------- the cycle starts


def test_gripctl_starts_the_paper_cycle(alpha: Daemon, cycle: Cycle) -> None:
    c = alpha.client("viewer")
    try:
        st = wait_for(
            lambda: (s := c.call("alpha", "status"))["step"] != "idle" and s,
            30,
            "alpha's grasp sequence running",
        )
    finally:
        c.close()
    assert st["mode"] == "active" and st["step"] in ("move_to_object", "approach")
    assert cycle.results[0].returncode == 0, cycle.results[0].stderr
    assert "activate: done at tick" in cycle.results[0].stdout


# ---------------------------------------------------------------------- reading


def test_status_faults_config_answer_once_from_the_io_side(alpha: Daemon) -> None:
    c = alpha.client("viewer")
    try:
        (st,) = replies(c, Keys("alpha").cmd("status"), None)
        assert st["ok"] and st["rig"] == "alpha"
        assert set(st["arm"]) == {"position_rad", "reference_rad", "voltage_v"}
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

            wait_for(stalled, 20, "two status replies with no tick between them")
        finally:
            c.close()


def test_viewer_receives_state_telemetry_and_events(alpha: Daemon) -> None:
    c = alpha.client("viewer")
    got: dict[str, list[bytes]] = {"state": [], "telemetry": [], "events": []}
    k = Keys("alpha")
    subs = [
        c.subscribe(getattr(k, name), lambda s, name=name: got[name].append(s.payload.to_bytes()))
        for name in got
    ]
    try:
        wait_for(lambda: len(got["state"]) >= 10 and len(got["telemetry"]) >= 8, 10, "streams")
        state = json.loads(got["state"][-1])
        assert state["rig"] == "alpha" and isinstance(state["seq"], int)
        rows = np.concatenate([telemetry.decode(m)[1] for m in got["telemetry"]])
        assert np.all(np.diff(rows["tick"]) >= 1), "in order, no duplicates"
        assert telemetry.gaps(rows)[0] == 0, "no tick lost (the loop's own overruns aside)"
        assert len(got["telemetry"][0]) == telemetry.HEADER_SIZE + 25 * telemetry.ROW_SIZE
    finally:
        del subs
        c.close()


# ---------------------------------------------------------------------- security


def test_viewer_is_denied_every_mutating_command(alpha: Daemon) -> None:
    viewer = alpha.client("viewer")
    op = alpha.client("operator")
    try:
        before = op.call("alpha", "status")
        k = Keys("alpha")
        for verb in sorted(MUTATING_VERBS):
            t = time.perf_counter()
            assert replies(viewer, k.cmd(verb), b"{}") == [], verb
            # denial is immediate (the query ends with no reply), not a timeout
            assert time.perf_counter() - t < 0.5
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
    assert alpha.gripctl("--rig", "alpha", "status", user="guest").returncode == 3


def test_wrong_password_or_no_credentials_are_refused(alpha: Daemon, tmp_path: Path) -> None:
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    for auth in (["--user", "operator", "--password-file", str(wrong)], []):
        r = run_gripctl("--connect", alpha.endpoint, *auth, "status")
        assert r.returncode == 1, r
        assert "refused the Zenoh session" in r.stderr
    t = time.monotonic()
    r = run_gripctl("--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", "status")
    assert r.returncode == 3 and "no daemon reachable" in r.stderr
    assert time.monotonic() - t < 5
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
            alpha.client("viewer", endpoint=tls, **kw)
    r = run_gripctl(
        "--connect", tls, "--tls-ca", good["tls_ca"], "--tls-cert", good["tls_cert"],
        "--tls-key", good["tls_key"], "--user", "viewer",
        "--password-file", str(alpha.secrets.password_files["viewer"]), "status",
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
        alpha_before = c.call("alpha", "status")
        r1 = c.call("beta", "deactivate")
        assert r1["ok"] and r1["mode"] == "inactive"
        assert c.call("beta", "status")["mode"] == "inactive"
        assert c.call("alpha", "status")["mode"] == alpha_before["mode"] == "active"
        assert c.call("beta", "activate")["ok"]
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


def test_a_command_replies_once_after_the_control_thread_applied_it(beta: Daemon) -> None:
    c = beta.client()
    try:
        tick0 = c.call("beta", "status")["tick"]
        (r,) = replies(c, Keys("beta").cmd("move"), b'{"position_rad": 0.2, "duration_s": 0.5}')
        assert r["ok"] and r["applied_tick"] > tick0 and r["to_rad"] == 0.2
        time.sleep(0.6)
        (r,) = replies(c, Keys("beta").cmd("move"), b'{"position_rad": 0.0, "duration_s": 0.5}')
        assert r["ok"]
        time.sleep(0.6)
    finally:
        c.close()


def test_streamed_setpoints_reach_the_loop_and_the_deadman_holds(beta: Daemon) -> None:
    c = beta.client()
    k = Keys("beta")
    try:
        n0 = c.call("beta", "status")["api"]["setpoints"]
        for i in range(50):  # 100 Hz for 0.5 s, well inside the 0.2 s deadman
            c.session.put(k.setpoint, json.dumps({"arm_position_rad": 0.001 * i}).encode())
            time.sleep(0.01)
        # the last setpoint is the arm's reference (the state mirror lags a tick or so)
        st = wait_for(
            lambda: (
                abs((s := c.call("beta", "status"))["arm"]["reference_rad"] - 0.049) < 1e-9 and s
            ),
            5,
            "the last setpoint applied",
        )
        assert st["api"]["setpoints"] == n0 + 50
        assert st["api"]["setpoints_refused"] == 0, st["api"]
        c.session.put(k.setpoint, b'{"arm_position_rad": NaN}')
        wait_for(
            lambda: c.call("beta", "status")["api"]["setpoints_refused"] == 1, 5, "refused count"
        )
        assert c.call("beta", "move", {"position_rad": 0.0, "duration_s": 0.3})["ok"]
        time.sleep(0.4)
    finally:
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
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(request=_request())
def fuzz_once(c: Any, request: tuple[str, bytes | None]) -> None:
    verb, payload = request
    k = Keys("beta")
    if verb == "setpoint-stream":
        c.session.put(k.setpoint, payload or b"")
        return
    got = replies(c, k.cmd(verb), payload)
    assert len(got) == 1, (verb, payload, got)
    assert "ok" in got[0]
    if not got[0]["ok"]:
        assert got[0]["error"]["code"] and got[0]["error"]["message"]
    st_ = c.call("beta", "status")
    if st_["mode"] == "fault":
        c.call("beta", "reset")
    if c.call("beta", "status")["mode"] == "inactive":
        c.call("beta", "activate")


def test_fuzzing_every_verb_never_crashes_and_never_exceeds_the_limits(beta: Daemon) -> None:
    c = beta.client()
    try:
        fuzz_once(c)
        assert c.call("beta", "status")["ok"], "the daemon still answers"
    finally:
        c.close()
    rc, err, stats = beta.stop()
    assert rc == 0, err
    assert stats["io_closed_cleanly"]
    for secret in (*PASSWORDS.values(), *RIG_ACCOUNTS.values()):
        assert secret not in err
    rec = read_recording(beta.out / "recording.mcap")
    rows = rec.rows
    assert len(rows) > 1000
    assert np.all(np.abs(rows["arm_voltage_v"]) <= 10.0)
    assert np.all(np.abs(rows["finger_voltage_v"]) <= 0.3)
    ref = rows["arm_reference_rad"]
    assert np.all((ref >= -0.5) & (ref <= 2.0)), (ref.min(), ref.max())
    assert np.all(np.abs(rows["torque_reference_nm"]) <= 0.1)
    commands = [e for e in rec.events if e["kind"] == "command"]
    print(f"fuzz: {len(commands)} commands applied, θ* in [{ref.min():.3f}, {ref.max():.3f}] rad")


# ---------------------------------------------------------------------- liveliness


def test_liveliness_vanishes_within_a_second_of_sigstop_and_sigkill(
    tmp_path: Path, secrets: Secrets
) -> None:
    with gripd_api(tmp_path, "kappa", secrets, "recording.enabled=false") as d:
        c = d.client("viewer")
        seen: list[tuple[float, bool]] = []
        sub = c.watch_alive(
            lambda rig, up: seen.append((time.monotonic(), up)) if rig == "kappa" else None
        )
        try:
            wait_for(lambda: seen and seen[-1][1], 5, "kappa alive")
            pids = d.pids()
            # hung (not dead): only the transport lease (api.lease_s = 0.5) can tell
            t0 = time.monotonic()
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            gone = wait_for(lambda: [t for t, up in seen if not up and t > t0], 5, "gone")[0]
            stop_s = gone - t0
            for pid in pids:
                os.kill(pid, signal.SIGCONT)
            wait_for(lambda: seen[-1][1], 10, "kappa back")
            t1 = time.monotonic()
            d.proc.send_signal(signal.SIGKILL)
            gone = wait_for(lambda: [t for t, up in seen if not up and t > t1], 5, "gone")[0]
            kill_s = gone - t1
        finally:
            del sub
            c.close()
    print(
        f"liveliness: gone {stop_s * 1e3:.0f} ms after SIGSTOP, {kill_s * 1e3:.0f} ms after SIGKILL"
    )
    assert stop_s < 1.0 and kill_s < 1.0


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
    assert len(states) >= 30 and states[-1]["seq"] > states[0]["seq"]
    out = tmp_path / "rec.mcap"
    r = alpha.gripctl("--json", "record", "--duration", "1.5", "--out", str(out), user="viewer")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["lost"] == 0 and summary["ticks"] >= 600, summary
    rec = read_recording(out)  # the format `gripd plot` reads
    assert len(rec.rows) == summary["ticks"] and telemetry.gaps(rec.rows)[0] == 0
    assert rec.config is not None and rec.config["rig"]["name"] == "alpha"


# ---------------------------------------------------------------------- the cycle ends


def test_full_paper_cycle_by_gripctl_grasp_wait(alpha: Daemon, cycle: Cycle) -> None:
    cycle.thread.join(120)
    assert len(cycle.results) == 2
    grasp = cycle.results[1]
    assert grasp.returncode == 0, grasp.stdout + grasp.stderr
    out = grasp.stdout
    steps = re.findall(r"step\s+(\w+)", out)
    assert steps[-1] == "done" and "grasp_hold" in steps and "carry" in steps, out
    assert "grasp: done at t" in out
    path = alpha.out / "summary.json"  # written by the daemon when the cycle ended
    wait_for(path.exists, 10, "the cycle's summary.json")
    summary = json.loads(path.read_text())
    assert summary["impact_time_s"] is not None, summary
    assert math.isfinite(summary["torque_rms_error_rel"]), summary
    print(f"paper cycle by `gripctl grasp --wait`: {cycle.grasp_s:.1f} s")
