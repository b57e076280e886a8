"""The CAN driver: the board protocol on python-can (SocketCAN ``can0`` on the rig).

A thin transport under :class:`~gripd.drivers.boards.BoardDriver`:

* ``can.Bus(interface=driver.interface, channel=driver.channel)``; any python-can
  interface works, ``virtual`` serves in-process tests.  On ``socketcan`` the
  kernel filters the receive side down to :data:`~gripd.drivers.protocol.GRIPD_RX_IDS`
  (error frames bypass ID filters: python-can sets ``CAN_RAW_ERR_FILTER`` to
  ``CAN_ERR_MASK`` unless told to ignore them).  Other interfaces would filter in
  software and drop the error frames too, so there the driver filters itself
  (and counts the unknown IDs).
* each tick the socket is drained with ``recv(timeout=0)`` until it is empty
  (at most :data:`MAX_DRAIN` frames); stamps are the kernel's (``msg.timestamp``,
  ``SO_TIMESTAMPNS``, wall clock).
* bus health from error frames (``linux/can/error.h``): all counted by class;
  ``CAN_ERR_BUSOFF`` starts a bus-off, ``CAN_ERR_RESTARTED`` (the kernel's
  ``restart-ms``) or the next data frame from a board ends it (a test rig's
  TICK_DONE does not); ``bus_off_policy`` ``recover``
  reports BUS_ERROR while the bus is off, ``fault`` latches it until reopened.
  Error-passive / back-to-active transitions (``CAN_ERR_CRTL``) are counted and
  shown, not faulted: the data still flows and its freshness is checked anyway.
* sends: ``ENOBUFS`` (or python-can's "transmit buffer full") is TX_BUSY and
  backs off; any other error is TX_ERROR (link down, BUS_ERROR).
"""

from __future__ import annotations

import errno
import select
import socket
import struct
from pathlib import Path
from typing import Any, Final

import can

from gripd.config import Config, SocketCanDriverConfig
from gripd.drivers.base import SensorStatus
from gripd.drivers.boards import TX_BUSY, TX_ERROR, TX_OK, BoardDriver
from gripd.drivers.protocol import GRIPD_RX_IDS, MESSAGES, TICK_DONE_ID
from gripd.errors import DriverOpenError

__all__ = ["ERROR_CLASSES", "MAX_DRAIN", "SocketCanDriver", "id_filters", "open_bus"]

#: frames taken per tick at most: a flooded bus cannot hold the control thread
MAX_DRAIN: Final = 64

# linux/can/error.h: the error class is in the ID of an error frame
CAN_ERR_CRTL: Final = 0x004
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_RESTARTED: Final = 0x100
#: data[1] of a CAN_ERR_CRTL frame
CAN_ERR_CRTL_RX_PASSIVE: Final = 0x10
CAN_ERR_CRTL_TX_PASSIVE: Final = 0x20
CAN_ERR_CRTL_ACTIVE: Final = 0x40

#: error class bit -> name (health counters)
ERROR_CLASSES: Final = (
    (0x001, "tx_timeout"),
    (0x002, "lost_arbitration"),
    (CAN_ERR_CRTL, "controller"),
    (0x008, "protocol"),
    (0x010, "transceiver"),
    (0x020, "no_ack"),
    (CAN_ERR_BUSOFF, "bus_off"),
    (0x080, "bus_error"),
    (CAN_ERR_RESTARTED, "restarted"),
    (0x200, "error_counters"),
)

#: send errors that mean "queue full, try later" (None: python-can's own "buffer full")
_TX_BUSY_CODES: Final = frozenset({None, errno.ENOBUFS, errno.EAGAIN})
_IFF_UP: Final = 0x1
_BUS_ERROR: Final = int(SensorStatus.BUS_ERROR)


def id_filters(ids: tuple[int, ...]) -> list[dict[str, Any]]:
    """python-can receive filters passing exactly these standard IDs."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def _check_netdev(channel: str) -> None:
    """A clear reason for a missing or down SocketCAN interface (python-can's is cryptic)."""
    dev = Path("/sys/class/net") / channel
    if not channel or "/" in channel or not dev.exists():
        raise DriverOpenError(
            f"CAN interface {channel!r}: no such network interface "
            f"(`ip link show` lists them; `ip link add dev {channel} type vcan` "
            "makes a virtual one)"
        )
    try:
        flags = int((dev / "flags").read_text(encoding="ascii").strip(), 16)
    except (OSError, ValueError):
        return  # cannot tell: let the bind report
    if not flags & _IFF_UP:
        raise DriverOpenError(
            f"CAN interface {channel!r} is down (`ip link set {channel} up`, "
            "with its bitrate for a real controller)"
        )


def open_bus(
    interface: str,
    channel: str,
    *,
    bitrate: int,
    receive_ids: tuple[int, ...] | None = None,
    error_frames: bool = True,
) -> can.BusABC:
    """A python-can bus, or DriverOpenError with a reason a user can act on.

    ``receive_ids``: kernel receive filters (socketcan only, see the module docstring).
    """
    kwargs: dict[str, Any] = {}
    if interface == "socketcan":
        _check_netdev(channel)
        if receive_ids is not None:
            kwargs["can_filters"] = id_filters(receive_ids)
        kwargs["ignore_rx_error_frames"] = not error_frames
    try:
        return can.Bus(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            reason = "this kernel has no SocketCAN (AF_CAN sockets are not supported)"
        else:
            reason = exc.strerror or str(exc)
        raise DriverOpenError(f"CAN interface {channel!r} ({interface}): {reason}") from None
    except (can.CanError, ValueError, ImportError, TypeError) as exc:
        raise DriverOpenError(f"CAN interface {channel!r} ({interface}): {exc}") from None


# linux/can.h: struct can_frame (classic CAN), and the flag bits of its can_id
_CAN_FRAME: Final = struct.Struct("=IB3x8s")
CAN_EFF_FLAG: Final = 0x80000000
CAN_RTR_FLAG: Final = 0x40000000
CAN_ERR_FLAG: Final = 0x20000000
CAN_ERR_MASK: Final = 0x1FFFFFFF
_CAN_SFF_MASK: Final = 0x7FF
_TIMESPEC: Final = struct.Struct("@ll")
_ANCILLARY: Final = socket.CMSG_SPACE(_TIMESPEC.size)
_DONTWAIT: Final = socket.MSG_DONTWAIT
_PAD: Final = bytes(8)


class RawCan:
    """The kernel socket under python-can's ``SocketcanBus``, used directly per frame.

    python-can opens and binds the socket and sets the receive filters, the error
    filter and ``SO_TIMESTAMPNS``; a frame through the socket itself then costs one
    syscall and one struct instead of python-can's select, Message object and logging
    (measured in the vcan VM: 40 us against 550 us per frame; on a host, a few us
    against ~10).  Nothing here blocks (``MSG_DONTWAIT``).
    """

    __slots__ = ("fd", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()

    @classmethod
    def of(cls, bus: can.BusABC) -> RawCan | None:
        """The raw socket of a socketcan bus; None for other interfaces."""
        sock = getattr(bus, "socket", None)
        return (
            cls(sock) if isinstance(sock, socket.socket) and sock.family == socket.AF_CAN else None
        )

    def send(self, can_id: int, data: bytes) -> int:
        """TX_OK, TX_BUSY (queue full: ENOBUFS / EAGAIN) or TX_ERROR."""
        try:
            self.sock.send(_CAN_FRAME.pack(can_id, len(data), data + _PAD[len(data) :]), _DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return TX_BUSY
        except OSError as exc:
            return TX_BUSY if exc.errno == errno.ENOBUFS else TX_ERROR
        return TX_OK

    def recv(self) -> tuple[int, bytes, float] | None:
        """(can_id with its flag bits, data, kernel stamp in s) or None if nothing waits.

        OSError (the interface went away) is the caller's.
        """
        try:
            frame, ancillary, _flags, _addr = self.sock.recvmsg(
                _CAN_FRAME.size, _ANCILLARY, _DONTWAIT
            )
        except (BlockingIOError, InterruptedError):
            return None
        can_id, dlc, data = _CAN_FRAME.unpack(frame)
        stamp = 0.0
        for _level, _type, value in ancillary:
            sec, nsec = _TIMESPEC.unpack_from(value)
            stamp = sec + nsec * 1e-9
        return can_id, data[: min(dlc, 8)], stamp


class SocketCanDriver(BoardDriver[SocketCanDriverConfig]):
    """The board protocol on a python-can bus (``driver.kind: socketcan``)."""

    config_type = SocketCanDriverConfig
    kind = "socketcan"
    #: the open bus (None while closed), and its kernel socket on socketcan
    bus: can.BusABC | None = None
    raw: RawCan | None = None

    def __init__(self, cfg: Config) -> None:
        super().__init__(cfg)
        # one preallocated message per ID we send; only data changes per tick
        self._tx_msgs = {
            m.frame_id: can.Message(
                arbitration_id=m.frame_id, is_extended_id=False, dlc=m.dlc, data=bytes(m.dlc)
            )
            for m in MESSAGES
        }
        self._reset_bus_state()

    def _reset_bus_state(self) -> None:
        self.error_frames = 0
        self.error_classes = {name: 0 for _, name in ERROR_CLASSES}
        self.bus_off = False
        self.bus_off_events = 0
        self.bus_off_recoveries = 0
        self.error_passive = False
        self.error_passive_events = 0
        self.rx_errors = 0
        self.rx_foreign = 0
        self.rx_drain_capped = 0
        self.kernel_filters = False

    # ------------------------------------------------------------------ lifecycle

    def _open(self) -> None:
        d = self.dcfg
        self._reset_bus_state()
        self.bus = open_bus(d.interface, d.channel, bitrate=d.bitrate, receive_ids=GRIPD_RX_IDS)
        self.raw = RawCan.of(self.bus)
        # python-can falls back to software filtering when the kernel refuses the filter
        self.kernel_filters = bool(getattr(self.bus, "_is_filtered", False))

    def _close(self) -> None:
        if self.bus is not None:
            self.raw = None
            self.bus.shutdown()
            self.bus = None

    # ------------------------------------------------------------------ transport

    def _send(self, arbitration_id: int, data: bytes) -> int:
        raw = self.raw
        if raw is not None:
            return raw.send(arbitration_id, data)
        bus = self.bus
        if bus is None:
            return TX_ERROR
        msg = self._tx_msgs[arbitration_id]
        msg.data = data  # type: ignore[assignment]  # python-can takes any bytes-like
        msg.dlc = len(data)
        try:
            bus.send(msg)
        except can.CanOperationError as exc:
            return TX_BUSY if exc.error_code in _TX_BUSY_CODES else TX_ERROR
        except can.CanError:
            return TX_ERROR
        return TX_OK

    def _receive(self) -> None:
        if self.raw is not None:
            self._receive_raw(self.raw)
            return
        bus = self.bus
        if bus is None:
            return
        recv = bus.recv
        on_message = self._on_message
        link_error = False
        for _ in range(MAX_DRAIN):
            try:
                msg = recv(0.0)
            except can.CanError:
                self.rx_errors += 1
                link_error = True
                break
            if msg is None:
                break
            on_message(msg)
        else:
            self.rx_drain_capped += 1
        self._link_bits = self._bus_error_bits(link_error)

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error(msg.arbitration_id, msg.data)
        elif msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            self._foreign()
        else:
            if self.bus_off and msg.arbitration_id != TICK_DONE_ID:
                self._end_bus_off()  # traffic again: the controller is back on the bus
            self._on_frame(msg.arbitration_id, msg.data, msg.timestamp)

    def _wait_rx(self, timeout_s: float) -> None:
        raw = self.raw
        if timeout_s < 0.0:
            timeout_s = 0.0
        if raw is not None:
            try:
                select.select([raw.fd], [], [], timeout_s)
            except (OSError, ValueError):
                pass  # the next receive reports the link
            return
        bus = self.bus
        if bus is None:
            return
        try:
            msg = bus.recv(timeout_s)  # python-can's own wait (the virtual bus has no fd)
        except can.CanError:
            return  # the next receive reports it
        if msg is not None:
            self._on_message(msg)

    def _receive_raw(self, raw: RawCan) -> None:
        """The same drain on the kernel socket (socketcan)."""
        recv = raw.recv
        on_frame = self._on_frame
        link_error = False
        for _ in range(MAX_DRAIN):
            try:
                got = recv()
            except OSError:
                self.rx_errors += 1
                link_error = True
                break
            if got is None:
                break
            can_id, data, stamp = got
            if can_id & CAN_ERR_FLAG:
                self._on_error(can_id & CAN_ERR_MASK, data)
            elif can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG):
                self._foreign()
            else:
                can_id &= _CAN_SFF_MASK
                if self.bus_off and can_id != TICK_DONE_ID:  # a board's frame, not the rig's
                    self._end_bus_off()
                on_frame(can_id, data, stamp)
        else:
            self.rx_drain_capped += 1
        self._link_bits = self._bus_error_bits(link_error)

    def _foreign(self) -> None:
        """An extended, remote or FD frame: not ours."""
        self.rx_foreign += 1
        self.unknown_id += 1

    def _bus_error_bits(self, link_error: bool) -> int:
        return _BUS_ERROR if (link_error or self.bus_off) else 0

    def _on_error(self, cls: int, data: bytes | bytearray) -> None:
        """One error frame: ``cls`` its error class bits, ``data`` its details."""
        self.error_frames += 1
        for bit, name in ERROR_CLASSES:
            if cls & bit:
                self.error_classes[name] += 1
        if cls & CAN_ERR_BUSOFF:
            self.bus_off_events += 1
            self.bus_off = True
            if self.dcfg.bus_off_policy == "fault":
                self._latched_bits |= _BUS_ERROR
        if cls & CAN_ERR_RESTARTED and self.bus_off:
            self._end_bus_off()
        if cls & CAN_ERR_CRTL and len(data) > 1:
            state = data[1]
            if state & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                if not self.error_passive:
                    self.error_passive_events += 1
                self.error_passive = True
            if state & CAN_ERR_CRTL_ACTIVE:
                self.error_passive = False

    def link_errors(self) -> int:
        return self.error_frames + self.rx_errors

    def _end_bus_off(self) -> None:
        self.bus_off = False
        self.bus_off_recoveries += 1

    def health(self) -> dict[str, Any]:
        h = super().health()
        d = self.dcfg
        state = "bus_off" if self.bus_off else ("error_passive" if self.error_passive else "active")
        bus = {
            "state": state,
            "policy": d.bus_off_policy,
            "bus_error_latched": bool(self._latched_bits),
        }
        for name in (
            "bus_off_events",
            "bus_off_recoveries",
            "error_passive_events",
            "error_frames",
            "rx_errors",
            "rx_foreign",
            "rx_drain_capped",
        ):
            bus[name] = getattr(self, name)
        bus["error_classes"] = {k: v for k, v in self.error_classes.items() if v}
        h.update(
            interface=d.interface, channel=d.channel, kernel_filters=self.kernel_filters, bus=bus
        )
        return h
