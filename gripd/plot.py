"""The six panels of the paper's Fig. 8 from any recording."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gripd.errors import OutputError
from gripd.files import save_figure

#: sequence events marked on every panel: (event name, label, colour)
MARKS = (
    ("approach", "I.P.", "tab:green"),
    ("impact", "impact", "tab:red"),
    ("release", "F.P.", "tab:purple"),
)


def fig8(
    rows: np.ndarray, events: Sequence[dict[str, Any]], out: str | os.PathLike[str], title: str = ""
) -> None:
    """Write the Fig. 8 panels (a)-(f) as a PNG."""
    if not len(rows):
        raise OutputError("the recording has no ticks to plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rows["t_s"]
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    (a, d), (b, e), (c, f) = axes
    a.plot(t, rows["arm_reference_rad"], "k--", lw=1, label="θ*")
    a.plot(t, rows["arm_position_rad"], "tab:blue", lw=1, label="θ")
    a.set_ylabel("arm position (rad)")
    a.set_title("(a) arm position and reference")
    a.legend(loc="upper right")
    b.plot(t, rows["arm_reference_rad"] - rows["arm_position_rad"], "tab:blue", lw=0.8)
    b.set_ylabel("θ* − θ (rad)")
    b.set_title("(b) arm tracking error")
    b.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    c.plot(t, rows["arm_voltage_desired_v"], color="0.7", lw=0.6, label="desired")
    c.plot(t, rows["arm_voltage_v"], "tab:blue", lw=0.8, label="applied")
    c.set_ylabel("arm voltage (V)")
    c.set_title("(c) arm control voltage")
    c.legend(loc="upper right")
    d.plot(t, rows["torque_reference_nm"], "k--", lw=1, label="Γ*")
    d.plot(t, rows["torque_nm"], "tab:orange", lw=0.8, label="Γ")
    d.set_ylabel("torque (N·m)")
    d.set_title("(d) grasp torque and reference")
    d.legend(loc="upper right")
    e.plot(t, rows["torque_reference_nm"] - rows["torque_nm"], "tab:orange", lw=0.8)
    e.set_ylabel("Γ* − Γ (N·m)")
    e.set_title("(e) torque tracking error")
    f.plot(t, rows["finger_voltage_desired_v"], color="0.7", lw=0.6, label="desired")
    f.plot(t, rows["finger_voltage_v"], "tab:orange", lw=0.8, label="applied")
    f.set_ylabel("finger voltage (V)")
    f.set_title("(f) finger control voltage")
    f.legend(loc="upper right")
    for name, label, colour in MARKS:
        for ev in events:
            if ev.get("kind") == "step" and ev.get("name") == name:
                for ax in axes.flat:
                    ax.axvline(ev["t_s"], color=colour, lw=0.8, ls=":")
                a.annotate(
                    label,
                    (ev["t_s"], a.get_ylim()[1]),
                    color=colour,
                    fontsize=8,
                    ha="left",
                    va="top",
                    rotation=90,
                )
                break
    for ev in events:  # every fault raised (a black box is drawn around one)
        data = ev.get("data")
        if ev.get("kind") == "fault" and isinstance(data, dict) and data.get("what") == "raised":
            for ax in axes.flat:
                ax.axvline(ev["t_s"], color="tab:red", lw=1.0)
            a.annotate(
                str(ev.get("name")),
                (ev["t_s"], a.get_ylim()[0]),
                color="tab:red",
                fontsize=8,
                ha="right",
                va="bottom",
                rotation=90,
            )
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    for ax in axes.flat:
        ax.grid(True, lw=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    # whole or not at all: a daemon stopped by a signal does not wait for its plot
    save_figure(fig, Path(out), dpi=110)
