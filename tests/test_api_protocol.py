"""The API's pure parts: request parsing, argument checks, telemetry layout, Zenoh configs."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gripd.api import telemetry
from gripd.api.client import _host_port
from gripd.api.protocol import ARGUMENTS, check_args, encode, parse_payload
from gripd.api.zconfig import (
    MAX_MESSAGE_BYTES,
    REDACTED,
    ClientOptions,
    SecretFileError,
    access_control,
    client_config,
    preflight,
    read_users,
    redact,
    server_config,
)
from gripd.commands import (
    COMMAND_ERRORS,
    MUTATING_VERBS,
    QUERY_ERRORS,
    VERB_TABLE,
    VERBS,
    CommandError,
    possible_errors,
)
from gripd.config import ApiConfig, SequenceConfig
from gripd.control.sequence import Step
from gripd.ring import TICK_DTYPE, Flags

SEQ = SequenceConfig()
LIMIT = 65536


def code_of(raw: bytes | None, verb: str = "move") -> str:
    try:
        check_args(verb, parse_payload(raw, LIMIT), SEQ)
    except CommandError as exc:
        return exc.code
    return "ok"


# ---------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("raw", "code"),
    [
        (b'{"position_rad": NaN}', "bad_json"),
        (b'{"position_rad": Infinity}', "bad_json"),
        (b'{"position_rad": -Infinity}', "bad_json"),
        (b'{"position_rad": 1e999}', "bad_json"),
        (b'{"position_rad": 123456789012345678901234567890}', "bad_json"),
        (b'{"position_rad": 9007199254740993}', "bad_json"),
        (b"{", "bad_json"),
        (b"\xff\xfe", "bad_json"),
        (b"[" * 10_000, "bad_json"),
        (b"[1, 2]", "bad_argument"),
        (b'"text"', "bad_argument"),
        (b"null", "bad_argument"),
        (b'{"position_rad": "1.0"}', "bad_argument"),
        (b'{"position_rad": true}', "bad_argument"),
        (b'{"position_rad": null}', "bad_argument"),
        (b'{"position_rad": [1]}', "bad_argument"),
        (b'{"speed": 1}', "bad_argument"),
        (b'{"position_rad": 1.0, "duration_s": 2}', "ok"),
        (b"  ", "ok"),
        (None, "ok"),
    ],
)
def test_payloads_are_refused_with_their_code(raw: bytes | None, code: str) -> None:
    assert code_of(raw) == code


def test_a_payload_over_the_limit_is_too_large_before_parsing() -> None:
    raw = b'{"reason": "' + b"x" * LIMIT + b'"}'
    assert code_of(raw, "estop") == "too_large"
    assert code_of(b'{"reason": "short"}', "estop") == "ok"
    for blank in (b" ", b"\n", b"\t"):  # white space is a payload too
        assert code_of(blank * (LIMIT + 1), "status") == "too_large"
        assert code_of(blank * LIMIT, "status") == "ok"


@pytest.mark.parametrize(
    "raw",
    [
        b'{"reason": "\\ud800"}',
        b'{"reason": "a\\udfffb"}',
        b'{"\\udbff": 1}',
        b'{"reason": ["\\ud800"]}',
        b'{"a": {"b": "\\uDC00"}}',
    ],
)
def test_a_lone_surrogate_anywhere_is_bad_json(raw: bytes) -> None:
    assert code_of(raw, "estop") == "bad_json"


def test_valid_unicode_and_escaped_backslashes_pass() -> None:
    assert parse_payload(b'{"reason": "\\ud83d\\ude00"}', LIMIT) == {"reason": "\U0001f600"}
    assert parse_payload(b'{"reason": "\\\\ud800"}', LIMIT) == {"reason": "\\ud800"}
    assert code_of('{"reason": "é ✓"}'.encode(), "estop") == "ok"


def test_every_verb_refuses_unknown_arguments_and_wrong_types() -> None:
    for verb, spec in ARGUMENTS.items():
        assert code_of(b'{"no_such_argument": 1}', verb) == "bad_argument", verb
        for name, kind in spec.items():
            wrong = 1.5 if kind == "string" else "1"
            raw = json.dumps({name: wrong}).encode()
            assert code_of(raw, verb) == "bad_argument", (verb, name)


def test_unknown_verbs_are_unknown() -> None:
    with pytest.raises(CommandError) as exc:
        check_args("launch", {}, SEQ)
    assert exc.value.code == "unknown_verb"


def test_grasp_parameters_are_validated_and_sent_whole() -> None:
    out = check_args("grasp", {"object_position_rad": 1.0, "hold_s": 2}, SEQ)
    params = out["params"]
    assert params["object_position_rad"] == 1.0 and params["hold_s"] == 2.0
    assert set(params) == set(SequenceConfig.model_fields)
    assert SequenceConfig.model_construct(**params).move_duration_s == SEQ.move_duration_s
    assert check_args("grasp", {}, SEQ) == {}
    with pytest.raises(CommandError) as exc:
        check_args("grasp", {"hold_s": -1.0}, SEQ)
    assert exc.value.code == "out_of_range"
    with pytest.raises(CommandError):
        check_args("grasp", {"impact_debounce_ticks": 1.5}, SEQ)


def test_integral_floats_count_as_integers() -> None:
    assert check_args("tare", {"ticks": 50.0}, SEQ) == {"ticks": 50}


_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**60), 2**60)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=400)
@given(
    verb=st.sampled_from(sorted(VERBS)),
    value=_json,
    raw=st.binary(max_size=64),
    use_raw=st.booleans(),
)
def test_any_payload_gives_a_code_or_finite_json_safe_arguments(
    verb: str, value: object, raw: bytes, use_raw: bool
) -> None:
    payload = raw if use_raw else json.dumps(value, allow_nan=True).encode()
    try:
        out = check_args(verb, parse_payload(payload, LIMIT), SEQ)
    except CommandError as exc:
        assert exc.code in {"bad_json", "bad_argument", "out_of_range", "too_large"}
        return
    # what reaches the ring: strict JSON with finite numbers only
    text = json.dumps(out, allow_nan=False)
    assert len(text) < 4096

    def finite(v: object) -> bool:
        if isinstance(v, float):
            return math.isfinite(v)
        if isinstance(v, dict):
            return all(finite(x) for x in v.values())
        return True

    assert finite(out)


def test_replies_never_carry_nan() -> None:
    assert json.loads(encode({"ok": True, "x": float("nan"), "y": [float("inf")]})) == {
        "ok": True,
        "x": None,
        "y": [None],
    }


# ---------------------------------------------------------------------- telemetry


def test_telemetry_layout_is_the_documented_one() -> None:
    rows = np.zeros(3, dtype=TICK_DTYPE)
    rows["tick"] = [7, 8, 9]
    rows["arm_position_rad"] = [0.5, 0.25, -1.0]
    rows["flags"] = 0x1234
    rows["step"] = 8
    data = telemetry.encode(rows, seq=42, dropped=5)
    # golden: header bytes and the first row's leading fields, little-endian
    assert data[:24] == b"GTLM" + bytes.fromhex("0100 6800 03000000 05000000 2a00000000000000")
    assert len(data) == 24 + 3 * 104
    assert data[24:32] == (7).to_bytes(8, "little")
    assert data[24 + 8 * 3 : 24 + 8 * 4] == np.float64(0.5).tobytes()  # arm_position_rad
    head, back = telemetry.decode(data)
    assert (head.seq, head.dropped, head.row_count) == (42, 5, 3)
    assert back.tobytes() == rows.tobytes()


def test_gaps_tell_lost_ticks_from_the_loops_own_overruns() -> None:
    rows = np.zeros(6, dtype=TICK_DTYPE)
    rows["tick"] = [1, 2, 5, 6, 9, 10]
    rows["flags"][2] = int(Flags.OVERRUN)  # 3, 4 skipped by the loop; 7, 8 lost
    assert telemetry.gaps(rows) == (2, 2)


@pytest.mark.parametrize(
    "mangle",
    [
        lambda d: d[:10],
        lambda d: b"XXXX" + d[4:],
        lambda d: d[:-1],
        lambda d: d[:4] + b"\x02" + d[5:],
    ],
)
def test_bad_telemetry_is_refused(mangle) -> None:  # type: ignore[no-untyped-def]
    data = telemetry.encode(np.zeros(2, dtype=TICK_DTYPE), 0, 0)
    with pytest.raises(telemetry.TelemetryError):
        telemetry.decode(mangle(data))


# ---------------------------------------------------------------------- zenoh configs


def test_users_file_follows_zenoh_rules(tmp_path: Path) -> None:
    f = tmp_path / "users.txt"
    f.write_text("operator:a:b\n\nviewer: pw \n")
    assert read_users(f) == ["operator", "viewer"]
    f.write_text("# a comment\noperator:x\n")
    with pytest.raises(SecretFileError, match="line 1"):
        read_users(f)
    with pytest.raises(SecretFileError, match="cannot read"):
        read_users(tmp_path / "missing.txt")


def test_preflight_reports_every_missing_secret(tmp_path: Path) -> None:
    assert any("users_file: required" in p for p in preflight(ApiConfig()))
    api = ApiConfig.model_validate(
        {
            "listen": ["tls/127.0.0.1:1"],
            "auth": {"users_file": str(tmp_path / "nope"), "user": "x", "password_file": "/nope"},
            "tls": {"enabled": True, "ca_file": "/a", "cert_file": "/b", "key_file": "/c"},
        }
    )
    problems = preflight(api)
    assert len(problems) == 5, problems
    (tmp_path / "users").write_text("operator:x\n")
    api = ApiConfig.model_validate({"auth": {"users_file": str(tmp_path / "users")}})
    assert preflight(api) == ["api.auth.viewers: not in " + str(tmp_path / "users") + ": viewer"]


def test_acl_denies_viewers_every_mutating_verb_and_users_without_role_everything() -> None:
    acl = access_control(["operator"], ["viewer"], ["operator", "viewer", "guest"])
    assert acl["default_permission"] == "allow"
    rules = {r["id"]: r for r in acl["rules"]}
    denied = set(rules["viewer-no-commands"]["key_exprs"])
    assert denied == {f"gripd/*/cmd/{v}" for v in MUTATING_VERBS}
    assert "put" in rules["viewer-read-only"]["messages"]
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {"viewers": ["viewer"], "no-role": ["guest"]}
    assert all(r["permission"] == "deny" for r in acl["rules"])


def test_server_config_is_loopback_explicit_and_carries_the_lease(tmp_path: Path) -> None:
    (tmp_path / "users").write_text("operator:x\nviewer:y\n")
    (tmp_path / "pw").write_text("s3cret\n")
    api = ApiConfig.model_validate(
        {
            "auth": {
                "users_file": str(tmp_path / "users"),
                "user": "rig",
                "password_file": str(tmp_path / "pw"),
            },
            "connect": ["tcp/127.0.0.1:9"],
        }
    )
    conf = server_config(api)
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    # the lease its clients hold it to: 2 s, not Zenoh's 10 s nor the 0.5 s whose links a
    # busy host's stalls closed (docs/api.md, "The lease cuts both ways")
    assert conf["transport"]["link"]["tx"]["lease"] == 2000
    assert conf["transport"]["link"]["tx"]["keep_alive"] == 4
    assert conf["transport"]["auth"]["usrpwd"]["password"] == "s3cret"
    # what clients can make the daemon hold: no shared memory, sessions and messages capped
    assert conf["transport"]["shared_memory"]["enabled"] is False
    assert conf["transport"]["unicast"]["max_sessions"] == api.max_sessions == 32
    assert conf["transport"]["link"]["rx"]["max_message_size"] == MAX_MESSAGE_BYTES
    # every payload gripd may accept is well inside what Zenoh reassembles for it
    ApiConfig(max_payload_bytes=MAX_MESSAGE_BYTES // 2)
    with pytest.raises(ValueError, match="max_payload_bytes"):
        ApiConfig(max_payload_bytes=MAX_MESSAGE_BYTES // 2 + 1)
    import zenoh

    zenoh.Config.from_json5(json.dumps(conf))  # zenoh accepts it
    client = client_config(
        ClientOptions(user="u", password="p", tls_ca="ca.pem", tls_cert="c", tls_key="k")
    )
    assert client["mode"] == "client" and client["transport"]["link"]["tls"]["enable_mtls"]
    zenoh.Config.from_json5(json.dumps(client))


def test_redaction_removes_secrets_but_keeps_the_rest() -> None:
    cfg = {
        "api": {"auth": {"password_file": "/etc/pw", "users_file": "/etc/u", "user": "rig"}},
        "tls": {"key_file": "/k", "cert_file": "/c"},
        "x": [{"password": "p"}],
    }
    out = redact(cfg)
    assert out["api"]["auth"]["password_file"] == REDACTED
    assert out["tls"]["key_file"] == REDACTED and out["x"][0]["password"] == REDACTED
    assert out["api"]["auth"]["user"] == "rig" and out["tls"]["cert_file"] == "/c"


def test_endpoint_host_and_port() -> None:
    assert _host_port("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert _host_port("tls/[::1]:7448#iface=lo") == ("::1", 7448)
    assert _host_port("udp/127.0.0.1:1") is None


# ---------------------------------------------------------------------- docs/api.md


def test_api_md_lists_each_verbs_error_codes_from_the_verb_table() -> None:
    api = (Path(__file__).resolve().parent.parent / "docs" / "api.md").read_text()
    section = api.split("## Commands", 1)[1].split("\n### ", 1)[0]
    common = re.search(
        r"Any\nquery may be answered (.*?); any\nmutating verb also (.*?);", section, re.S
    )
    assert common, "the codes every query and every command may get"
    query, command = (re.findall(r"`([a-z_]+)`", g) for g in common.groups())
    assert tuple(query) == QUERY_ERRORS and tuple(command) == COMMAND_ERRORS
    rows = {
        m[1]: re.findall(r"`([a-z_]+)`", m[2])
        for m in re.finditer(r"^\| `([a-z_]+)` \|.*\| ([^|]*) \|$", section, re.M)
    }
    assert set(rows) == VERBS
    for verb in (v for v in VERB_TABLE if not v.internal):
        codes = possible_errors(verb)
        own = [c for c in codes if c not in QUERY_ERRORS + COMMAND_ERRORS]
        assert rows[verb.name] == own, verb.name
        expected = set(QUERY_ERRORS) | (set() if verb.read else set(COMMAND_ERRORS)) | set(own)
        assert set(codes) == expected, verb.name


def test_api_md_lists_the_steps_of_the_one_enum() -> None:
    api = (Path(__file__).resolve().parent.parent / "docs" / "api.md").read_text()
    section = api.split("### Steps", 1)[1].split("\n### ", 1)[0]
    rows = re.findall(r"^\| (\d+) \| `([a-z_]+)` \|", section, re.M)
    assert [(int(code), name) for code, name in rows] == [(int(s), s.name.lower()) for s in Step]


def test_the_router_has_the_daemons_bounds(tmp_path: Path) -> None:
    from gripd.api.zconfig import router_config
    from gripd.config import RouterSection

    (tmp_path / "users").write_text("operator:x\nviewer:y\n")
    conf = router_config(
        RouterSection.model_validate({"auth": {"users_file": str(tmp_path / "users")}})
    )
    assert conf["transport"]["shared_memory"]["enabled"] is False
    assert conf["transport"]["link"]["rx"]["max_message_size"] == MAX_MESSAGE_BYTES
    assert conf["transport"]["unicast"]["max_sessions"] == 256
    import zenoh

    zenoh.Config.from_json5(json.dumps(conf))
