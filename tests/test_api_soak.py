"""The soak, short: 20 sessions of hostile, malformed and valid traffic against a real daemon.

The traffic of tests/bench/api_soak.py (viewers and operators: 70 kB payloads, bad JSON,
bytes that are not UTF-8, lone surrogates, white space, wildcard queries and puts,
mutating queries the access control drops, subscribers declared and dropped, moves,
grasps, tares), as a number of requests per session instead of ten minutes, so that the
traffic, and the verdict, are the same on any host: every query gets exactly the replies
it must, every error code is one docs/api.md lists for its verb, the I/O process (which
hosts the API) locks nothing and holds no more than the documented bound above its idle
size (docs/api.md, "Limits": IO_PER_SESSION_MB a session), and the daemon exits 0.
Whether it stops growing is the benchmark's to show (ten minutes).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.api_helpers import (
    PASSWORDS,
    REPLY_TIMEOUT_S,
    Daemon,
    Secrets,
    gripd_api,
    wait_until,
    write_secrets,
)
from tests.bench.api_soak import IO_PER_SESSION_MB, RIG, Session, Tally, drive
from tests.daemon_helpers import io_process, memory

pytestmark = pytest.mark.timeout(600)

SESSIONS = 20
#: requests each session sends in the warm-up round, then in each measured round
WARMUP_STEPS = 10
STEPS = 15
ROUNDS = 3
#: how long a query waits for its reply: a harness bound (a reply ends the wait), long
#: because the I/O process runs at nice 10 and a busy host starves it (30 s ran out for 3
#: of 869 queries beside the other test processes at a load of 30)
SOAK_REPLY_TIMEOUT_S = 120.0


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Daemon]:
    secrets: Secrets = write_secrets(tmp_path / "secrets")
    with gripd_api(tmp_path, RIG, secrets) as d:
        c = d.client(timeout_s=REPLY_TIMEOUT_S)
        try:  # alive comes with the API; the sensors are verified a few ticks later
            wait_until(lambda: c.call(d.name, "status")["mode"] == "inactive", "inactive", 60)
            assert c.call(d.name, "activate")["ok"]
        finally:
            c.close()
        yield d


def test_twenty_hostile_sessions_get_one_reply_each_and_the_io_process_stays_bounded(
    rig: Daemon,
) -> None:
    io = io_process(rig.proc.pid)
    # the control process runs one thread: no OpenBLAS pool, no multiprocessing resource
    # sharer (each an 8 MB stack and a 64 MB malloc arena that its mlockall would lock)
    assert len(os.listdir(f"/proc/{rig.proc.pid}/task")) == 1
    idle = memory(io)
    control_locked = memory(rig.proc.pid)["locked"]
    tally, lock = Tally(), threading.Lock()
    roles = ["viewer" if i % 2 == 0 else "operator" for i in range(SESSIONS)]
    sessions = [
        Session(rig.endpoint, role, i, tally, lock, PASSWORDS[role], SOAK_REPLY_TIMEOUT_S)
        for i, role in enumerate(roles)
    ]
    try:
        drive(sessions, steps=WARMUP_STEPS)
        base = memory(io)
        after = []
        for _ in range(ROUNDS):
            drive(sessions, steps=STEPS)
            after.append(memory(io))
    finally:
        for s in sessions:
            s.close()
    assert tally.wrong == [], f"{len(tally.wrong)} of {tally.queries}: {tally.wrong[:10]}"
    assert tally.undeclared == [], sorted(set(tally.undeclared))
    assert tally.queries >= SESSIONS * (WARMUP_STEPS + ROUNDS * STEPS) // 2
    assert all(m["locked"] == 0 for m in [base, *after]), after
    held_mb = (max(m["rss"] for m in [base, *after]) - idle["rss"]) / 1024
    assert held_mb <= IO_PER_SESSION_MB * SESSIONS, (idle, base, after)
    assert memory(rig.proc.pid)["locked"] == control_locked
    code, err, _ = rig.stop()
    assert code == 0, err[-2000:]
