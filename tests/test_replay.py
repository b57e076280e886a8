"""`gripd replay`: a recording through the controller again, exact to the last bit.

* the golden recording (tests/golden/replay-cycle.mcap: a short cycle with lost
  readings) replays exactly with its own config; with another controller the what-if
  voltages are written next to the recorded ones;
* a fresh `gripd run` (real time, the API's commands with their arguments, a loop
  hook's, a SIGUSR1 e-stop, the shutdown) replays exactly;
* a board driver's late readings (an overrun after the SYNC) replay exactly;
* `--publish` serves a recording to real gripctl processes, read-only.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from gripd.lifecycle import Mode
from gripd.recording import Recording, read_recording
from gripd.replay import recorded_config, replay
from gripd.simulate import VERIFY_TICKS, start_cycle, supervise
from tests.api_helpers import (
    GRIPCTL,
    REPLY_TIMEOUT_S,
    free_port,
    gripd_api,
    wait_until,
    write_secrets,
)
from tests.wire_helpers import REPO, SIM_YAML, serial_pair

GOLDEN = REPO / "tests" / "golden" / "replay-cycle.mcap"
GOLDEN_CONFIG = REPO / "tests" / "golden" / "replay-cycle.yaml"
GRIPD = [sys.executable, "-m", "gripd.cli"]
REGENERATE = (
    ".venv/bin/gripd simulate --config configs/sim.yaml --config "
    "tests/golden/replay-cycle.yaml --out build/golden --no-plot && "
    "cp build/golden/recording.mcap tests/golden/replay-cycle.mcap"
)
#: the golden cycle's sequence, as a grasp's parameters (a live daemon's cycle)
SHORT_CYCLE = {
    "object_position_rad": 0.4,
    "move_duration_s": 0.5,
    "approach_voltage_v": 0.2,
    "ramp_duration_s": 0.3,
    "hold_s": 1.4,
    "return_duration_s": 0.5,
    "release_duration_s": 0.3,
}


def gripd(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*GRIPD, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )


def test_the_golden_recording_replays_exactly() -> None:
    assert GOLDEN.stat().st_size < 200_000
    p = gripd("replay", str(GOLDEN), "--expect-exact")
    assert p.returncode == 0, (
        f"{p.stdout}{p.stderr}\nthe controller's output changed since the golden recording "
        f"was made; if that is intended, regenerate it: {REGENERATE}"
    )
    assert "bit for bit" in p.stdout
    rec = read_recording(GOLDEN)
    result = replay(rec, recorded_config(rec))
    assert result.exact and result.commands == 2
    # the recording exercises what the replay has to reproduce
    rows = rec.rows
    lost = (rows["flags"] & 0x18) != 0x18
    assert lost.sum() > 10, "no lost readings in the golden recording"
    steps = {ev["name"] for ev in rec.events if ev["kind"] == "step"}
    assert {"impact", "grasp_ramp", "carry", "release", "done"} <= steps


def test_another_controller_writes_the_what_if_voltages(tmp_path: Path) -> None:
    p = gripd("replay", str(GOLDEN), "--set", "controller.kind=pid", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    assert "arm_voltage_v" in p.stdout and "--set controller.kind=pid" in p.stdout
    header, _first, *rest = (tmp_path / "what-if.csv").read_text().splitlines()
    cols = header.split(",")
    assert {"arm_voltage_v", "arm_voltage_v_what_if", "finger_voltage_v_what_if"} <= set(cols)
    rows = [dict(zip(cols, line.split(","), strict=True)) for line in rest]
    rec = read_recording(GOLDEN)
    assert len(rows) + 1 == len(rec.rows)
    assert any(r["arm_voltage_v"] != r["arm_voltage_v_what_if"] for r in rows)
    assert (tmp_path / "what-if.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "replay.json").read_text())
    assert not summary["exact"]
    assert summary["differences"][0]["column"] == "arm_voltage_v"
    # the same, asked to be exact: exit 1
    assert (
        gripd("replay", str(GOLDEN), "--set", "controller.kind=pid", "--expect-exact").returncode
        == 1
    )
    # the config files of the golden run give the same result as its own
    same = gripd(
        "replay",
        str(GOLDEN),
        "--config",
        str(SIM_YAML),
        "--config",
        str(GOLDEN_CONFIG),
        "--expect-exact",
    )
    assert same.returncode == 0, same.stdout


def test_a_live_daemon_with_commands_and_an_estop_replays_exactly(tmp_path: Path) -> None:
    """Real time, overruns as they come: the API's commands (in a tick), the e-stop signal."""
    secrets = write_secrets(tmp_path / "secrets")
    with gripd_api(tmp_path / "d", "rig-replay", secrets, realtime=True) as d:
        c = d.client()
        try:
            rig = d.name
            wait_until(lambda: c.call(rig, "status").get("mode") == "inactive", "inactive", 60)
            for verb, args in (
                ("activate", {}),
                ("move", {"position_rad": 0.05, "duration_s": 0.3}),
                ("torque", {"torque_nm": 0.0, "duration_s": 0.1}),
                ("release", {"voltage_v": -0.05, "duration_s": 0.1}),
            ):
                r = c.call(rig, verb, args)
                assert r["ok"], r
            wait_until(
                lambda: c.call(rig, "status").get("arm", {}).get("reference_rad") == 0.05,
                "the move's end",
                60,
            )
            r = c.call(rig, "grasp", SHORT_CYCLE)
            assert r["ok"], r
            wait_until(lambda: c.call(rig, "status").get("step") == "carry", "the carry", 120)
            d.proc.send_signal(signal.SIGUSR1)  # the local e-stop, wherever the cycle is
            wait_until(lambda: c.call(rig, "status").get("mode") == "fault", "the e-stop", 60)
            assert c.call(rig, "reset")["ok"]
        finally:
            c.close()
        rc, err, _ = d.stop()
        assert rc == 0, err
    rec = read_recording(d.out)
    result = replay(rec, recorded_config(rec))
    assert result.commands >= 6
    assert result.exact, result.differences
    modes = [ev["name"] for ev in rec.events if ev["kind"] == "mode"]
    assert modes[-1] == "shutdown" and "fault" in modes


def test_gripd_run_cycle_replays_exactly(tmp_path: Path) -> None:
    """`gripd run --cycle`: the cycle's commands come from a loop hook, between two ticks."""
    p = gripd(
        "run",
        "--config",
        str(SIM_YAML),
        "--config",
        str(GOLDEN_CONFIG),
        "--cycle",
        "--duration",
        "3.5",
        "--out",
        str(tmp_path),
        "--no-api",
        "--no-status",
    )
    assert p.returncode == 0, p.stderr
    rec = read_recording(tmp_path)
    hooked = [ev for ev in rec.events if ev["kind"] == "command"]
    assert [ev["name"] for ev in hooked] == ["activate", "grasp"]
    assert not any(ev["data"]["in_tick"] for ev in hooked)
    result = replay(rec, recorded_config(rec))
    assert result.exact, result.differences


def test_late_readings_of_a_board_driver_replay_exactly() -> None:
    """An overrun after the SYNC: the row holds the extrapolation, the event the reading."""
    with serial_pair(*(f"sequence.{k}={v}" for k, v in SHORT_CYCLE.items())) as (driver, peer):
        cfg = driver.cfg
        sup, ring, events = supervise(cfg, driver, 4000)
        driver.open()
        skips = {300: 3, 700: 1, 1100: 5}  # {tick: deadlines overslept after its SYNC}
        k = -VERIFY_TICKS
        started = False
        while k < 1400:
            peer.exchange(driver, k)
            missed = skips.get(k, 0)
            if missed:
                driver.skipped(missed)
                k += missed
            sup.tick(k, overrun=bool(missed))
            if not started and sup.mode is Mode.INACTIVE:
                started = True
                start_cycle(sup)
            k += 1
        rows, _, _ = ring.read_since(0)
    late = [ev for ev in events if ev["name"] == "late_reading"]
    assert [ev["data"]["age_ticks"] for ev in late] == [3, 1, 5]
    rec = Recording(rows=rows, events=events, config=cfg.model_dump(mode="json"))
    result = replay(rec, cfg)
    assert result.exact, result.differences


def test_publish_serves_a_recording_read_only(tmp_path: Path) -> None:
    """`gripd replay --publish` and real gripctl processes: watch, events, a refusal."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [
            *GRIPD,
            "replay",
            str(GOLDEN),
            "--publish",
            "--speed",
            "0.5",
            "--hold",  # a client that starts late (a busy host) still finds the rig
            "--set",
            f"api.listen=[{endpoint}]",
            "--set",
            "rig.name=replayed",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # blocks until it serves (or exits)
        assert "serving rig 'replayed'" in line, proc.stderr.read() if proc.stderr else ""
        auth = ["--user", "viewer", "--password-file", "configs/sim-viewer.password"]
        base = [*GRIPCTL, "--connect", endpoint, "--timeout", str(REPLY_TIMEOUT_S)]
        watch = subprocess.Popen(
            [*base, *auth, "--json", "watch", "--duration", "30"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        op = ["--user", "operator", "--password-file", "configs/sim-operator.password"]
        refused = subprocess.run(
            [*base, *op, "activate"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert refused.returncode == 1
        assert "read_only" in refused.stderr, refused.stderr
        states: list[dict[str, Any]] = []
        done = threading.Event()

        def read_states() -> None:
            assert watch.stdout is not None
            for line in watch.stdout:
                states.append(json.loads(line))
                if states[-1].get("step") == "done":
                    done.set()
                    return

        threading.Thread(target=read_states, daemon=True).start()
        assert done.wait(120), states[-1:] or watch.stderr
        watch.kill()
        watch.wait(10)
        # how much of the cycle the watch saw depends on when it started; what it saw
        # is in the cycle's order, and ends at the held last state
        seen = [s["step"] for s in states]
        order = ["idle", "move_to_object", "approach", "impact", "grasp_ramp", "grasp_hold"]
        order += ["carry", "release", "done"]
        assert seen[-1] == "done" and [order.index(x) for x in seen] == sorted(
            order.index(x) for x in seen
        ), seen
        assert {s["rig"] for s in states} == {"replayed"}
        assert states[-1]["outcome"] == "held"
        ticks = [s["tick"] for s in states if s.get("tick") is not None]
        assert ticks == sorted(ticks) and ticks[-1] > 1000, ticks[-3:]
        # every tick out, it holds the last state until told to stop
        assert "1411 ticks published; holding the last state" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
        assert "1411 ticks published" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["--speed", "0"], 2, "--speed must be > 0"),
        (["--config", "nope.yaml"], 2, "cannot read"),
        (["--set", "controller.kind=lqr"], 2, "controller.kind"),
    ],
)
def test_bad_usage(args: list[str], code: int, needle: str) -> None:
    p = gripd("replay", str(GOLDEN), *args)
    assert p.returncode == code and needle in p.stderr and "Traceback" not in p.stderr


def test_an_unreadable_recording_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file")
    p = gripd("replay", str(bad))
    assert p.returncode == 1 and "Traceback" not in p.stderr and str(bad) in p.stderr
    # a recording made with a different period cannot be replayed with this one
    p = gripd("replay", str(GOLDEN), "--set", "rig.period_s=0.001")
    assert p.returncode == 1 and "rig.period_s" in p.stderr
