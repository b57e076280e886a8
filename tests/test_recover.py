"""Recovery without a restart (Driver.recover, handlers.reset), over a real pty.

The serial port is a path (a symlink, as udev gives a USB adapter) to a pty's slave
end; the boards' side is the test on the master end, answering each SYNC with an
ENCODER and a STRAIN frame.  The port vanishes (the master closed: the driver's writes
fail with EIO; the path removed) and comes back (a new pty behind the same path):
`reset` refuses while it is gone, saying why, and once it is back reopens it and
answers when the reopened link's readings are fresh (the rig back to INACTIVE).
"""

from __future__ import annotations

import os
import select
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from gripd import config as config_mod
from gripd.commands import Request
from gripd.drivers.framing import DELIMITER, StreamDecoder, encode_frame
from gripd.drivers.protocol import (
    ARM_CMD_ID,
    ENCODER_ID,
    STRAIN_ID,
    SYNC_ID,
    decode_arm_cmd,
    decode_sync,
    encode_encoder,
    encode_strain,
)
from gripd.drivers.serial import SerialDriver
from gripd.ring import TickRing
from gripd.supervisor import Mode, Supervisor

REPO = Path(__file__).resolve().parents[1]
#: a deadline for what takes microseconds (a loaded host)
WAIT_S = 10.0


class Board:
    """The boards on a pty's master end: each SYNC answered for its counter."""

    def __init__(self, link: Path) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.tty = os.ttyname(slave)
        os.close(slave)  # the driver's open keeps the pty up
        os.set_blocking(self.master, False)
        self.decoder = StreamDecoder()
        self.code = 0
        #: the counters of the SYNCs and ARM_CMDs this board read, in order
        self.syncs: list[int] = []
        self.commands: list[int] = []
        link.unlink(missing_ok=True)
        link.symlink_to(self.tty)

    def answer(self) -> int:
        """Wait for a SYNC; answer every SYNC read; the bytes written."""
        deadline = time.monotonic() + WAIT_S
        while True:
            left = deadline - time.monotonic()
            assert left > 0, "no SYNC from the driver"
            if not select.select([self.master], [], [], left)[0]:
                continue
            sent = 0
            for arbitration_id, data in self.decoder.feed(os.read(self.master, 4096)):
                if arbitration_id == ARM_CMD_ID:
                    self.commands.append(decode_arm_cmd(data)[2])
                if arbitration_id == SYNC_ID:
                    counter, _flags = decode_sync(data)
                    self.syncs.append(counter)
                    sent += os.write(
                        self.master,
                        DELIMITER
                        + encode_frame(ENCODER_ID, encode_encoder(0, counter))
                        + DELIMITER
                        + encode_frame(STRAIN_ID, encode_strain(self.code, counter)),
                    )
            if sent:
                return sent

    def close(self) -> None:
        os.close(self.master)


class Rig:
    """A supervisor on the serial driver, ticked by hand: SYNC, the board's answer
    (when it is there), then the tick."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.cfg = config_mod.load(
            REPO / "configs" / "sim.yaml", ["driver.kind=serial", f"driver.port={link}"]
        )
        self.driver = SerialDriver(self.cfg)
        self.board: Board | None = None
        self.plug()
        self.driver.open()
        self.sup = Supervisor(self.cfg, self.driver, TickRing.in_memory(1 << 12), verify_ticks=3)
        self.k = 0
        self.replies: list[dict[str, Any]] = []

    def tick(self, n: int = 1, answer: bool = True) -> None:
        """``answer``: wait for the board's answer (its port is open on the pty)."""
        for _ in range(n):
            self.driver.sync(self.k)
            board = self.board
            if board is not None and answer:
                sent = board.answer()
                port = self.driver.port
                assert port is not None
                # every byte of the answer there before the tick reads (a frame split
                # across reads would be read a tick late)
                deadline = time.monotonic() + WAIT_S
                while port.in_waiting < sent:
                    assert time.monotonic() < deadline, "the answer did not arrive"
                    time.sleep(0.0002)  # a poll interval: the condition is the wait
            self.sup.tick(self.k)
            self.k += 1

    def unplug(self) -> None:
        """The adapter pulled out: its pty gone, its path too; the next tick faults."""
        assert self.board is not None
        self.board.close()
        self.board = None
        self.link.unlink()
        self.tick()
        assert self.sup.mode is Mode.FAULT and self.sup.faults.active == ["bus_error"]

    def plug(self) -> None:
        """Plugged in again: a new pty behind the same path, the boards answering."""
        self.board = Board(self.link)
        self.board.code = round(self.driver.calibration.offset_counts)  # zero torque

    def send(self, verb: str) -> None:
        assert self.sup.commands.put(Request(verb, {}, reply=self.replies.append))

    def cmd(self, verb: str) -> dict[str, Any]:
        n = len(self.replies)
        self.send(verb)
        self.tick()
        assert len(self.replies) == n + 1, f"{verb}: no reply on its tick"
        return self.replies[-1]

    def events(self, name: str) -> list[Any]:
        return [e for e in self.sup.events if e["name"] == name]


@contextmanager
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path / "ttyGRIPD")
    try:
        yield r
    finally:
        r.driver.close()
        if r.board is not None:
            r.board.close()


def test_a_port_that_vanishes_and_returns_is_reopened_by_reset(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        r.tick(5)
        assert r.sup.mode is Mode.INACTIVE
        r.unplug()
        # gone: reset tries to reopen it and says why it could not
        rep = r.cmd("reset")
        assert rep["error"]["code"] == "cause_present", rep
        assert "bus_error" in rep["error"]["message"]
        assert "no such device" in rep["error"]["message"], rep
        assert r.sup.mode is Mode.FAULT and len(r.events("link_not_reopened")) == 1
        r.tick(3)
        assert r.sup.mode is Mode.FAULT
        r.plug()
        n = len(r.replies)
        r.send("reset")
        # the reset's tick: its SYNC went out on the old port; the port reopened, the
        # readings of the new one not yet back
        r.tick(answer=False)
        assert len(r.replies) == n and r.sup.mode is Mode.FAULT
        assert len(r.events("link_reopened")) == 1
        reset_tick = r.k - 1
        r.tick(2)
        assert len(r.replies) == n + 1, "the reset was not answered"
        rep = r.replies[-1]
        assert rep["ok"] and rep["mode"] == "inactive" and rep["link"] == "reopened", rep
        assert rep["applied_tick"] == reset_tick + 1  # the reopened port's first readings
        # the reset's tick kept its counter: its command went out on the new port with
        # it, and no SYNC but the next ticks' (the boards take one command per SYNC)
        board = r.board
        assert board is not None
        assert board.commands[0] == reset_tick & 0xFF, board.commands
        assert board.syncs[:2] == [(reset_tick + 1) & 0xFF, (reset_tick + 2) & 0xFF]
        assert r.sup.mode is Mode.INACTIVE and r.sup.faults.active == []
        h = r.driver.health()
        assert (h["recoveries"], h["recover_failures"]) == (2, 1)
        r.tick(3)  # the reopened port carries the readings on
        assert r.sup.mode is Mode.INACTIVE and r.sup.last_meas.arm_fresh
        assert r.cmd("activate")["mode"] == "active"


def test_a_reopened_port_without_readings_refuses_the_reset(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        r.tick(5)
        r.unplug()
        # the port is back, but the boards are silent (powered off)
        silent = Board(r.link)
        try:
            n = len(r.replies)
            r.send("reset")
            ticks = 0
            while len(r.replies) == n:
                r.tick()  # nothing answers: no wait for an answer
                ticks += 1
                assert ticks < 10_000
            rep = r.replies[-1]
            assert rep["error"]["code"] == "cause_present", rep
            assert rep["error"]["message"] == (
                "the link was reopened, but 0.5 s later: no fresh readings"
            )
            assert r.sup.mode is Mode.FAULT
            assert ticks == pytest.approx(0.5 / r.cfg.rig.period_s, abs=2)
        finally:
            silent.close()


def test_a_new_fault_while_the_reopened_link_is_checked_is_not_cleared(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        r.tick(5)
        r.unplug()
        r.plug()
        n = len(r.replies)
        r.send("reset")
        r.send("estop")  # on the same tick, after the reset
        r.tick(answer=False)
        assert len(r.replies) == n + 2
        assert r.replies[n]["error"]["code"] == "faulted", r.replies[n]
        assert "estop" in r.replies[n]["error"]["message"]
        r.tick(3)
        assert r.sup.mode is Mode.FAULT and "estop" in r.sup.faults.active
