"""HIL scenarios in lanes: one gripd + `gripd emulate` pair at a time per lane.

A stepped pair is strictly sequential (gripd waits for the emulator's TICK_DONE,
the emulator for gripd's next SYNC), so it keeps one CPU busy: each lane has its
own CPU (both processes pinned to it) and its own vcan channel, and runs its
scenarios back to back in a thread of the test process.  The tests only wait for
the scenario they check and read its files under ``build/hil-out/<scenario>/``:
``emulate.log``, ``gripd.log``, ``emu.json``, ``gripd.json``, ``out/*.mcap`` and
what the scenario's action wrote.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from gripd import config as config_mod
from gripd.recording import Recording, read_recording
from tests.api_helpers import free_port
from tests.hil.procs import Launcher, Proc, load_json

REPO = Path(__file__).resolve().parents[2]
PAPER = REPO / "configs" / "paper.yaml"
CHANNELS = ("vcan0", "vcan1")
#: a scenario's pair may take this long (real time) before its lane gives up on it
RUN_TIMEOUT_S = 900.0
#: in a run's folder: the event that marks its client's command (Scenario.client_moment)
CLIENT_MOMENT = "client_moment.txt"

#: gripd in every scenario: the stepped clock; no FIFO and no mlockall (nothing to gain
#: in plant time; a FIFO pair starves the recorder, and locking every page costs seconds
#: in the VM); the recorder in a thread (one interpreter less to start in the VM); a wall
#: period that is only a floor; the recorder looks at the ring every 500 ms, not 10 (in the
#: VM, with ticks of 30-100 ms, gripd's threads other than the control thread took 98 s of
#: the 215 s of CPU it used for the 9.5 s cycle at 100 ms; the ring holds 16384 ticks);
#: the I/O stall fault for a hung recorder, not a slow one
GRIPD_STEPPED = (
    "loop.clock=stepped",
    "loop.priority=0",
    "loop.mlock=false",
    "loop.io=thread",
    "loop.io_poll_s=0.5",
    "loop.wall_period_s=0.001",
    "loop.io_stall_s=15",
    "loop.ring_ticks=16384",
)
#: gripd's Zenoh API in a scenario that has one: a free loopback port, scouting off (the
#: default), no authentication (the VM's loopback has no one else on it; tests/test_api.py
#: covers it); deadlines, not expectations, for a VM whose ticks take 30-100 ms: the reply
#: to a command (a reset waits for the reopened link's readings) and the lease after which
#: a peer that said nothing is taken for gone
API_SETS = ("api.auth.required=false", "api.command_timeout_s=60", "api.lease_s=10")


def sets_args(items: Sequence[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


@dataclass
class Run:
    """One gripd + emulator pair on one channel; its files live in ``dir``."""

    name: str
    dir: Path
    channel: str
    cpu: int
    sets: tuple[str, ...]
    emu: Proc
    launcher: Launcher
    gripd: Proc | None = None
    #: gripd's Zenoh endpoint (scenarios with the API)
    api_endpoint: str | None = None
    #: what the scenario's action measured (kill scenarios)
    notes: dict[str, Any] = field(default_factory=dict)

    def gripd_stats(self) -> dict[str, Any]:
        return load_json(self.dir / "gripd.json")

    def emu_stats(self) -> dict[str, Any]:
        return load_json(self.dir / "emu.json")

    def recording(self) -> Recording:
        return read_recording(recording_path(self.dir))

    def cfg(self) -> config_mod.Config:
        """gripd's config of this run."""
        driver = ("driver.kind=socketcan", f"driver.channel={self.channel}")
        return config_mod.load(PAPER, [*driver, *self.sets])


def recording_path(run_dir: Path) -> Path:
    found = sorted((run_dir / "out").glob("*.mcap"))
    assert found, f"no recording in {run_dir / 'out'}"
    return found[-1]


@dataclass(frozen=True)
class Scenario:
    """A pair's configuration and what happens to it while it runs."""

    name: str
    lane: int
    #: gripd's --duration: plant time on the stepped clock, real time on the wall clock
    duration_s: float
    #: config overrides of both programs, then gripd's and the emulator's own arguments
    sets: tuple[str, ...] = ()
    gripd_sets: tuple[str, ...] = ()
    emu_args: tuple[str, ...] = ()
    cycle: bool = True
    #: run while the pair runs (kills); without one the lane waits for gripd to end
    action: Callable[[Run], None] | None = None
    #: a busy loop on the lane's CPU during the run (the determinism check)
    busy_loop: bool = False
    #: gripd on the stepped clock (GRIPD_STEPPED), else on the wall clock (the benchmark)
    stepped: bool = True
    emu_mode: str = "--lockstep"
    #: a client of gripd's Zenoh API (on Run.api_endpoint) commands the rig in the action:
    #: the event that marks the tick its command took effect, a wall-clock moment (the
    #: run's CLIENT_MOMENT file says it to tests.hil.compare); None: no API
    client_moment: str | None = None


def start_run(launcher: Launcher, out_root: Path, sc: Scenario, cpu: int) -> Run:
    """The emulator (serving before gripd starts), then gripd; both on the lane's channel
    and CPU.  gripd records into the run's ``out`` folder (no --out: the cycle's plot would
    take minutes in the VM, and the metrics come from the recording)."""
    d = out_root / sc.name
    for old in (d / "gripd.json", d / "emu.json", d / CLIENT_MOMENT):
        old.unlink(missing_ok=True)
    shutil.rmtree(d / "out", ignore_errors=True)  # recordings, and blackbox/ in it
    channel = CHANNELS[sc.lane]
    emu = launcher.start(
        f"{sc.name}/emulate",
        [
            "emulate",
            "--config",
            str(PAPER),
            "--channel",
            channel,
            sc.emu_mode,
            "--cpu",
            str(cpu),
            "--stats-json",
            str(d / "emu.json"),
            *sets_args(sc.sets),
            *sc.emu_args,
        ],
        d / "emulate.log",
    )
    emu.wait_for_line("gripd emulate: serving", 300.0)
    stepped = GRIPD_STEPPED if sc.stepped else ()
    endpoint = None
    if sc.client_moment is not None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        d.mkdir(parents=True, exist_ok=True)
        (d / CLIENT_MOMENT).write_text(sc.client_moment + "\n", encoding="utf-8")
    api = (f"api.listen=[{endpoint}]", *API_SETS) if endpoint else ()
    gripd_sets = (*stepped, f"loop.cpu={cpu}", *sc.sets, *api, *sc.gripd_sets)
    argv = [
        "run",
        "--config",
        str(PAPER),
        "--set",
        "driver.kind=socketcan",
        "--set",
        f"driver.channel={channel}",
        *sets_args(gripd_sets),
        "--duration",  # stepped: plant time; on the wall clock: real time
        f"{sc.duration_s:g}",
        "--set",
        f"recording.dir={d / 'out'}",
        "--stats-json",
        str(d / "gripd.json"),
        "--no-status",
    ]
    if endpoint is None:
        argv.append("--no-api")
    if sc.cycle:
        argv.append("--cycle")
    run = Run(sc.name, d, channel, cpu, gripd_sets, emu, launcher, api_endpoint=endpoint)
    run.gripd = launcher.start(f"{sc.name}/gripd", argv, d / "gripd.log")
    return run


def run_to_its_end(run: Run) -> None:
    """gripd ends by itself (--duration, exit 0), then the emulator (SIGTERM, exit 0)."""
    assert run.gripd is not None
    run.gripd.process.join(RUN_TIMEOUT_S)
    assert run.gripd.process.exitcode == 0, (run.gripd.process.exitcode, run.gripd.tail())
    assert run.emu.stop() == 0, run.emu.tail()


class Sniffer:
    """A third socket on the bus: every frame with its kernel timestamp."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel)
        self.frames: list[can.Message] = []

    def wait(
        self,
        arbitration_id: int,
        match: Callable[[can.Message], bool],
        timeout_s: float,
        *,
        new: bool = False,
    ) -> can.Message | None:
        """The first frame with this ID that ``match``es (``new``: among those still to
        come), reading the bus until it shows up or the deadline passes."""
        seen = len(self.frames) if new else 0
        end = time.monotonic() + timeout_s
        while True:
            for m in self.frames[seen:]:
                if m.arbitration_id == arbitration_id and not m.is_error_frame and match(m):
                    return m
            seen = len(self.frames)
            if time.monotonic() > end:
                return None
            msg = self.bus.recv(0.05)
            while msg is not None:
                self.frames.append(msg)
                msg = self.bus.recv(0.0)

    def close(self) -> None:
        self.bus.shutdown()


@dataclass
class _Outcome:
    done: threading.Event = field(default_factory=threading.Event)
    run: Run | None = None
    error: str | None = None
    wall_s: float = 0.0


class Lanes:
    """Runs every scenario in its lane (a thread each); ``result`` waits for one."""

    def __init__(self, launcher: Launcher, out_root: Path, scenarios: Sequence[Scenario]) -> None:
        self.launcher = launcher
        self.out_root = out_root
        self.scenarios = list(scenarios)
        names = [sc.name for sc in self.scenarios]
        assert len(set(names)) == len(names), names
        self.outcomes = {sc.name: _Outcome() for sc in self.scenarios}
        self.cpus = max(1, len(os.sched_getaffinity(0)))
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()

    def start(self) -> None:
        for lane in sorted({sc.lane for sc in self.scenarios}):
            todo = [sc for sc in self.scenarios if sc.lane == lane]
            t = threading.Thread(target=self._lane, args=(lane, todo), daemon=True)
            t.start()
            self._threads.append(t)

    def _lane(self, lane: int, todo: list[Scenario]) -> None:
        cpu = lane % self.cpus
        for sc in todo:
            out = self.outcomes[sc.name]
            if self._stop.is_set():
                out.error = "not run: the session ended"
                out.done.set()
                continue
            t0 = time.monotonic()
            busy = None
            try:
                if sc.busy_loop:
                    busy = subprocess.Popen(
                        ["taskset", "-c", str(cpu), "sh", "-c", "while :; do :; done"]
                    )
                out.run = run = start_run(self.launcher, self.out_root, sc, cpu)
                if sc.action is not None:
                    sc.action(run)
                else:
                    run_to_its_end(run)
            except BaseException:  # reported by the test that waits for it
                out.error = traceback.format_exc()
                if out.run is not None:
                    for proc in (out.run.gripd, out.run.emu):
                        if proc is not None and proc.process.is_alive():
                            proc.process.kill()
            finally:
                if busy is not None:
                    busy.send_signal(signal.SIGKILL)
                    busy.wait()
                out.wall_s = time.monotonic() - t0
                (self.out_root / sc.name).mkdir(parents=True, exist_ok=True)
                (self.out_root / sc.name / "wall_s.txt").write_text(f"{out.wall_s:.1f}\n")
                out.done.set()

    def result(self, name: str) -> Run:
        """The finished run of scenario ``name`` (its failure, if it had one)."""
        out = self.outcomes[name]
        assert out.done.wait(2 * RUN_TIMEOUT_S), f"{name}: still running"
        if out.error is not None:
            raise AssertionError(f"{name} failed:\n{out.error}")
        assert out.run is not None
        return out.run

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(RUN_TIMEOUT_S)
