"""How a grasp sequence ends, on a real daemon: state, status, events and telemetry agree.

Each ending (done, release, deactivate, e-stop, a rig fault, the sequence's own timeout)
is driven over the API; then the four views must name the same final step (``done``,
``fault`` or ``cancelled``; its value in the telemetry rows), with exactly one final
``step`` event, and keep it through reset, activate and a move until the next grasp.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from gripd.api import telemetry
from gripd.api.client import Client
from gripd.api.protocol import Keys
from gripd.control.sequence import FINAL_STEPS, Step
from tests.api_helpers import Daemon, Secrets, gripd_api, wait_until, write_secrets

pytestmark = pytest.mark.timeout(300)

WAIT_S = 60.0
FINAL = {s.name.lower() for s in FINAL_STEPS}
#: a short cycle to a near object
SHORT = {"object_position_rad": 0.2, "move_duration_s": 0.5, "hold_s": 0.5,
         "return_duration_s": 0.5}  # fmt: skip
#: a slow move out, long enough to end it from outside
SLOW = {"object_position_rad": 0.6, "move_duration_s": 20.0}


def _json(sample: Any) -> Any:
    return json.loads(sample.payload.to_bytes())


def _rows(sample: Any) -> np.ndarray:
    return telemetry.decode(sample.payload.to_bytes())[1].copy()


class Views:
    """Events, states and telemetry rows of one rig, as a client receives them."""

    def __init__(self, c: Client, d: Daemon) -> None:
        self.daemon = d
        k = Keys(d.name)
        self.events: list[dict[str, Any]] = []
        self.states: list[dict[str, Any]] = []
        self.rows: list[np.ndarray] = []
        self.cond = threading.Condition()
        self.subs = [
            c.subscribe(k.events, lambda s: self._add(self.events, _json(s))),
            c.subscribe(k.state, lambda s: self._add(self.states, _json(s))),
            c.subscribe(k.telemetry, lambda s: self._add(self.rows, _rows(s))),
        ]

    def _add(self, into: list[Any], item: Any) -> None:
        with self.cond:
            into.append(item)
            self.cond.notify_all()

    def wait(self, what: str, predicate: Callable[[], Any]) -> Any:
        with self.cond:
            got = self.cond.wait_for(predicate, WAIT_S)
        if not got:
            exited = self.daemon.proc.poll()
            raise AssertionError(
                f"not within {WAIT_S} s: {what}; the last events: {self.events[-12:]}"
                + (f"; gripd exited {exited}" if exited is not None else "")
            )
        return got

    def steps_since(self, seq: int) -> list[dict[str, Any]]:
        with self.cond:
            return [e for e in self.events if e["seq"] >= seq and e["kind"] == "step"]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _final(events: list[dict[str, Any]]) -> dict[str, Any] | None:
    return next((e for e in events if e["kind"] == "step" and e["name"] in FINAL), None)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Daemon, Client, Views]]:
    secrets: Secrets = write_secrets(tmp_path_factory.mktemp("secrets"))
    # a low arm speed limit: a fast grasp move faults the rig (the "fault" ending)
    with gripd_api(
        tmp_path_factory.mktemp("steps"),
        "steps",
        secrets,
        "recording.enabled=false",
        "limits.arm_velocity_max_rad_s=1.5",
        realtime=True,
    ) as d:
        c = d.client(timeout_s=WAIT_S)
        views = Views(c, d)
        try:
            wait_until(lambda: c.call(d.name, "status")["mode"] == "inactive", "inactive", WAIT_S)
            yield d, c, views
        finally:
            views.close()
            c.close()


def _release(c: Client, rig: str) -> None:
    assert c.call(rig, "release")["ok"]


def _deactivate(c: Client, rig: str) -> None:
    assert c.call(rig, "deactivate")["ok"]


def _estop(c: Client, rig: str) -> None:
    assert c.call(rig, "estop", {"reason": "test"})["ok"]


ENDINGS: list[tuple[str, dict[str, Any], Callable[[Client, str], None] | None, str, str]] = [
    # (ending, grasp arguments, what ends it (None: the sequence itself), step, detail)
    ("done", SHORT, None, "done", ""),
    ("release", SLOW, _release, "cancelled", "release"),
    ("deactivate", SLOW, _deactivate, "cancelled", "deactivate"),
    ("estop", SLOW, _estop, "fault", "estop: test"),
    ("fault", {"object_position_rad": 1.3, "move_duration_s": 0.5}, None, "fault",
     "arm_velocity_limit: "),
    ("timeout", {**SHORT, "arrive_tolerance_rad": 1e-9, "arrive_timeout_s": 0.2}, None,
     "fault", "arm_not_arrived: "),
    ("no_object", {**SHORT, "approach_voltage_v": 0.0, "approach_timeout_s": 0.2}, None,
     "fault", "no_object: "),
]  # fmt: skip
#: each ending's outcome (gripd.control.sequence.OUTCOMES)
OUTCOME = {"done": "held", "release": "cancelled", "deactivate": "cancelled", "estop": "fault",
           "fault": "fault", "timeout": "fault", "no_object": "no_object"}  # fmt: skip


@pytest.mark.parametrize(("ending", "args", "end", "final", "detail"), ENDINGS)
def test_every_ending_is_one_final_step_in_all_four_views(
    rig: tuple[Daemon, Client, Views],
    ending: str,
    args: dict[str, Any],
    end: Callable[[Client, str], None] | None,
    final: str,
    detail: str,
) -> None:
    d, c, views = rig
    name = d.name
    st = c.call(name, "status")
    if st["mode"] == "fault":
        assert c.call(name, "reset")["ok"]
    c.call(name, "activate")
    home = c.call(name, "move", {"position_rad": 0.0, "duration_s": 1.0})
    assert home["ok"], home
    wait_until(lambda: abs(c.call(name, "status")["arm"]["position_rad"]) < 0.01, "home", WAIT_S)
    first = len(views.events)
    g = c.call(name, "grasp", args)
    assert g["ok"] and g["step"] == "move_to_object", g
    if end is not None:
        end(c, name)
    ev = views.wait(f"the final step of {ending}", lambda: _final(views.events[first:]))
    assert ev["name"] == final and ev["detail"].startswith(detail), ev
    assert ev["data"] == {"outcome": OUTCOME[ending]}, ev
    code = int(Step[final.upper()])
    # telemetry: the rows after the final event carry its step's value
    rows = views.wait(
        "telemetry after the ending",
        lambda: [r for batch in views.rows for r in batch if r["t_s"] > ev["t_s"] + 0.1],
    )
    assert {int(r["step"]) for r in rows} == {code}
    # state (published) and status (queried) name it
    state = views.wait(
        "a state after the ending",
        lambda: next((s for s in reversed(views.states) if (s["t_s"] or 0) > ev["t_s"]), None),
    )
    assert state["step"] == final
    assert state["outcome"] == OUTCOME[ending]
    st = c.call(name, "status")
    assert st["step"] == final and st["outcome"] == OUTCOME[ending], st
    # it stays through reset, activate and a move, until the next grasp
    if c.call(name, "status")["mode"] == "fault":
        assert c.call(name, "reset")["ok"]
    c.call(name, "activate")
    here = c.call(name, "status")["arm"]["reference_rad"]
    assert c.call(name, "move", {"position_rad": here, "duration_s": 0.2})["ok"]
    st = c.call(name, "status")
    assert st["step"] == final and st["outcome"] == OUTCOME[ending], st
    later = views.wait(
        "telemetry after the move",
        lambda: [r for batch in views.rows[-3:] for r in batch if r["t_s"] > st["t_s"]],
    )
    assert {int(r["step"]) for r in later} == {code}
    steps = views.steps_since(views.events[first]["seq"])
    finals = [e for e in steps if e["name"] in FINAL]
    assert finals == [ev], steps


@pytest.mark.parametrize(
    ("args", "code", "outcome"),
    [(SHORT, 0, "held"), ({**SHORT, "approach_voltage_v": 0.0, "approach_timeout_s": 0.2}, 1,
      "no_object")],
)  # fmt: skip
def test_grasp_wait_ends_with_the_outcome(
    rig: tuple[Daemon, Client, Views], args: dict[str, Any], code: int, outcome: str
) -> None:
    """`gripctl grasp --wait --json`: its last line is the outcome; exit 0 only when held."""
    d, c, _views = rig
    if c.call(d.name, "status")["mode"] == "fault":
        assert c.call(d.name, "reset")["ok"]
    assert c.call(d.name, "activate")["ok"]
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in args.items()]
    r = d.gripctl("--json", "grasp", *flags, "--wait", "--wait-timeout", "60")
    assert r.returncode == code, r.stderr
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["outcome"] == outcome, r.stdout
    assert last["end"] == ("done" if outcome == "held" else "fault"), last
    if code:
        assert f"the grasp ended {outcome}" in r.stderr, r.stderr
