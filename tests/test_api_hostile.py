"""The API under hostile and careless clients, between real processes over loopback.

What one client may make the daemon hold (memory), and one rule for every key and
payload: the size limit before any parsing, wildcards refused for every command (query
or put), strings valid Unicode.  Every daemon here is the test's own.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gripd.api.protocol import Keys
from gripd.api.zconfig import MAX_MESSAGE_BYTES
from gripd.commands import VERBS
from tests.api_helpers import Daemon, Secrets, gripd_api, replies, wait_until, write_secrets
from tests.daemon_helpers import io_process, memory

pytestmark = pytest.mark.timeout(180)

#: a deadline for what must happen (the daemon answers in milliseconds)
WAIT_S = 30.0


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Secrets:
    return write_secrets(tmp_path_factory.mktemp("secrets"))


@pytest.fixture
def rig(tmp_path: Path, secrets: Secrets) -> Iterator[Daemon]:
    with gripd_api(tmp_path, "hostile", secrets, "recording.enabled=false") as d:
        c = d.client(timeout_s=WAIT_S)
        try:  # alive comes with the API; the sensors are verified a few ticks later
            wait_until(lambda: c.call(d.name, "status")["mode"] == "inactive", "inactive", WAIT_S)
        finally:
            c.close()
        yield d


def codes(c: Any, key: str, payload: bytes | None) -> list[str]:
    """The reply codes of one query (``ok`` or the error's code), one per reply."""
    got = replies(c, key, payload, timeout_s=WAIT_S)
    return ["ok" if r["ok"] else r["error"]["code"] for r in got]


# ---------------------------------------------------------------------- memory


def test_large_queries_from_viewers_leave_nothing_mapped_or_locked(rig: Daemon) -> None:
    """Zenoh's shared memory is on by default in a client: each session that sends
    payloads over 3 kB had the daemon map its 16 MB pool and mlock it (zenoh-shm locks
    every segment it maps), never released: 6 sessions x 50 queries of 70 kB grew the
    I/O process's VmLck from 0 to ~80 MB. The daemon's session has it off."""
    io = io_process(rig.proc.pid)
    before = memory(io)
    payload = b"{" + b" " * 70_000 + b"}"
    key = Keys(rig.name).cmd("status")
    for _ in range(6):
        c = rig.client("viewer", timeout_s=WAIT_S)  # shared memory as Zenoh ships it (on)
        try:
            for _ in range(50):
                assert codes(c, key, payload) == ["too_large"]
        finally:
            c.close()
    after = memory(io)
    assert after["locked"] == 0, after
    assert after["shmem"] - before["shmem"] < 8 * 1024, (before, after)


# ---------------------------------------------------------------------- one rule


def test_the_size_limit_comes_before_any_parsing_for_every_verb(rig: Daemon) -> None:
    """White space is a payload too: 70 kB of spaces was `ok` for `status`."""
    c = rig.client(timeout_s=WAIT_S)
    k = Keys(rig.name)
    try:
        for verb in sorted(VERBS):
            for payload in (b" " * 70_000, b"\n" * 65_537, b" " * (MAX_MESSAGE_BYTES // 2)):
                assert codes(c, k.cmd(verb), payload) == ["too_large"], (verb, len(payload))
        assert codes(c, k.cmd("status"), b" " * 65_536) == ["ok"], "at the limit: white space"
    finally:
        c.close()


def test_a_lone_surrogate_in_any_string_is_refused(rig: Daemon) -> None:
    """JSON's \\ud800 escape parses in Python to a string a strict parser cannot read back."""
    c = rig.client(timeout_s=WAIT_S)
    k = Keys(rig.name)
    try:
        for payload in (
            b'{"reason": "\\ud800"}',
            b'{"reason": "ok \\udfff"}',
            b'{"\\ud83d": "key"}',
        ):
            assert codes(c, k.cmd("estop"), payload) == ["bad_json"], payload
        st = c.call(rig.name, "status")
        assert st["mode"] == "inactive" and st["faults"] == [], "no e-stop went through"
        # a valid pair is one character, and comes back as valid UTF-8
        assert codes(c, k.cmd("estop"), b'{"reason": "\\ud83d\\ude00"}') == ["ok"]
        raw = next(iter(c.session.get(k.cmd("faults"), timeout=WAIT_S))).ok.payload.to_bytes()
        faults = json.loads(raw.decode("utf-8", errors="strict"))["faults"]
        assert next(f for f in faults if f["code"] == "estop")["message"] == "😀"
    finally:
        c.close()


def test_a_setpoint_put_on_a_wildcard_key_is_refused_counted_with_an_event(rig: Daemon) -> None:
    c = rig.client(timeout_s=WAIT_S)
    k = Keys(rig.name)
    events: list[dict[str, Any]] = []
    seen = threading.Condition()

    def on_event(sample: Any) -> None:
        ev = json.loads(sample.payload.to_bytes())
        if "seq" not in ev:
            return  # this session's own put on gripd/** (it matches the events key too)
        with seen:
            events.append(ev)
            seen.notify_all()

    sub = c.subscribe(k.events, on_event)
    try:
        assert c.call(rig.name, "activate")["ok"]
        hold_rad = c.call(rig.name, "status")["arm"]["reference_rad"]
        for key in ("gripd/*/setpoint", "gripd/**", f"gripd/{rig.name}/*"):
            c.session.put(key, b'{"arm_position_rad": 0.3}')
        api = wait_until(
            lambda: (a := c.call(rig.name, "status")["api"])["setpoints"] == 3 and a,
            "the three puts counted",
            WAIT_S,
        )
        assert api["setpoints_refused"] == 3 and api["wildcard_refused"] == 3, api
        assert api["last_setpoint_error"].startswith("bad_key: "), api
        with seen:
            assert seen.wait_for(
                lambda: any(e["name"] == "wildcard_refused" for e in events), WAIT_S
            ), events
        refused = next(e for e in events if e["name"] == "wildcard_refused")
        assert refused["kind"] == "info" and "setpoint put on gripd/" in refused["detail"]
        assert isinstance(refused["seq"], int), "numbered by the control thread like any event"
        assert c.call(rig.name, "status")["arm"]["reference_rad"] == hold_rad, "nothing moved"
        # the same through a wildcard query: refused and counted the same way
        assert "bad_key" in codes(c, "gripd/*/cmd/setpoint", b'{"arm_position_rad": 0.3}')
        assert c.call(rig.name, "status")["api"]["wildcard_refused"] == 4
        # and on the rig's own key the setpoint is taken
        c.session.put(k.setpoint, b'{"arm_position_rad": 0.3}')
        wait_until(
            lambda: c.call(rig.name, "status")["arm"]["reference_rad"] == 0.3,
            "the concrete setpoint applied",
            WAIT_S,
        )
    finally:
        sub.undeclare()
        c.close()


def test_a_command_that_does_nothing_sends_no_event_and_tare_in_fault_is_faulted(
    rig: Daemon,
) -> None:
    c = rig.client(timeout_s=WAIT_S)
    events: list[dict[str, Any]] = []
    seen = threading.Condition()

    def on_event(sample: Any) -> None:
        with seen:
            events.append(json.loads(sample.payload.to_bytes()))
            seen.notify_all()

    sub = c.subscribe(Keys(rig.name).events, on_event)
    try:
        assert c.call(rig.name, "activate")["ok"]
        again = c.call(rig.name, "activate")
        assert again["ok"] and again["note"] == "already active", again
        assert c.call(rig.name, "deactivate")["ok"]
        with seen:  # the deactivate's event: the activate's would have come before it
            assert seen.wait_for(
                lambda: any(e["kind"] == "command" and e["name"] == "deactivate" for e in events),
                WAIT_S,
            ), events
        commands = [e["name"] for e in events if e["kind"] == "command"]
        assert commands == ["activate", "deactivate"], events
        assert c.call(rig.name, "estop")["ok"]
        r = c.call(rig.name, "tare")
        assert r["error"]["code"] == "faulted", r
    finally:
        sub.undeclare()
        c.close()
