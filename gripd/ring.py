"""Per-tick rows: one fixed binary layout, a single-producer ring over any buffer.

The control thread packs one row per tick with ``struct.pack_into`` (no
allocation beyond the call) into a ring that lives in a ``bytearray`` (same
process) or in shared memory (the I/O process reads it).  Readers view the
same bytes as a numpy structured array.

Layout: a 64-byte header (``count``: rows written so far, ``capacity``, row
size, ``consumed``: how far the reader has got, which the producer watches),
then ``capacity`` rows.  The producer writes the row, then the count
(x86 keeps stores in order; CPython does not reorder them).  The count is
read and written as one aligned 8-byte word through ctypes: ``struct`` packs
byte by byte, and a reader catching a half-written count (seen under qemu,
possible anywhere) would step back and return rows twice.  A reader copies
rows [since, count) and re-reads the count afterwards: rows the producer may
have overwritten meanwhile are reported as lost, never returned torn.
"""

from __future__ import annotations

import ctypes
import struct
from enum import IntFlag
from typing import Final

import numpy as np

#: (name, struct code, unit/meaning) of every column, in order
TICK_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("tick", "q", "tick index since start; t = tick * period"),
    ("t_s", "d", "control time (s)"),
    ("arm_reference_rad", "d", "θ*"),
    ("arm_position_rad", "d", "θ measured"),
    ("arm_voltage_desired_v", "d", "arm voltage before saturation"),
    ("arm_voltage_v", "d", "arm voltage applied"),
    ("torque_reference_nm", "d", "Γ*"),
    ("torque_nm", "d", "Γ measured"),
    ("finger_voltage_desired_v", "d", "finger voltage before saturation"),
    ("finger_voltage_v", "d", "finger voltage applied"),
    ("wake_latency_s", "d", "how late the tick started after its deadline"),
    ("compute_s", "d", "time from wake-up to outputs written"),
    ("sensor_status", "I", "gripd.drivers.SensorStatus bits"),
    ("flags", "H", "gripd.ring.Flags bits"),
    ("mode", "B", "gripd.supervisor.Mode"),
    ("step", "B", "gripd.control.sequence.Step"),
)

TICK_STRUCT = struct.Struct("<" + "".join(code for _, code, _ in TICK_FIELDS))
TICK_DTYPE = np.dtype([(name, "<" + code) for name, code, _ in TICK_FIELDS])
assert TICK_DTYPE.itemsize == TICK_STRUCT.size
ROW_SIZE: Final = TICK_STRUCT.size
_PACK_ROW: Final = TICK_STRUCT.pack_into
FIELD_NAMES = tuple(name for name, _, _ in TICK_FIELDS)

HEADER = struct.Struct("<QQQ")
HEADER_SIZE: Final = 64
#: the consumer's progress word, after the header's (count, capacity, row size)
_CONSUMED_OFFSET = HEADER.size


class Flags(IntFlag):
    """Bits of the ``flags`` column."""

    IP = 1 << 0  # initial position reached (paper's I.P. switch)
    FP = 1 << 1  # final position reached (F.P.)
    IMPACT = 1 << 2  # impact detected, torque under control
    ARM_FRESH = 1 << 3
    FINGER_FRESH = 1 << 4
    FAULT = 1 << 5
    ESTOP = 1 << 6
    OVERRUN = 1 << 7  # deadlines were skipped before this tick
    HOMED = 1 << 8  # the arm's encoder has seen its index (Measurement.arm_homed)


def word(buf: memoryview, offset: int) -> ctypes.c_uint64:
    """An 8-byte counter in ``buf`` read and written as one aligned machine word."""
    if offset % 8:
        raise ValueError("a shared counter must be 8-byte aligned")
    return ctypes.c_uint64.from_buffer(buf, offset)


def ring_bytes(capacity: int) -> int:
    return HEADER_SIZE + capacity * ROW_SIZE


class TickRing:
    """Ring of tick rows over ``buf`` (at least ``ring_bytes(capacity)`` bytes)."""

    #: the views into the buffer ``release`` drops (mypyc: attributes that may be deleted)
    __deletable__ = ("_count", "_consumed", "_rows")

    def __init__(self, buf: memoryview | bytearray, capacity: int, *, init: bool = True) -> None:
        self.buf = memoryview(buf) if not isinstance(buf, memoryview) else buf
        if init:
            HEADER.pack_into(self.buf, 0, 0, capacity, ROW_SIZE)
        else:
            _, cap, size = HEADER.unpack_from(self.buf, 0)
            if size != ROW_SIZE:
                raise ValueError(f"ring row size {size} != {ROW_SIZE}: incompatible versions")
            capacity = cap
        self.capacity = capacity
        #: the shared row count, one aligned word (see the module docstring)
        self._count = word(self.buf, 0)
        #: how far the consumer has got (its ``since``): the producer's view of its progress
        self._consumed = word(self.buf, _CONSUMED_OFFSET)
        if init:
            self._consumed.value = 0
        self._rows = np.frombuffer(self.buf, dtype=TICK_DTYPE, count=capacity, offset=HEADER_SIZE)
        #: rows this producer has written (the shared count, kept here as a native int)
        self._written = self._count.value

    @classmethod
    def in_memory(cls, capacity: int) -> TickRing:
        return cls(bytearray(ring_bytes(capacity)), capacity)

    # ------------------------------------------------------------------ producer

    def push(
        self,
        tick: int,
        t_s: float,
        arm_reference_rad: float,
        arm_position_rad: float,
        arm_voltage_desired_v: float,
        arm_voltage_v: float,
        torque_reference_nm: float,
        torque_nm: float,
        finger_voltage_desired_v: float,
        finger_voltage_v: float,
        wake_latency_s: float,
        compute_s: float,
        sensor_status: int,
        flags: int,
        mode: int,
        step: int,
    ) -> None:
        """Append one row (values in TICK_FIELDS order): the producer's hot path.

        A method of the compiled ring: the compiled supervisor calls it with its floats
        unboxed, and only ``pack_into`` boxes them (once).
        """
        n = self._written
        _PACK_ROW(
            self.buf,
            HEADER_SIZE + (n % self.capacity) * ROW_SIZE,
            tick,
            t_s,
            arm_reference_rad,
            arm_position_rad,
            arm_voltage_desired_v,
            arm_voltage_v,
            torque_reference_nm,
            torque_nm,
            finger_voltage_desired_v,
            finger_voltage_v,
            wake_latency_s,
            compute_s,
            sensor_status,
            flags,
            mode,
            step,
        )
        n += 1
        self._written = n
        self._count.value = n

    # ------------------------------------------------------------------ consumer

    def written(self) -> int:
        return self._count.value

    def consumed(self) -> int:
        """What the consumer last said it has taken (``mark_consumed``)."""
        return self._consumed.value

    def mark_consumed(self, since: int) -> None:
        self._consumed.value = since

    def release(self) -> None:
        """Drop the views into the buffer (so shared memory can be unmapped)."""
        del self._count, self._consumed, self._rows
        self.buf.release()

    def read_since(self, since: int) -> tuple[np.ndarray, int, int]:
        """Rows [since, now): (copy of the rows, the next ``since``, rows lost to overwriting)."""
        end = self.written()
        cap = self.capacity
        lost = 0
        start = since
        if end - start > cap:
            lost = end - start - cap
            start = end - cap
        if end <= start:
            return self._rows[:0].copy(), max(end, since), lost
        i0, i1 = start % cap, end % cap
        if i0 < i1:
            out = self._rows[i0:i1].copy()
        else:
            out = np.concatenate((self._rows[i0:], self._rows[:i1]))
        # rows the producer overwrote while we copied are not trustworthy
        after = self.written()
        over = after - cap - start
        if over > 0:
            out = out[over:]
            lost += over
        return out, end, lost
