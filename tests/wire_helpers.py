"""Helpers for tests with a driver on one end of a link and the rig emulator on the other.

The emulator runs in a thread (lock-step), the test plays the control loop on
the stepped clock: ``Peer.exchange`` is one tick (SYNC, wait for the rig's
TICK_DONE mark, read, write).  Or the test is the host itself, frame by frame
(:class:`RawHost`: an independent host written from docs/protocol.md, on a CAN
channel or a pty), and serves the emulator by hand on an injected clock
(:func:`served_emulator`).  Nothing sleeps: every wait polls a condition or
blocks on the link with a deadline.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import time
import tty
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import can

from gripd import config as config_mod
from gripd.api.client import Client
from gripd.commands import Request
from gripd.config import Config
from gripd.drivers.base import Command, Driver, Measurement
from gripd.drivers.boards import BoardDriver
from gripd.drivers.framing import StreamDecoder, encode_frame
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ARM_STATUS_ID,
    FINGER_CMD_ID,
    SYNC_ID,
    decode_arm_status,
    encode_arm_cmd,
    encode_finger_cmd,
    encode_sync,
)
from gripd.drivers.serial import SerialDriver
from gripd.drivers.sim import SimDriver
from gripd.drivers.socketcan import SocketCanDriver
from gripd.metrics import grasp_metrics
from gripd.sim.emulator import CanLink, Emulator, SerialLink
from gripd.simulate import VERIFY_TICKS, start_cycle, supervise
from gripd.supervisor import Mode
from tests.api_helpers import Daemon as ApiDaemon
from tests.api_helpers import gripd_api, write_secrets
from tests.daemon_helpers import GRIPD

REPO = Path(__file__).resolve().parents[1]
SIM_YAML = REPO / "configs" / "sim.yaml"
PAPER_YAML = REPO / "configs" / "paper.yaml"
#: the bound for waits that take microseconds, a harness bound only (every wait returns as
#: soon as its condition holds): 5 s ran out for the serial pty tests at a host load of 30
WAIT_S = 30.0
#: tests pause between ticks, so the emulator's real-time backstop must not fire meanwhile
#: (its plant-time watchdog, 10 SYNCs, is what they exercise); and its periodic heartbeat
#: stays quiet (one at the first SYNC, then only on changes)
TEST_OVERRIDES = ("emulator.wall_watchdog_s=30", "emulator.status_period_s=10")


def load_cfg(*overrides: str, base: Path = SIM_YAML) -> Config:
    return config_mod.load(base, [*TEST_OVERRIDES, *overrides])


def can_overrides(channel: str) -> tuple[str, ...]:
    return ("driver.kind=socketcan", "driver.interface=virtual", f"driver.channel={channel}")


def unique_channel() -> str:
    return f"gripd-test-{uuid.uuid4().hex[:10]}"


class FakeClock:
    """An injected clock (s): it moves only when a test sets or advances it, and by
    ``read_step_s`` per reading (a loop that spins on it must see time pass)."""

    def __init__(self, t_s: float = 0.0, read_step_s: float = 0.0) -> None:
        self.t_s = t_s
        self.read_step_s = read_step_s

    def __call__(self) -> float:
        t = self.t_s
        self.t_s += self.read_step_s
        return t

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s


def poll(
    predicate: Callable[[], bool],
    timeout_s: float = WAIT_S,
    step: Callable[[], object] = lambda: None,
) -> bool:
    """Call ``step`` until ``predicate()`` holds or the deadline passes."""
    end = time.monotonic() + timeout_s
    while not predicate():
        step()
        if predicate():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.0002)  # a poll interval, not a wait for something: see the predicate
    return True


@contextmanager
def pty_pair() -> Iterator[tuple[int, str]]:
    """(master fd, slave path) of a raw pty; the slave stays open (no EIO on the master)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield master, os.ttyname(slave)
    finally:
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Peer:
    """The other end of a driver, as the shared tests see it."""

    name = "peer"
    wire = False  # frames travel over a link (bad frames can be injected)
    serial = False  # a byte stream (CRC, garbage)

    def exchange(self, d: Driver, k: int, cmd: Command | None = None) -> Measurement:
        """One tick: sync, read (once the answers are in), write; returns a copy of the reading."""
        raise NotImplementedError

    def applied_v(self) -> tuple[float, float]:
        raise NotImplementedError

    def wait_applied(self, expected: tuple[float, float]) -> bool:
        return poll(lambda: self.applied_v() == expected)

    def freeze(self) -> None:
        raise NotImplementedError

    def inject(self, d: Driver, arbitration_id: int, data: bytes) -> None:
        raise NotImplementedError

    def inject_raw(self, d: Driver, raw: bytes) -> None:
        raise NotImplementedError


class SimPeer(Peer):
    """The simulated driver's own rig."""

    name = "sim"

    def __init__(self, driver: SimDriver) -> None:
        self.driver = driver

    def exchange(self, d: Driver, k: int, cmd: Command | None = None) -> Measurement:
        d.sync(k)
        m = dataclasses.replace(d.read())
        if cmd is not None:
            d.write(cmd)
        return m

    def applied_v(self) -> tuple[float, float]:
        return self.driver._cmd_arm, self.driver._cmd_finger

    def freeze(self) -> None:
        self.driver.faults.freeze_arm_after_s = 0.0
        self.driver.faults.freeze_finger_after_s = 0.0


class EmulatorPeer(Peer):
    """The rig emulator on the far end of a CAN bus or a serial link."""

    wire = True

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.serial = isinstance(emu.link, SerialLink)
        self.name = "serial" if self.serial else "socketcan"

    def counts(self, d: Driver) -> tuple[int, int]:
        """(taken by the driver, sent by the emulator): bytes on serial, frames on CAN."""
        link = self.emu.link
        if isinstance(link, SerialLink):
            assert isinstance(d, SerialDriver)
            return d.rx_bytes, link.tx_bytes
        assert isinstance(d, SocketCanDriver)
        return d.rx_frames + d.error_frames, link.tx_frames

    def settle(self, d: Driver, since: tuple[int, int]) -> None:
        """Read until the driver has taken everything sent since ``since`` (a ``counts``).

        Deltas, not totals: what the emulator sent while the driver was closed is lost.
        Only receive: ``read()`` after a ``write()`` would start a tick of its own (the
        driver's SYNC when the loop did not send one), and the answer to that SYNC would
        race with these counts.
        """
        assert isinstance(d, BoardDriver)
        rx0, tx0 = since

        def done() -> bool:
            rx, tx = self.counts(d)
            return rx - rx0 >= tx - tx0

        assert poll(done, step=d._receive), f"frames did not arrive: {since} -> {self.counts(d)}"

    def exchange(self, d: Driver, k: int, cmd: Command | None = None) -> Measurement:
        emu = self.emu
        done = emu.syncs_done
        d.sync(k)
        assert d.wait_tick(k, WAIT_S), "no TICK_DONE from the emulator"
        # and the emulator has counted what it sent (for ``counts``)
        assert emu.wait_for(lambda e: e.syncs_done > done, WAIT_S)
        m = dataclasses.replace(d.read())
        if cmd is not None:
            assert isinstance(d, BoardDriver)
            sent = d.tx_frames
            handled = emu.frames_done
            d.write(cmd)
            n = d.tx_frames - sent
            # handled, not just received: a command can make the boards send a status
            # frame, which must be counted before the next tick's ``counts``
            assert emu.wait_for(lambda e: e.frames_done >= handled + n, WAIT_S), "commands lost"
        return m

    def applied_v(self) -> tuple[float, float]:
        return self.emu.applied_v()

    def wait_applied(self, expected: tuple[float, float]) -> bool:
        return self.emu.wait_for(lambda e: e.applied_v() == expected, WAIT_S)

    def freeze(self) -> None:
        self.emu.set_knobs(freeze_arm_after_s=0.0, freeze_finger_after_s=0.0)

    def _flush(self, d: Driver, since: tuple[int, int]) -> None:
        n = self.emu.injected
        assert self.emu.wait_for(lambda e: e.injected_sent >= n, WAIT_S)
        self.settle(d, since)

    def inject(self, d: Driver, arbitration_id: int, data: bytes) -> None:
        since = self.counts(d)
        self.emu.inject(arbitration_id, data)
        self._flush(d, since)

    def inject_raw(self, d: Driver, raw: bytes) -> None:
        since = self.counts(d)
        self.emu.inject_raw(raw)
        self._flush(d, since)


D = TypeVar("D", SocketCanDriver, SerialDriver)


@contextmanager
def _wired(
    driver_type: type[D], cfg: Config, link: CanLink | SerialLink
) -> Iterator[tuple[D, EmulatorPeer]]:
    # lock-step: the emulator sends nothing before the first SYNC, so a driver opened
    # after it started misses nothing (a serial open flushes its input)
    emu = Emulator(cfg, link, mode="lockstep")
    emu.start()
    driver = driver_type(cfg)
    try:
        yield driver, EmulatorPeer(emu)
    finally:
        driver.close()
        emu.stop()
        link.close()


@contextmanager
def can_pair(
    *overrides: str, base: Path = SIM_YAML
) -> Iterator[tuple[SocketCanDriver, EmulatorPeer]]:
    """A SocketCanDriver and the emulator (lock-step) on one python-can virtual channel."""
    channel = unique_channel()
    cfg = load_cfg(*can_overrides(channel), *overrides, base=base)
    with _wired(SocketCanDriver, cfg, CanLink.open("virtual", channel)) as pair:
        yield pair


@contextmanager
def serial_pair(
    *overrides: str, base: Path = SIM_YAML
) -> Iterator[tuple[SerialDriver, EmulatorPeer]]:
    """A SerialDriver on a pty's slave end and the emulator (lock-step) on its master end."""
    with pty_pair() as (master, path):
        cfg = load_cfg("driver.kind=serial", f"driver.port={path}", *overrides, base=base)
        with _wired(SerialDriver, cfg, SerialLink(master, f"pty {path}")) as pair:
            yield pair


@contextmanager
def sim_pair(*overrides: str) -> Iterator[tuple[SimDriver, SimPeer]]:
    driver = SimDriver(load_cfg(*overrides))
    try:
        yield driver, SimPeer(driver)
    finally:
        driver.close()


def run_cycle(
    driver: Driver,
    peer: Peer,
    cfg: Config,
    *,
    idle_ticks: int = 0,
    skips: dict[int, int] | None = None,
) -> dict[str, Any]:
    """The grasp-and-move cycle through ``driver``, tick by tick, as `gripd simulate` runs it.

    The peer is in lock-step, so this is virtual time over the real wire code: the
    same ticks, verify phase and command timing as :func:`gripd.simulate.run_simulation`
    (plus ``idle_ticks`` of standing still first, as a daemon has before its cycle).
    ``skips`` {tick: n}: after that tick's SYNC the loop overslept n deadlines, as the
    real-time loop does on a stalled host (the tick runs as tick + n).
    Returns :func:`cycle_figures`.
    """
    period = cfg.rig.period_s
    first = -VERIFY_TICKS - idle_ticks
    n = round(cfg.sequence.end_s / period) + 1 + VERIFY_TICKS + idle_ticks
    sup, ring, events = supervise(cfg, driver, n + 8)
    driver.open()
    started = False
    k = first - 1
    for _ in range(n):
        k += 1
        if isinstance(peer, EmulatorPeer):
            peer.exchange(driver, k)  # SYNC and its answers in; the tick reads them again
        missed = (skips or {}).get(k, 0)
        if missed:
            driver.skipped(missed)
            k += missed
        sup.tick(k)
        if not started and sup.mode is Mode.INACTIVE and k >= -1:
            started = True
            start_cycle(sup)
    rows, _, _ = ring.read_since(0)
    rows = rows[rows["tick"] >= 0] if idle_ticks else rows
    return cycle_figures(rows, events, cfg)


def cycle_figures(rows: Any, events: list[dict[str, Any]], cfg: Config) -> dict[str, Any]:
    """The figures HIL compares: :func:`grasp_metrics` plus step times from the cycle's start."""
    m = grasp_metrics(rows, events, cfg.rig.period_s, cfg.sequence.grasp_torque_nm)
    steps = {ev["name"]: ev["t_s"] for ev in reversed(m["events"])}
    t0 = steps.get("move_to_object", 0.0)
    m["step_times_s"] = {name: round(t - t0, 6) for name, t in steps.items()}
    m["faults"] = [ev["name"] for ev in events if ev.get("kind") == "fault"]
    return m


# --------------------------------------------------------------------------- raw hosts


class SteppedRig:
    """A supervisor on a board driver against the emulator (lock-step, in a thread),
    ticked by the test on the stepped clock: the tick's SYNC and answer, the supervisor's
    tick, and the emulator has handled the tick's commands before the next one."""

    def __init__(self, driver: BoardDriver, peer: EmulatorPeer) -> None:
        self.driver = driver
        self.emu = peer.emu
        self.peer = peer
        self.sup, self.ring, self.events = supervise(driver.cfg, driver, 1 << 12)
        driver.open()
        self.k = 0
        self.replies: list[dict[str, Any]] = []

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.peer.exchange(self.driver, self.k)
            sent, handled = self.driver.tx_frames, self.emu.frames_done
            self.sup.tick(self.k)
            due = handled + self.driver.tx_frames - sent
            assert self.emu.wait_for(lambda e, due=due: e.frames_done >= due, WAIT_S)
            self.k += 1

    def until(self, done: Callable[[], bool], limit: int = 5000) -> int:
        """Tick until ``done()`` holds after a tick; the ticks it took."""
        for n in range(1, limit + 1):
            self.tick()
            if done():
                return n
        raise AssertionError(f"not within {limit} ticks")

    def send(self, verb: str, **args: Any) -> None:
        assert self.sup.commands.put(Request(verb, args, reply=self.replies.append))


class RawHost:
    """The host's end of the link, frame by frame; each frame is served before ``send``
    returns.  ``frames()``: what the boards sent since the last call, as ``can.Message``
    on either link."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.counter = 0

    def _put(self, arbitration_id: int, data: bytes) -> None:
        raise NotImplementedError

    def _deliver(self, done: int) -> None:
        """Serve the emulator until it has handled frame number ``done + 1``."""
        raise NotImplementedError

    def frames(self) -> list[can.Message]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def send(self, arbitration_id: int, data: bytes) -> None:
        done = self.emu.frames_done
        self._put(arbitration_id, data)
        self._deliver(done)
        assert self.emu.frames_done == done + 1, "the emulator did not take the frame"

    def sync(self, counter: int, flags: int = 0) -> list[can.Message]:
        """SYNC(counter); the frames that came back (in lock-step: up to its TICK_DONE)."""
        self.counter = counter & 0xFF
        self.send(SYNC_ID, encode_sync(self.counter, flags))
        return self.frames()

    def command(
        self, arm_mv: int, finger_mv: int, enable: bool, counter: int | None = None
    ) -> None:
        c = self.counter if counter is None else counter
        self.send(ARM_CMD_ID, encode_arm_cmd(arm_mv, enable, c))
        self.send(FINGER_CMD_ID, encode_finger_cmd(finger_mv, enable, c))

    def tick(
        self, counter: int, arm_mv: int = 0, finger_mv: int = 0, enable: bool = True
    ) -> list[can.Message]:
        frames = self.sync(counter)
        self.command(arm_mv, finger_mv, enable)
        return frames


class CanHost(RawHost):
    """On a python-can virtual channel (which delivers at once)."""

    def __init__(self, emu: Emulator, channel: str) -> None:
        super().__init__(emu)
        self.bus = can.Bus(interface="virtual", channel=channel)

    def _put(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def _deliver(self, done: int) -> None:
        self.emu.serve_once()  # the virtual bus delivered it already

    def frames(self) -> list[can.Message]:
        out = []
        msg = self.bus.recv(0.0)
        while msg is not None:
            out.append(msg)
            msg = self.bus.recv(0.0)
        return out

    def close(self) -> None:
        self.bus.shutdown()


class SerialHost(RawHost):
    """On the slave end of a pty (the emulator on its master end), COBS + CRC framed."""

    def __init__(self, emu: Emulator, path: str) -> None:
        super().__init__(emu)
        assert isinstance(emu.link, SerialLink)
        self.link = emu.link
        self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_NOCTTY)
        self.decoder = StreamDecoder()
        self._taken = 0  # frames the emulator sent that this host has decoded

    def _put(self, arbitration_id: int, data: bytes) -> None:
        self.send_raw(encode_frame(arbitration_id, data))

    def send_raw(self, raw: bytes) -> None:
        """Bytes on the line as they are (garbage included); nothing is served."""
        assert os.write(self.fd, raw) == len(raw)

    def _deliver(self, done: int) -> None:
        # the pty hands the bytes over asynchronously: serve until the frame is in
        assert poll(lambda: self.emu.frames_done > done, step=lambda: self.emu.serve_once(0.01))

    def frames(self) -> list[can.Message]:
        out: list[can.Message] = []

        def read() -> None:
            try:
                chunk = os.read(self.fd, 4096)
            except BlockingIOError:
                return
            for arbitration_id, data in self.decoder.feed(chunk):
                out.append(
                    can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
                )

        assert poll(lambda: self._taken + len(out) >= self.link.tx_frames, step=read)
        self._taken += len(out)
        return out

    def close(self) -> None:
        os.close(self.fd)


@contextmanager
def served_emulator(
    *overrides: str, mode: str = "lockstep", link: str = "can", base: Path = PAPER_YAML
) -> Iterator[tuple[Emulator, RawHost, FakeClock]]:
    """The emulator on a fresh virtual channel (``link="can"``) or a pty (``"serial"``),
    served by hand on a fake clock that starts at 1 s, and a raw host on the other end."""
    if link == "can":
        channel = unique_channel()
        cfg = load_cfg(*can_overrides(channel), *overrides, base=base)
        can_link = CanLink.open("virtual", channel)
        clock = FakeClock(1.0)
        emu = Emulator(cfg, can_link, mode=mode, clock=clock)
        host: RawHost = CanHost(emu, channel)
        try:
            yield emu, host, clock
        finally:
            host.close()
            can_link.close()
        return
    with pty_pair() as (master, path):
        cfg = load_cfg(*overrides, base=base)
        clock = FakeClock(1.0)
        emu = Emulator(cfg, SerialLink(master, f"pty {path}"), mode=mode, clock=clock)
        host = SerialHost(emu, path)
        try:
            yield emu, host, clock
        finally:
            host.close()


#: gripd's board driver against the emulator: over python-can's virtual bus, over a pty
BOARD_PAIRS = [can_pair, serial_pair]


@contextmanager
def stepped_rig(pair: Any, *overrides: str) -> Iterator[SteppedRig]:
    """A :class:`SteppedRig` on ``pair`` (one of BOARD_PAIRS) with TEST_OVERRIDES and
    ``overrides``, ticked until the sensors are verified (INACTIVE)."""
    with pair(*TEST_OVERRIDES, *overrides) as (driver, peer):
        assert isinstance(driver, BoardDriver) and isinstance(peer, EmulatorPeer)
        rig = SteppedRig(driver, peer)
        rig.until(lambda: rig.sup.mode is Mode.INACTIVE)
        yield rig


def by_id(frames: list[can.Message], arbitration_id: int) -> list[can.Message]:
    return [m for m in frames if m.arbitration_id == arbitration_id and not m.is_error_frame]


def arm_status(frames: list[can.Message]) -> tuple[int, int, int, int, int, int] | None:
    """The last ARM_STATUS among ``frames``, decoded."""
    st = by_id(frames, ARM_STATUS_ID)
    return decode_arm_status(st[-1].data) if st else None


# --------------------------------------------------------------------------- two processes


@contextmanager
def emulate(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """A running `gripd emulate --pty ...`; yields the process and the pty path gripd opens."""
    proc = subprocess.Popen(
        [*GRIPD, "emulate", "--pty", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        path = ""
        deadline = time.monotonic() + 60.0
        for line in proc.stdout:  # blocks per line; the process prints two, then serves
            if line.startswith("gripd emulate: pty "):
                path = line.split()[-1]
            if line.startswith("gripd emulate: serving"):
                break
            assert time.monotonic() < deadline, "the emulator did not start"
        assert path.startswith("/dev/"), proc.stderr.read() if proc.stderr else ""
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


@contextmanager
def rig_over_a_pty(
    tmp_path: Path, rig: str, *emu_args: str, gripd_sets: tuple[str, ...] = ()
) -> Iterator[tuple[ApiDaemon, Client, dict[str, Any]]]:
    """`gripd emulate --pty` (configs/sim.yaml, lock-step) with ``emu_args`` and a `gripd
    run` of rig ``rig`` on the stepped clock with the API on its port; an operator's
    client; the stats of both (``gripd``, ``emulator``), filled once both have stopped."""
    emu_stats = tmp_path / "emu.json"
    stats: dict[str, Any] = {}
    with emulate("--config", str(SIM_YAML), "--stats-json", str(emu_stats), *emu_args) as (
        proc,
        path,
    ):
        # the reset of a fault that stays waits 0.5 s of plant time: a loaded host may
        # take longer than the default 2 s for those ticks (a harness bound)
        sets = (
            "driver.kind=serial",
            f"driver.port={path}",
            "loop.clock=stepped",
            "api.command_timeout_s=60",
            *gripd_sets,
        )
        with gripd_api(tmp_path, rig, write_secrets(tmp_path / "secrets"), *sets) as d:
            c = d.client()
            try:
                yield d, c, stats
            finally:
                c.close()
            rc, err, gripd_stats = d.stop()
            assert rc == 0, err
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    stats.update(gripd=gripd_stats, emulator=json.loads(emu_stats.read_text()))
