"""Graded health (gripd.health): warnings below faults, with hysteresis, raised and
cleared from the loop's figures once a second; in STATUS=, the registry and the events."""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from gripd.config import Config
from gripd.drivers.boards import BoardDriver
from gripd.drivers.protocol import ARM_STATUS_ID, encode_arm_status
from gripd.drivers.sim import SimDriver
from gripd.faults import CODES
from gripd.health import CLEAR_WINDOWS, Grade, Health
from gripd.recording import read_recording
from gripd.supervisor import Mode, Supervisor
from tests.api_helpers import wait_until
from tests.daemon_helpers import gripd_run, io_process
from tests.wire_helpers import rig_over_a_pty

TICKS_PER_S = 500


def test_a_grade_raises_at_its_threshold_and_clears_only_after_calm_windows() -> None:
    g = Grade("overruns")
    hi, lo = CODES["overruns"].raise_at, CODES["overruns"].clear_at
    assert hi is not None and lo is not None
    assert g.update(hi * 0.9) is None  # below: nothing
    assert g.update(hi) is True  # raised
    assert g.update(hi * 0.5) is None  # between the two thresholds: still raised
    for _ in range(CLEAR_WINDOWS - 1):
        assert g.update(lo) is None
    assert g.update(hi) is None  # a bad second again: the calm count restarts
    for _ in range(CLEAR_WINDOWS - 1):
        assert g.update(0.0) is None
    assert g.update(0.0) is False  # cleared
    assert g.update(hi * 0.9) is None


def test_lost_readings_warn_and_clear_in_process() -> None:
    cfg = Config.model_validate({"safety": {"stale_ticks": 20}})
    driver = SimDriver(cfg)
    driver.open()
    sup = Supervisor(cfg, driver, verify_ticks=3)
    loop = SimpleNamespace(ticks_run=0, overruns=0)
    health = Health(sup, loop, lambda: 0, 0.002)  # type: ignore[arg-type]

    def second() -> None:
        for _ in range(TICKS_PER_S):
            sup.tick(loop.ticks_run)
            loop.ticks_run += 1
        health.check()

    second()
    assert sup.mode is Mode.INACTIVE and sup.faults.warnings == []
    driver.faults.drop_probability = 0.05
    second()
    assert sup.faults.warnings == ["readings_lost"] and sup.faults.active == []
    rec = next(r for r in sup.faults.as_dict()["warning_records"] if r["code"] == "readings_lost")
    assert (
        "readings lost or late" in rec["message"] and rec["cause"] == CODES["readings_lost"].cause
    )
    driver.faults.drop_probability = 0.0
    for _ in range(CLEAR_WINDOWS - 1):
        second()
        assert sup.faults.warnings == ["readings_lost"]
    second()
    assert sup.faults.warnings == []
    kinds = [(e["kind"], e["name"]) for e in sup.events if e["kind"].startswith("warning")]
    assert kinds == [("warning", "readings_lost"), ("warning_cleared", "readings_lost")]


def test_io_lag_and_overruns_warn_and_clear_with_hysteresis() -> None:
    cfg = Config.model_validate({})
    driver = SimDriver(cfg)
    driver.open()
    sup = Supervisor(cfg, driver, verify_ticks=3)
    loop = SimpleNamespace(ticks_run=0, overruns=0)
    lag = [0]
    health = Health(sup, loop, lambda: lag[0], 0.002)  # type: ignore[arg-type]
    health.check()
    script = [  # (ticks run, skipped, I/O lag in ticks) per second, warnings after it
        (500, 0, 3, []),
        (250, 250, 3, ["overruns"]),  # a half-second stall
        (500, 0, 700, ["overruns", "io_lag"]),  # the I/O process 1.4 s behind
        (500, 0, 300, ["overruns", "io_lag"]),  # 0.6 s: below raise_at, above clear_at
        (500, 0, 100, ["io_lag"]),  # overruns' third calm second: it clears
        (500, 0, 5, ["io_lag"]),
        (500, 0, 5, []),  # io_lag's third calm second (the 0.6 s one was not calm)
    ]
    for ran, skipped, io, expected in script:
        loop.ticks_run += ran
        loop.overruns += skipped
        lag[0] = io
        health.check()
        assert sorted(sup.faults.warnings) == sorted(expected), (ran, skipped, io)
    assert sup.faults.active == [] and sup.mode is Mode.UNCONFIGURED  # outputs untouched


class _Wire(BoardDriver[Any]):
    """The board protocol with a wire that goes nowhere: frames are handed in by the test."""

    kind = "serial"

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _send(self, arbitration_id: int, data: bytes) -> int:
        return 0

    def _receive(self) -> None:
        pass

    def _wait_rx(self, timeout_s: float) -> None:
        pass


def test_board_status_frames_confirm_our_commands_or_not() -> None:
    from gripd.config import SerialDriverConfig

    _Wire.config_type = SerialDriverConfig
    cfg = Config.model_validate({"driver": {"kind": "serial", "port": "/dev/null"}})
    drv = _Wire(cfg)
    drv.open()
    for tick in range(300):
        drv.sync(tick)
        drv.read()
        drv.write(drv._zero)
        last = tick if tick < 200 else 150  # from tick 200 on the board takes none of them
        drv._on_frame(ARM_STATUS_ID, encode_arm_status(0, 0, tick & 0xFF, last & 0xFF), 0.0)
    errors, confirmed, unconfirmed = drv.counters()
    assert (errors, confirmed, unconfirmed) == (0, 200, 100)


def test_commands_lost_on_the_way_to_the_boards_warn_commands_unconfirmed(
    tmp_path: Path,
) -> None:
    """Two processes over a pty: the emulator loses a fifth of the command frames before
    the boards see them, so the boards' status frames carry a LAST_CMD_COUNTER behind
    ours, and gripd warns commands_unconfirmed (status, the event, the recording) while
    the rig stays inactive: a warning never touches the outputs."""
    rig = "unconfirmed"
    with rig_over_a_pty(tmp_path, rig, "--command-drop-probability", "0.2") as (d, c, stats):

        def warned() -> dict[str, Any] | None:
            st = c.call(rig, "status")
            return dict(st) if "commands_unconfirmed" in st["warnings"] else None

        st = wait_until(warned, "the commands_unconfirmed warning")
        assert st["mode"] == "inactive" and st["faults"] == [], st
    assert stats["emulator"]["faults_injected"]["commands_dropped"] > 0
    assert stats["gripd"]["driver"]["boards"], stats["gripd"]["driver"]
    events = read_recording(d.out / "recording.mcap").events
    raised = [ev for ev in events if ev["name"] == "commands_unconfirmed"]
    assert raised and "did not confirm our commands" in raised[0]["detail"], raised


def _warnings(msg: str) -> set[str]:
    m = re.search(r"warnings=(\S+)", msg)
    return set() if m is None or m.group(1) == "-" else set(m.group(1).split(","))


@pytest.mark.timeout(180)
def test_warnings_rise_and_clear_in_status_the_registry_and_the_recording(tmp_path: Path) -> None:
    """A real daemon: 2 % of the readings lost (readings_lost), a 1 s stall of the driver
    (overruns), the I/O process stopped for 2.5 s (io_lag), a CPU it may not have
    (realtime_refused): each in STATUS=, the registry and the recording, and no fault.
    (Whether overruns and io_lag clear seconds later depends on what else this shared
    host runs: the hysteresis is checked in process, on a clock of its own.)"""
    with gripd_run(
        tmp_path,
        "driver.faults.drop_probability=0.02",
        "safety.stale_ticks=10",  # 2 % lost: never ten in a row
        "driver.faults.stall_after_s=3.0",
        "driver.faults.stall_s=1.0",
        "loop.cpu=1023",
        "loop.io_stall_s=10",
    ) as d:
        d.wait_for("READY=1")

        def until(pred: Any, what: str, timeout_s: float = 60.0, seen: int = -1) -> None:
            """Until a STATUS= line (the last one; or any from index ``seen`` on) shows it."""
            deadline = time.monotonic() + timeout_s

            def shown() -> str | None:
                lines = d.messages[-1:] if seen < 0 else d.messages[seen:]
                return next((m for _, m in lines if pred(_warnings(m))), None)

            while (line := shown()) is None:
                left = deadline - time.monotonic()
                assert left > 0, (what, [m for _, m in d.messages[-4:]])
                d.wait_for("STATUS=", timeout_s=left)
            print(f"{what}: {line}")

        until(lambda w: "realtime_refused" in w and "readings_lost" in w, "at start")
        # the stall starts 3 s after the start: on a loaded host the warning may have
        # been raised (and cleared again) before the line above was seen
        until(lambda w: "overruns" in w, "the stall", seen=0)
        # the I/O lag watch is armed once the I/O side has taken ticks (a loaded host
        # can take longer than the stall to get there: stopped before, it never warns)
        while "io_lag=starting" in d.messages[-1][1] or "io_lag=" not in d.messages[-1][1]:
            d.wait_for("io_lag=")
        io_pid = io_process(d.proc.pid)
        os.kill(io_pid, signal.SIGSTOP)
        try:
            until(lambda w: "io_lag" in w, "the I/O process stopped")
        finally:
            os.kill(io_pid, signal.SIGCONT)
        d.signal(signal.SIGTERM)
        rc, err, stats = d.finish()
    assert rc == 0, err
    registry = stats["faults"]
    assert registry["active"] == [], registry["active"]  # warnings only: no fault
    # (overruns may be up again at the end on a busy host: SCHED_FIFO or not, it is shared)
    assert {"readings_lost", "realtime_refused"} <= set(registry["warnings"])
    changes = [(h["code"], h["what"]) for h in registry["history"]]
    for code in ("overruns", "io_lag"):  # raised; cleared (if the host let it) only after
        assert (code, "raised") in changes, code
        if (code, "cleared") in changes:
            assert changes.index((code, "raised")) < changes.index((code, "cleared")), code
    recorded = [
        (e["name"], e["data"]["what"])
        for e in read_recording(d.out / "recording.mcap").events
        if e["kind"] in ("warning", "warning_cleared")
    ]
    assert recorded == changes
    assert registry["faults"] == []  # the fault records: warnings are listed apart
    refused = next(r for r in registry["warning_records"] if r["code"] == "realtime_refused")
    assert "affinity" in refused["message"]
