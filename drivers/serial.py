"""The serial driver: the board protocol over a USB-serial link (pyserial).

A thin transport under :class:`~gripd.drivers.boards.BoardDriver`: the same
frames, COBS + CRC-16 framed (:mod:`gripd.drivers.framing`, docs/protocol.md).

* the port opens non-blocking (``timeout=0``, ``write_timeout=0``, exclusive);
  ``driver.low_latency`` asks for ``ASYNC_LOW_LATENCY`` (``ftdi_sio``: a 1 ms
  latency timer instead of 16 ms); a refusal (a pty, another chip) is reported
  in ``health()``, not fatal;
* each tick reads ``in_waiting`` bytes into one :class:`StreamDecoder`, which
  drops and counts damaged frames and is back in step at the next 0x00;
* writes go straight to the descriptor (pyserial's non-blocking ``write`` spins
  on EAGAIN): a full buffer is TX_BUSY and backs off; a partial write costs that
  frame, and the next frame starts with a 0x00 so the boards resynchronise;
* stamps are the wall clock at the read (a byte stream has no kernel stamps).
"""

from __future__ import annotations

import dataclasses
import errno
import os
import select
import time
from pathlib import Path
from typing import Any, Final

import serial

from gripd.config import Config, SerialDriverConfig
from gripd.drivers.base import SensorStatus
from gripd.drivers.boards import TX_BUSY, TX_ERROR, TX_OK, BoardDriver
from gripd.drivers.framing import DELIMITER, StreamDecoder, encode_frame
from gripd.errors import DriverOpenError

__all__ = ["SerialDriver", "open_port"]

_BUS_ERROR: Final = int(SensorStatus.BUS_ERROR)


def open_port(port: str, baudrate: int) -> serial.Serial:
    """A non-blocking, exclusive pyserial port, or DriverOpenError with a clear reason."""
    path = Path(port)
    if not path.exists():
        raise DriverOpenError(
            f"serial port {port}: no such device "
            "(adapter unplugged? `ls /dev/ttyUSB* /dev/ttyACM*`)"
        )
    if not os.access(path, os.R_OK | os.W_OK):
        raise DriverOpenError(
            f"serial port {port}: permission denied (the user needs the group of {port}, "
            "usually dialout)"
        )
    try:
        return serial.Serial(
            port=port, baudrate=baudrate, timeout=0, write_timeout=0, exclusive=True
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DriverOpenError(f"serial port {port}: cannot open: {exc}") from None


def low_latency(port: serial.Serial) -> str:
    """Try ASYNC_LOW_LATENCY; "on", or the reason it is not."""
    try:
        port.set_low_latency_mode(True)
    except (ValueError, NotImplementedError, OSError) as exc:
        return f"unavailable: {exc}"
    return "on"


class SerialDriver(BoardDriver[SerialDriverConfig]):
    """The board protocol on a serial port (``driver.kind: serial``)."""

    kind = "serial"
    config_type = SerialDriverConfig

    def __init__(self, cfg: Config) -> None:
        super().__init__(cfg)
        self.port: serial.Serial | None = None
        self._fd = -1
        self.decoder = StreamDecoder()
        self.low_latency = "not tried"
        self._delimit_next = True
        self.tx_partial = 0
        self.rx_errors = 0
        self.rx_bytes = 0

    def _open(self) -> None:
        d = self.dcfg
        self.port = port = open_port(d.port, d.baudrate)
        self.low_latency = low_latency(port) if d.low_latency else "off (driver.low_latency)"
        port.reset_input_buffer()
        self._fd = port.fileno()
        self.decoder = StreamDecoder()
        self._delimit_next = True  # end whatever the boards may have half-read
        self.tx_partial = self.rx_errors = self.rx_bytes = 0

    def _close(self) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None
            self._fd = -1

    def _send(self, arbitration_id: int, data: bytes) -> int:
        frame = encode_frame(arbitration_id, data)
        if self._delimit_next:
            frame = DELIMITER + frame
        try:
            n = os.write(self._fd, frame)
        except BlockingIOError:
            return TX_BUSY
        except OSError as exc:
            return TX_BUSY if exc.errno == errno.ENOBUFS else TX_ERROR
        if n < len(frame):
            self.tx_partial += 1
            self._delimit_next = True
            return TX_BUSY
        self._delimit_next = False
        return TX_OK

    def _receive(self) -> None:
        port = self.port
        if port is None:
            return
        try:
            n = port.in_waiting
            chunk = port.read(n) if n else b""
        except (serial.SerialException, OSError):
            # e.g. the adapter was unplugged, or the pty's other end closed
            self.rx_errors += 1
            self._link_bits = _BUS_ERROR
            return
        self._link_bits = 0
        if not chunk:
            return
        self.rx_bytes += len(chunk)
        stamp = time.time()
        on_frame = self._on_frame
        for arbitration_id, data in self.decoder.feed(chunk):
            on_frame(arbitration_id, data, stamp)

    def _wait_rx(self, timeout_s: float) -> None:
        if self._fd < 0:
            return
        try:
            select.select([self._fd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            pass  # the next receive reports the port

    def link_errors(self) -> int:
        d = self.decoder
        return d.crc_errors + d.cobs_errors + d.malformed + d.oversize + self.rx_errors

    def health(self) -> dict[str, Any]:
        h = super().health()
        # the decoder's counters (frames_ok, crc_errors, cobs_errors, ...) and the port's
        link = dataclasses.asdict(self.decoder.stats())
        link.update(rx_bytes=self.rx_bytes, rx_errors=self.rx_errors, tx_partial=self.tx_partial)
        h.update(port=self.dcfg.port, low_latency=self.low_latency, link=link)
        return h
