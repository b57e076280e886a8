"""Figures of merit of a grasp-and-move run, computed from its tick rows and events."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from gripd.control.sequence import Step
from gripd.supervisor import Mode

#: the torque error is judged from this long after the end of the ramp (s)
TORQUE_SETTLE_S = 0.5
#: arm voltage chatter: u minus its centred moving average over this long (s), judged
#: during the move to the object less this much at either end (s)
CHATTER_AVERAGE_S = 0.05
CHATTER_MARGIN_S = 0.5
#: the final step of a cycle that ran to its end
_DONE = Step.DONE.name.lower()


def _first(events: Sequence[dict[str, Any]], name: str) -> float | None:
    for ev in events:
        if ev.get("kind") == "step" and ev.get("name") == name:
            return float(ev["t_s"])
    return None


def _last_step(events: Sequence[dict[str, Any]]) -> str | None:
    for ev in reversed(events):
        if ev.get("kind") == "step":
            return str(ev.get("name"))
    return None


def outcome(events: Sequence[dict[str, Any]]) -> str | None:
    """The last grasp's outcome: its final step event's ``data.outcome`` (None: none ended)."""
    for ev in reversed(events):
        data = ev.get("data")
        if ev.get("kind") == "step" and isinstance(data, dict) and "outcome" in data:
            return str(data["outcome"])
    return None


def grasp_metrics(
    rows: np.ndarray, events: Sequence[dict[str, Any]], period_s: float, grasp_torque_nm: float
) -> dict[str, Any]:
    """Arm tracking, voltages, impact, torque tracking and release figures.

    * arm errors: over every tick in which the controllers were active;
    * voltages: applied (saturated) and desired maxima;
    * torque RMS error: from ``TORQUE_SETTLE_S`` after the ramp's end until the
      release starts, relative to the grasp torque;
    * torque overshoot: the largest Γ - Γ* from impact to release, relative to
      the grasp torque (0 when the torque never exceeds its reference);
    * arm chatter: RMS of the applied arm voltage minus its ``CHATTER_AVERAGE_S``
      centred moving average, and its total variation per second, over the move to
      the object (from its start to I.P.) less ``CHATTER_MARGIN_S`` at both ends.
    """
    active = rows["mode"] == int(Mode.ACTIVE)
    t = rows["t_s"]
    err = rows["arm_reference_rad"] - rows["arm_position_rad"]
    a_err = err[active]
    out: dict[str, Any] = {
        "arm_max_abs_error_rad": float(np.max(np.abs(a_err))) if a_err.size else math.nan,
        "arm_rms_error_rad": float(np.sqrt(np.mean(a_err**2))) if a_err.size else math.nan,
        "arm_max_abs_voltage_v": float(np.max(np.abs(rows["arm_voltage_v"]))),
        "arm_max_abs_voltage_desired_v": float(np.max(np.abs(rows["arm_voltage_desired_v"]))),
        "finger_max_abs_voltage_v": float(np.max(np.abs(rows["finger_voltage_v"]))),
        "finger_max_abs_voltage_desired_v": float(np.max(np.abs(rows["finger_voltage_desired_v"]))),
    }
    impact = _first(events, "impact")
    ramp = _first(events, "grasp_ramp")
    release = _first(events, "release")
    out["impact_time_s"] = impact
    out["impact_tick"] = round(impact / period_s) if impact is not None else None
    terr = rows["torque_reference_nm"] - rows["torque_nm"]
    rms = math.nan
    if ramp is not None and release is not None:
        # the ramp lasts until grasp_hold starts
        hold = _first(events, "grasp_hold") or ramp
        window = (t >= hold + TORQUE_SETTLE_S) & (t < release)
        if window.any():
            rms = float(np.sqrt(np.mean(terr[window] ** 2)))
        out["torque_window_s"] = [hold + TORQUE_SETTLE_S, release]
    out["torque_rms_error_nm"] = rms
    out["torque_rms_error_rel"] = rms / abs(grasp_torque_nm) if grasp_torque_nm else math.nan
    over = 0.0
    if impact is not None:
        end = release if release is not None else float(t[-1])
        w = (t >= impact) & (t < end)
        if w.any():
            over = max(0.0, float(np.max(-terr[w])))
    out["torque_overshoot_nm"] = over
    out["torque_overshoot_rel"] = over / abs(grasp_torque_nm) if grasp_torque_nm else math.nan
    out.update(_chatter(rows, events, period_s))
    # from the events, not the last row: the daemon's I/O side finishes a cycle on its
    # final step's event, which can come before that tick's row (completed was False there)
    out["completed"] = _last_step(events) == _DONE
    out["outcome"] = outcome(events)
    out["events"] = [
        {"name": ev["name"], "t_s": ev["t_s"], "detail": ev.get("detail", "")}
        for ev in events
        if ev.get("kind") in ("step", "fault")
        or (ev.get("kind") == "info" and ev.get("name") in ("slipped", "lost"))
    ]
    return out


def _chatter(
    rows: np.ndarray, events: Sequence[dict[str, Any]], period_s: float
) -> dict[str, float]:
    start, end = _first(events, "move_to_object"), _first(events, "approach")
    t = rows["t_s"]
    window = None
    if start is not None and end is not None:
        window = (t >= start + CHATTER_MARGIN_S) & (t <= end - CHATTER_MARGIN_S)
    if window is None or window.sum() < 2:
        return {"arm_chatter_v": math.nan, "arm_voltage_variation_v_per_s": math.nan}
    u = rows["arm_voltage_v"]
    n = max(1, round(CHATTER_AVERAGE_S / period_s))
    average = np.convolve(u, np.ones(n) / n, mode="same")
    du = np.abs(np.diff(u[window]))
    return {
        "arm_chatter_v": float(np.sqrt(np.mean((u - average)[window] ** 2))),
        "arm_voltage_variation_v_per_s": float(du.sum() / (du.size * period_s)),
    }
