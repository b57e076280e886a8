"""Integration tests on real `gripd run` processes (simulated rig, real sd_notify socket)."""

from __future__ import annotations

import os
import select
import signal
from pathlib import Path

import numpy as np
import pytest

from gripd.daemon import IO_JOIN_S, IO_START_S
from gripd.recording import read_recording
from gripd.ring import Flags
from gripd.supervisor import Mode
from tests.daemon_helpers import children, gripd_run, io_process, nices, run_gripd

pytestmark = pytest.mark.timeout(120)

#: the loop pings systemd every 50 ticks (gripd.notify.ticks_between_pings at 2 ms with
#: WATCHDOG_USEC=500000: every 100 ms, capped)
PING_EVERY_TICKS = 50


def _rows(out: Path) -> np.ndarray:
    return read_recording(out / "recording.mcap").rows


def test_ready_watchdog_and_sigterm_zeroes_first_and_exits_0(tmp_path: Path) -> None:
    with gripd_run(tmp_path, cycle=True) as d:
        d.wait_for("READY=1")
        for _ in range(5):
            d.wait_for("WATCHDOG=1")
        # two processes and no third (multiprocessing's resource tracker, once): all
        # that systemd waits for at a stop
        assert children(d.proc.pid) == [io_process(d.proc.pid)]
        d.signal(signal.SIGTERM)
        rc, err, stats = d.finish()
    assert rc == 0, err
    assert "Traceback" not in err
    # one ping every 50 ticks the loop ran (100 ms at 2 ms, inside WatchdogSec/2 = 250 ms):
    # counted in ticks, so the count is exact however fast this host is
    assert d.count("WATCHDOG=1") == stats["loop"]["ticks"] // PING_EVERY_TICKS
    # zero written on the way out, before anything is closed (how soon after the signal
    # is a benchmark: tests/bench/shutdown.py, goal 100 ms)
    assert stats["driver"]["last_arm_voltage_v"] == 0.0
    assert stats["driver"]["last_finger_voltage_v"] == 0.0
    shutdown = stats["shutdown"]
    assert 0.0 <= shutdown["zero_after_signal_s"] <= shutdown["closed_after_signal_s"]
    assert stats["io_closed_cleanly"] is True
    rows = _rows(d.out)
    last = rows[-1]
    assert last["mode"] == Mode.SHUTDOWN
    assert last["arm_voltage_v"] == 0.0 and last["finger_voltage_v"] == 0.0
    # nothing lost from the recording: every tick from the first to the last is there
    assert np.all(np.diff(rows["tick"]) >= 1)
    assert len(rows) == stats["loop"]["ticks"] + 1  # + the shutdown tick
    assert stats["loop"]["overruns"] == int(np.sum(np.diff(rows["tick"]) - 1))
    # the rehearsal (gripd.rehearsal) was on: each tick had one, or skipped it for lack of
    # spin left (how many of each depends on the host; that they add up does not)
    rehearsal = stats["loop"]["rehearsal"]
    assert rehearsal["on"] and rehearsal["error"] is None
    assert rehearsal["ran"] + rehearsal["skipped"] == stats["loop"]["ticks"]


def test_stale_sensor_faults_within_three_ticks_with_outputs_zero(tmp_path: Path) -> None:
    freeze_s = 1.0
    with gripd_run(
        tmp_path, f"driver.faults.freeze_arm_after_s={freeze_s}", cycle=True, duration_s=1.6
    ) as d:
        rc, err, stats = d.finish()
    assert rc == 0, err
    assert "arm_stale" in stats["faults"]["active"]
    rows = _rows(d.out)
    fresh = (rows["flags"] & int(Flags.ARM_FRESH)) != 0
    first_stale = int(np.argmax(~fresh & (rows["t_s"] > 0.1)))
    fault = (rows["flags"] & int(Flags.FAULT)) != 0
    first_fault = int(np.argmax(fault))
    assert fault.any()
    assert 0 <= rows["tick"][first_fault] - rows["tick"][first_stale] <= 2  # the 3rd stale tick
    assert rows["arm_voltage_v"][first_fault] == 0.0
    assert rows["finger_voltage_v"][first_fault] == 0.0
    assert np.abs(rows["arm_voltage_v"][first_fault - 5 : first_fault]).max() > 0.0
    assert np.all(rows["arm_voltage_v"][first_fault:] == 0.0)


def test_estop_zeroes_on_the_same_tick_and_latches(tmp_path: Path) -> None:
    with gripd_run(tmp_path, cycle=True) as d:
        d.wait_for("READY=1")
        for _ in range(8):  # ~0.8 s into the move: the arm is driven
            d.wait_for("WATCHDOG=1")
        d.signal(signal.SIGUSR1)
        for _ in range(3):
            d.wait_for("WATCHDOG=1")
        d.signal(signal.SIGTERM)
        rc, err, stats = d.finish()
    assert rc == 0, err
    assert "estop" in stats["faults"]["active"]
    rec = read_recording(d.out / "recording.mcap")
    rows = rec.rows
    estop_t = next(e["t_s"] for e in rec.events if e["kind"] == "fault" and e["name"] == "estop")
    i = int(np.argmax(np.isclose(rows["t_s"], estop_t)))
    assert rows["flags"][i] & int(Flags.ESTOP)
    assert rows["arm_voltage_v"][i] == 0.0 and rows["finger_voltage_v"][i] == 0.0
    assert rows["arm_voltage_v"][i - 1] != 0.0  # it was driving the tick before
    after = rows[i:]
    assert np.all(after["arm_voltage_v"] == 0.0) and np.all(after["finger_voltage_v"] == 0.0)
    assert np.all((after["flags"] & int(Flags.ESTOP)) != 0)  # latched until a reset


def test_watchdog_pings_stop_while_the_loop_is_stalled(tmp_path: Path) -> None:
    stall_s = 1.5
    with gripd_run(
        tmp_path,
        "driver.faults.stall_after_s=1.0",
        f"driver.faults.stall_s={stall_s}",
        duration_s=3.5,
    ) as d:
        rc, err, stats = d.finish()
    assert rc == 0, err
    # the stalled loop skipped the deadlines it slept through instead of bursting through
    # them: at least stall_s / period of them, on any host (a slower one skips more)
    skipped = stats["loop"]["overruns"]
    assert skipped >= int(stall_s / 0.002) - 1
    # the pings come from the loop's progress: one per 50 ticks run, none for the skipped
    # deadlines (a timer pinging every 100 ms would have sent skipped / 50 more)
    assert d.count("WATCHDOG=1") == stats["loop"]["ticks"] // PING_EVERY_TICKS
    assert skipped // PING_EVERY_TICKS >= 10


@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ("driver.kind=warp", "driver.kind: unknown kind 'warp'"),
        ("rig.period_s=0", "rig.period_s: must be >= 0.0005"),
        ("rig.period_s=0.0001", "rig.period_s: must be >= 0.0005"),
        ("loop.priority=150", "loop.priority: must be <= 99"),
        ("loop.priority=-1", "loop.priority: must be >= 0"),
    ],
)
def test_bad_config_exits_2_with_a_clear_message(setting: str, needle: str, tmp_path: Path) -> None:
    r = run_gripd(
        "run",
        "--config",
        "configs/sim.yaml",
        "--set",
        setting,
        "--duration",
        "1",
        "--out",
        str(tmp_path),
    )
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "recording.mcap").exists()


def test_driver_that_cannot_open_exits_1_with_its_reason(tmp_path: Path) -> None:
    r = run_gripd(
        "run",
        "--config",
        "configs/sim.yaml",
        "--set",
        "driver.kind=serial",
        "--set",
        "driver.port=/dev/does-not-exist",
        "--duration",
        "1",
        "--out",
        str(tmp_path),
    )
    assert r.returncode == 1, r.stderr
    assert "/dev/does-not-exist" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_duration_is_a_usage_error() -> None:
    r = run_gripd("run", "--config", "configs/sim.yaml", "--duration", "-3")
    assert r.returncode == 2
    assert "--duration" in r.stderr and "Traceback" not in r.stderr


def test_a_crash_inside_the_loop_still_ends_with_zero_written(tmp_path: Path) -> None:
    with gripd_run(tmp_path, "driver.faults.crash_after_s=1.0", cycle=True) as d:
        rc, err, stats = d.finish()
    assert rc == 1
    assert "simulated crash" in err
    assert stats["driver"]["last_arm_voltage_v"] == 0.0
    assert stats["driver"]["last_finger_voltage_v"] == 0.0
    assert stats["io_closed_cleanly"] is True
    rows = _rows(d.out)  # the recording was closed properly and is readable
    assert rows["t_s"][-1] >= 0.9
    assert np.abs(rows["arm_voltage_v"]).max() > 0.0  # it was driving before the crash


def test_a_stalled_io_process_is_a_fault_with_outputs_zero_and_exit_1(tmp_path: Path) -> None:
    """SIGSTOP the I/O process (alive, but taking nothing: what a hung pump looks like).
    After loop.io_stall_s the control side faults and exits 1; once the I/O process
    runs again it still closes a recording with every tick in it."""
    with gripd_run(tmp_path, "loop.io_stall_s=1.0", cycle=True) as d:
        d.wait_for("READY=1")
        while "io_lag=starting" in d.messages[-1][1] or "io_lag=" not in d.messages[-1][1]:
            d.wait_for("io_lag=")  # the watch is armed once the I/O side has taken ticks
        io_pid = io_process(d.proc.pid)
        os.kill(io_pid, signal.SIGSTOP)
        try:
            d.wait_for("STOPPING=1", timeout_s=20)
        finally:
            os.kill(io_pid, signal.SIGCONT)
        rc, err, stats = d.finish()
    assert rc == 1, err
    assert "the I/O process stalled" in err and "Traceback" not in err
    assert "io_stalled" in stats["faults"]["active"]
    assert stats["driver"]["last_arm_voltage_v"] == 0.0
    assert stats["driver"]["last_finger_voltage_v"] == 0.0
    rec = read_recording(d.out / "recording.mcap")
    rows = rec.rows
    assert len(rows) == stats["loop"]["ticks"] + 1  # nothing lost while it was stopped
    assert np.all(np.diff(rows["tick"]) >= 1)
    last = rows[-1]
    assert last["mode"] == Mode.SHUTDOWN
    assert last["arm_voltage_v"] == 0.0 and last["finger_voltage_v"] == 0.0
    assert [e["name"] for e in rec.events if e["kind"] == "fault"] == ["io_stalled"]
    # the stats tell the longest pause the watch saw: here the one it faulted at
    assert stats["io"]["stall_limit_s"] == 1.0
    assert stats["io"]["longest_stall_s"] >= 1.0


def test_an_io_process_that_does_not_close_is_given_up_after_its_wait(tmp_path: Path) -> None:
    """SIGTERM while the I/O process is stopped: the control process waits IO_JOIN_S
    for it, terminates it, and still exits 0 with zero written, saying it was not
    closed cleanly (stats)."""
    with gripd_run(tmp_path) as d:
        d.wait_for("READY=1")
        io_pid = io_process(d.proc.pid)
        os.kill(io_pid, signal.SIGSTOP)
        try:
            pidfd = os.pidfd_open(d.proc.pid)
            d.signal(signal.SIGTERM)
            exited, _, _ = select.select([pidfd], [], [], 60.0)
            os.close(pidfd)
            assert exited, "gripd waited for ever for its stopped I/O process"
        finally:
            # it holds the daemon's stderr (inherited): finish() reads that to its end
            os.kill(io_pid, signal.SIGKILL)
        rc, err, stats = d.finish()
    assert rc == 0, err
    assert stats["io_closed_cleanly"] is False
    assert stats["driver"]["last_arm_voltage_v"] == 0.0
    assert stats["driver"]["last_finger_voltage_v"] == 0.0


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="loop.cpu leaves the I/O no CPU")
def test_the_io_process_is_niced_only_where_it_can_share_a_cpu_with_the_control_thread(
    tmp_path: Path,
) -> None:
    """Nice 10 beside a control thread that may run on any CPU; with loop.cpu the I/O
    process keeps off that CPU, and it runs at the control process's own nice, so that
    other programs on the host do not outrank the pump and the API (tests/bench/api_soak.py:
    at nice 10 a busy host starved the pump into io_stalled)."""
    cpu = max(os.sched_getaffinity(0))
    cheap = ("loop.priority=0", "loop.spin_s=0", "loop.mlock=false")
    for sets, added in (((), 10), ((f"loop.cpu={cpu}",), 0)):
        tmp = tmp_path / f"nice{added}"
        tmp.mkdir()
        with gripd_run(tmp, *cheap, *sets) as d:
            d.wait_for("READY=1")
            while "io_lag=starting" in d.messages[-1][1] or "io_lag=" not in d.messages[-1][1]:
                d.wait_for("io_lag=")  # the I/O side has taken ticks: it is past its set-up
            io = io_process(d.proc.pid)
            assert set(nices(io)) == {min(19, os.nice(0) + added)}, sets
            assert cpu not in os.sched_getaffinity(io) or not sets
            d.signal(signal.SIGTERM)
            rc, err, _ = d.finish()
        assert rc == 0, err


#: put on PYTHONPATH: gripd's I/O process (and only it) waits at its start until the
#: file GRIPD_TEST_GO names exists, as on a host where its imports take that long; or
#: until its gripd is gone (a test that failed before it made the file: no orphan)
_SLOW_START = """
import os, pathlib, sys, time
if b"io_process_entry" in pathlib.Path("/proc/self/cmdline").read_bytes():
    go = pathlib.Path(os.environ["GRIPD_TEST_GO"])
    parent = os.getppid()
    while not go.exists():
        if os.getppid() != parent:
            sys.exit(1)
        time.sleep(0.01)
"""


def _hold_the_io_start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The I/O process of the gripd started next waits at its start until the returned
    file exists."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_SLOW_START)
    go = tmp_path / "go"
    monkeypatch.setenv("PYTHONPATH", str(site))
    monkeypatch.setenv("GRIPD_TEST_GO", str(go))
    return go


#: how long the test holds the I/O process's start: longer than the ring below holds
HOLD_S = 5.0


def test_the_loop_starts_once_the_io_process_takes_ticks_and_the_recording_has_them_all(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The I/O process held at its start, as on a host where its imports take that long:
    the loop does not tick meanwhile (no READY=1), so a ring of 2048 ticks (4.1 s) held
    past what it holds loses nothing, and the recording has every tick from tick 0.
    (The loop used to start at once: a busy host starved a starting I/O process past
    the ring's 16 s, and a recording lost its first 1775 ticks.)"""
    go = _hold_the_io_start(tmp_path, monkeypatch)
    # the ring must hold io_stall_s and 0.5 s more (config): a 1 s run cannot stall 3 s
    sets = ("loop.ring_ticks=2048", "loop.io_stall_s=3")
    with gripd_run(tmp_path, *sets, duration_s=1.0) as d:
        d.wait_for("STATUS=starting the I/O side")
        with pytest.raises(AssertionError, match="no 'READY=1'"):
            d.wait_for("READY=1", timeout_s=HOLD_S)  # held: no tick, so no READY
        go.touch()
        d.wait_for("READY=1")
        rc, err, stats = d.finish()
    assert rc == 0, err
    rows = _rows(d.out)
    assert rows["tick"][0] == 0 and np.all(np.diff(rows["tick"]) == 1)
    assert len(rows) == stats["loop"]["ticks"] + 1  # + the shutdown tick


def test_a_sigterm_while_the_io_process_is_starting_waits_for_it_and_exits_0(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGTERM before the I/O process has taken a tick (still importing): the loop runs
    none, the stop waits for the I/O process beyond IO_JOIN_S, and the recording holds
    the shutdown tick.  (It was given up after IO_JOIN_S: no recording at all.)"""
    go = _hold_the_io_start(tmp_path, monkeypatch)
    with gripd_run(tmp_path) as d:
        d.wait_for("STATUS=starting the I/O side")
        pidfd = os.pidfd_open(d.proc.pid)
        try:
            d.signal(signal.SIGTERM)
            gave_up, _, _ = select.select([pidfd], [], [], IO_JOIN_S + 1.0)
            assert not gave_up, "gripd did not wait for its I/O process still starting"
            go.touch()
        finally:
            os.close(pidfd)
        rc, err, stats = d.finish(timeout_s=IO_START_S)
    assert rc == 0, err  # a stop before the start: not a failure
    assert stats["io_closed_cleanly"] is True
    assert stats["loop"]["ticks"] == 0
    rows = _rows(d.out)
    assert len(rows) == 1 and rows[-1]["mode"] == Mode.SHUTDOWN
