"""Sensor calibration owned by the drivers: counts -> radians, ADC codes -> N·m.

Strain-gauge chain (half bridge, two active gauges at the beam root):

    Γ = ε E b h² / 6,   ε = 2 V_bridge / (V_ex GF),   V_bridge = V_adc / G,
    V_adc = code · FS / 2^(bits-1)

so torque = (code - offset_counts) · gain_nm_per_count with the gain from the
bridge constants (gauge factor 2.16, 120.2 Ω gauges, excitation, amplifier
gain, ADC) and the beam's section.  ``tare`` moves the offset to the current
reading, in memory only: it runs on the control thread, which touches no file.
:func:`save_offset` writes it atomically to the calibration file (JSON); the
daemon's I/O process does that after each tare, and the file is read back at
open, so a tare survives a restart.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from gripd.config import Config
from gripd.errors import DriverOpenError, OutputError
from gripd.files import write_whole


def torque_per_strain_nm(cfg: Config) -> float:
    """E b h² / 6: the root bending moment per unit surface strain."""
    beam = cfg.hardware.finger.beam
    return beam.youngs_modulus_pa * beam.width_m * beam.thickness_m**2 / 6.0


def gain_nm_per_count(cfg: Config) -> float:
    br = cfg.hardware.bridge
    v_per_code = br.adc_full_scale_v / (1 << (br.adc_bits - 1))
    strain_per_code = 2.0 * v_per_code / br.amplifier_gain / (br.excitation_v * br.gauge_factor)
    return strain_per_code * torque_per_strain_nm(cfg)


class Calibration:
    """Converts raw readings; ``position_rad`` and ``torque_nm`` run every tick."""

    __slots__ = (
        "_file",
        "adc_max",
        "adc_min",
        "gain_nm_per_count",
        "offset_counts",
        "resolution_rad",
    )

    def __init__(self, cfg: Config) -> None:
        self.resolution_rad = cfg.hardware.arm.encoder_resolution_rad
        self.gain_nm_per_count = gain_nm_per_count(cfg)
        self.offset_counts = cfg.driver.calibration.offset_counts
        bits = cfg.hardware.bridge.adc_bits
        self.adc_max = (1 << (bits - 1)) - 1
        self.adc_min = -(1 << (bits - 1))
        f = cfg.driver.calibration.file
        self._file = Path(f) if f else None

    def load(self) -> None:
        """Read the saved offset, if the calibration file exists."""
        if self._file is None or not self._file.exists():
            return
        try:
            data = json.loads(self._file.read_text(encoding="utf-8"))
            offset = float(data["offset_counts"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DriverOpenError(f"calibration file {self._file}: unreadable ({exc})") from None
        if not math.isfinite(offset):
            raise DriverOpenError(f"calibration file {self._file}: offset is not finite")
        self.offset_counts = offset

    def position_rad(self, counts: int) -> float:
        return counts * self.resolution_rad

    def torque_nm(self, code: int) -> float:
        return (code - self.offset_counts) * self.gain_nm_per_count

    def tare(self, mean_code: float) -> float:
        """Make ``mean_code`` read as zero torque (in memory; see :func:`save_offset`)."""
        self.offset_counts = float(mean_code)
        return self.offset_counts

    @property
    def file(self) -> Path | None:
        """The calibration file (``driver.calibration.file``), None when not configured."""
        return self._file


def save_offset(path: Path, offset_counts: float, gain_nm_per_count: float) -> None:
    """Write the calibration file whole, synced (gripd.files.write_whole).

    Never on the control thread: the I/O process calls it after a tare.
    """
    payload = {
        "offset_counts": offset_counts,
        "gain_nm_per_count": gain_nm_per_count,
        "saved_unix_s": time.time(),
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_whole(path, json.dumps(payload, indent=2).encode(), sync=True)
    except OSError as exc:
        raise OutputError(f"cannot save calibration to {path}: {exc.strerror or exc}") from None
