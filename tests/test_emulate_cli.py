"""`gripd emulate` as a process: exit codes, signals, stats, and `gripd run` against it.

Everything here runs on this host (no CAN): bad input, and the serial link over a
pty, where gripd and the emulator are two real processes on the stepped clock (the
HIL suite's protocol over the COBS framing): exact ticks, whatever the host does.
"""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gripd.recording import Recording, read_recording
from gripd.ring import Flags
from tests.daemon_helpers import GRIPD
from tests.hil.compare import differences
from tests.wire_helpers import PAPER_YAML, REPO, SIM_YAML, emulate


def run(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*GRIPD, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )


def assert_clean_error(p: subprocess.CompletedProcess[str], code: int, *needles: str) -> None:
    assert p.returncode == code, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    for needle in needles:
        assert needle in p.stderr, p.stderr


# --------------------------------------------------------------------------- bad input


def test_bad_config_value_exits_2() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--set", "emulator.watchdog_s=-1", "--pty")
    assert_clean_error(p, 2, "emulator.watchdog_s: must be > 0")


def test_bad_fault_flag_exits_2() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--drop-probability", "2", "--pty")
    assert_clean_error(p, 2, "emulator.faults.drop_probability: must be <= 1")


def test_missing_can_interface_exits_1() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--channel", "can9")
    assert_clean_error(p, 1, "gripd: error: CAN interface 'can9': no such network interface")


def test_missing_tty_exits_1() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--port", "/dev/ttyGRIPD-missing")
    assert_clean_error(p, 1, "gripd: error: serial port /dev/ttyGRIPD-missing: no such device")


def test_error_frames_on_a_serial_link_exit_2() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--pty", "--bus-off-at", "1")
    assert_clean_error(p, 2, "need a CAN link")


def test_a_serial_config_needs_the_boards_end() -> None:
    p = run("emulate", "--config", str(SIM_YAML), "--set", "driver.kind=serial")
    assert_clean_error(p, 2, "--port or --pty")


def test_gripd_run_with_a_missing_can_interface_exits_1() -> None:
    p = run(
        "run",
        "--config",
        str(SIM_YAML),
        "--set",
        "driver.kind=socketcan",
        "--set",
        "driver.channel=can9",
        "--duration",
        "1",
        "--no-api",
        "--no-status",
    )
    assert_clean_error(p, 1, "gripd: error: CAN interface 'can9'")


# --------------------------------------------------------------------------- signals, stats


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_ends_it_with_exit_0_and_stats(tmp_path: Path, sig: signal.Signals) -> None:
    stats = tmp_path / "emu.json"
    with emulate("--config", str(SIM_YAML), "--stats-json", str(stats)) as (proc, _path):
        proc.send_signal(sig)
        assert proc.wait(10) == 0
    s = json.loads(stats.read_text())
    assert s["mode"] == "lockstep" and s["syncs"]["received"] == 0
    assert s["boards"]["arm"]["applied_mv"] == 0


# --------------------------------------------------------------------------- two processes


def stepped_over_a_pty(out: Path, *gripd_sets: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """`gripd run --cycle` on the stepped clock against `gripd emulate --pty` (lock-step),
    0.5 s of plant time, the sensor frames of ticks 200-202 lost; (gripd's, the
    emulator's) stats, the recording in ``out``."""
    emu_stats = out / "emu.json"
    gripd_stats = out / "gripd.json"
    knobs = ("--drop-burst-at", "0.4", "--drop-burst-ticks", "3", "--stats-json", str(emu_stats))
    with emulate("--config", str(PAPER_YAML), *knobs) as (proc, path):
        sets = (
            "driver.kind=serial",
            f"driver.port={path}",
            "loop.clock=stepped",
            # the recorder in a thread: a spawned I/O process may still be importing
            # when a run this short ends (then nothing is recorded)
            "loop.io=thread",
            f"recording.dir={out}",
            *gripd_sets,
        )
        p = run(
            "run",
            "--config",
            str(PAPER_YAML),
            *[arg for item in sets for arg in ("--set", item)],
            "--cycle",
            "--duration",
            "0.5",
            "--stats-json",
            str(gripd_stats),
            "--no-api",
            "--no-status",
            timeout_s=120,
        )
        assert p.returncode == 0, p.stderr
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    return json.loads(gripd_stats.read_text()), json.loads(emu_stats.read_text())


def the_recording(out: Path) -> Recording:
    (path,) = out.glob("*.mcap")
    return read_recording(path)


def test_gripd_run_against_the_emulator_over_a_pty_on_the_stepped_clock(tmp_path: Path) -> None:
    """Both programs, two processes, the serial link: verify, the cycle, three lost
    answers: the stale fault on exactly the third, zero commanded from it on.  Twice,
    at two different paces (the wall period is only a floor on the stepped clock): the
    same recording tick by tick."""
    runs = []
    for name, floor in (("fast", "0.0005"), ("slow", "0.004")):
        out = tmp_path / name
        g, e = stepped_over_a_pty(out, f"loop.wall_period_s={floor}")
        runs.append((g, e, the_recording(out)))
    (g, e, rec), (_g2, _e2, rec2) = runs
    assert not differences(rec, rec2), differences(rec, rec2)
    assert g["loop"]["clock"] == "stepped" and g["loop"]["step_timeouts"] == 0
    assert g["loop"]["ticks"] == 250 and g["faults"]["faults"][0]["code"] == "arm_stale"
    d = g["driver"]
    assert d["kind"] == "serial" and d["link"]["crc_errors"] == 0
    assert d["low_latency"].startswith("unavailable")  # a pty has no serial_struct
    assert d["marks"] == {"received": 251, "stale": 0}  # and the shutdown tick's
    rows = rec.rows
    assert np.array_equal(rows["tick"], np.arange(251))  # and the shutdown tick
    fresh = (rows["flags"] & int(Flags.ARM_FRESH)) != 0
    assert list(np.nonzero(~fresh[:250])[0]) == [200, 201, 202]
    f = int(np.argmax((rows["flags"] & int(Flags.FAULT)) != 0))
    assert f == 202 and rows["arm_voltage_v"][201] != 0.0
    assert np.all(rows["arm_voltage_v"][f:] == 0.0) and np.all(rows["finger_voltage_v"][f:] == 0.0)
    # the emulator saw gripd's commands and, at its exit, the zero it wrote
    arm = e["boards"]["arm"]
    assert arm["commands_bad_counter"] == 0 and e["faults_injected"]["dropped"] == 6
    assert e["applied"] == {"arm_v": 0.0, "finger_v": 0.0}
    assert e["syncs"]["received"] == 251 and e["frames"]["marks_sent"] == 251
