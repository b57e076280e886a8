"""A fleet behind a router: `gripd router` (ACL on it), three daemons, clients only at the router.

Real processes on loopback, free ports, no scouting: the router listens; each daemon is a
Zenoh client of the router (``api.mode: client``, listening on nothing) authenticated as
an operator account; gripctl and the test's clients connect only to the router.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from gripd.api.protocol import Keys
from gripd.commands import MUTATING_VERBS
from gripd.errors import ApiRefusedError
from tests.api_helpers import (
    REPO,
    Daemon,
    behind,
    free_port,
    gripd_api,
    replies,
    run_gripd,
    start_router,
    wait_alive,
    wait_until,
    write_secrets,
)
from tests.daemon_helpers import reap

pytestmark = pytest.mark.timeout(240)

RIGS = ("rig1", "rig2", "rig3")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, Daemon]]]:
    tmp = tmp_path_factory.mktemp("fleet")
    secrets = write_secrets(tmp / "secrets")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = start_router(endpoint, secrets)
        stack.callback(reap, router)
        rigs = {}
        for name in RIGS:
            d = stack.enter_context(
                gripd_api(tmp / name, name, secrets, *behind(endpoint, secrets), wait=False)
            )
            d.endpoint = endpoint  # every client talks to the router, never to a daemon
            rigs[name] = d
        for d in rigs.values():
            wait_alive(d)
        yield endpoint, rigs


def test_gripctl_list_sees_every_rig_through_the_router(
    fleet: tuple[str, dict[str, Daemon]],
) -> None:
    _, rigs = fleet
    for user in ("operator", "viewer"):
        r = rigs["rig1"].gripctl("--json", "list", user=user)
        assert r.returncode == 0, r.stderr
        listed = json.loads(r.stdout)
        assert sorted(x["rig"] for x in listed) == list(RIGS)
        assert all(x["status"]["ok"] for x in listed)


def test_the_roles_hold_at_the_router_for_every_rig(fleet: tuple[str, dict[str, Daemon]]) -> None:
    _, rigs = fleet
    d = rigs["rig1"]
    op, viewer = d.client("operator"), d.client("viewer")
    try:
        for rig in RIGS:
            k = Keys(rig)
            for verb in sorted(MUTATING_VERBS):
                assert replies(viewer, k.cmd(verb), b"{}") == [], (rig, verb)
            with pytest.raises(ApiRefusedError, match="access control"):
                viewer.call(rig, "activate")
            before = op.call(rig, "status")
            viewer.session.put(k.setpoint, b'{"arm_position_rad": 0.0}')
            assert viewer.call(rig, "status")["ok"]  # reading is allowed
            # the operator commands the same rig through the same router
            r = op.call(rig, "activate")
            assert r["ok"] and r["mode"] == "active", r
            assert op.call(rig, "deactivate")["ok"]
            after = op.call(rig, "status")
            assert after["api"]["setpoints"] == before["api"]["setpoints"], "viewer put dropped"
    finally:
        viewer.close()
        op.close()
    r = d.gripctl(
        "--rig", "rig2", "move", "--position-rad", "0.1", "--duration-s", "1", user="viewer"
    )
    assert r.returncode == 1 and "access control" in r.stderr


def test_liveliness_follows_a_killed_daemon(
    fleet: tuple[str, dict[str, Daemon]], tmp_path: Path
) -> None:
    """A fourth daemon of this test's own joins the fleet and is killed (the fleet's three
    stay as they are for the other tests, in any order)."""
    endpoint, rigs = fleet
    secrets = rigs["rig1"].secrets
    c = rigs["rig1"].client("viewer")
    seen: list[tuple[float, str, bool]] = []
    sub = c.watch_alive(lambda rig, up: seen.append((time.monotonic(), rig, up)))
    try:
        with gripd_api(tmp_path, "rig4", secrets, *behind(endpoint, secrets), wait=False) as d:
            d.endpoint = endpoint
            wait_alive(d)
            t0 = time.monotonic()
            for pid in d.pids():
                os.kill(pid, signal.SIGKILL)
            gone = wait_until(
                lambda: [t for t, rig, up in seen if rig == "rig4" and not up], "rig4 gone", 30
            )[0]
        # the fleet's three are still there; the first liveliness query after a peer
        # vanished once came back empty at once (a loaded host, the router's routes being
        # redone): the three must be seen again, not at the first query
        wait_until(lambda: sorted(c.rigs()) == list(RIGS), "the fleet's three rigs seen", 30)
    finally:
        del sub
        c.close()
    print(f"router: rig4 gone {1e3 * (gone - t0):.0f} ms after SIGKILL")
    r = rigs["rig1"].gripctl("--json", "list", user="viewer")
    assert sorted(x["rig"] for x in json.loads(r.stdout)) == list(RIGS)


def test_the_router_refuses_a_bad_config(tmp_path: Path) -> None:
    r = run_gripd("router", "--config", str(REPO / "configs/router.yaml"),
                  "--set", "router.auth.viewers=[nobody]")  # fmt: skip
    assert r.returncode == 2 and "router.auth.viewers: not in" in r.stderr
    r = run_gripd("router", "--config", str(REPO / "configs/router.yaml"),
                  "--set", "router.listen=[tls/127.0.0.1:1]")  # fmt: skip
    assert r.returncode == 2 and "tls/ endpoints are not supported" in r.stderr
    assert "Traceback" not in r.stderr
