"""Graded health: warnings, below faults, for what degrades before it fails.

Once a second (a loop hook of `gripd run`, on the control thread; never per tick)
:meth:`Health.check` turns running totals into figures over the last second and
grades each against its code's thresholds in gripd.faults.CODES (``raise_at``,
``clear_at``): a warning is raised when its figure reaches ``raise_at`` and cleared
once it stays at or below ``clear_at`` for ``CLEAR_WINDOWS`` seconds in a row, so a
figure hovering at the threshold does not flap.  The figures:

* ``overruns``: skipped deadlines per deadline passed (ControlLoop.overruns);
* ``readings_lost``: sensor readings not fresh or sampled before their tick, per
  reading (SafetyMonitor.arm_lost/finger_lost, Supervisor.late_readings);
* ``bus_errors``: the driver's link errors per deadline (Driver.counters: refused
  sends, wrong lengths, CAN error frames, serial CRC and framing errors);
* ``commands_unconfirmed``: the boards' status frames whose LAST_CMD_COUNTER lags
  ours, per status frame (Driver.counters);
* ``io_lag``: seconds of ticks the I/O process has yet to take (the tick ring).

``realtime_refused`` is raised once at start (:meth:`Health.realtime`); the I/O
process raises ``disk_low`` and ``calibration_unsaved`` through the internal
``health`` verb; the supervisor raises and clears ``not_homed`` on the tick the arm
board's readings change it (a state, not a rate: no window, no hysteresis).  A
warning never touches the outputs; it is in the registry, so in ``state``,
``faults``, the events and systemd's STATUS=.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from gripd.faults import CLEAR_WINDOWS, CODES

if TYPE_CHECKING:
    from gripd.loop import ControlLoop, RealtimeReport
    from gripd.supervisor import Supervisor

__all__ = ["CLEAR_WINDOWS", "Grade", "Health"]


class Grade:
    """One graded figure's hysteresis."""

    __slots__ = ("active", "calm", "clear_at", "code", "raise_at")

    def __init__(self, code: str) -> None:
        info = CODES[code]
        assert info.raise_at is not None and info.clear_at is not None, code
        self.code = code
        self.raise_at = info.raise_at
        self.clear_at = info.clear_at
        self.active = False
        self.calm = 0

    def update(self, value: float) -> bool | None:
        """True: raise it now; False: clear it now; None: no change."""
        if not self.active:
            if value >= self.raise_at:
                self.active = True
                self.calm = 0
                return True
            return None
        if value > self.clear_at:
            self.calm = 0
            return None
        self.calm += 1
        if self.calm >= CLEAR_WINDOWS:
            self.active = False
            return False
        return None


class Health:
    """The graded warnings of one `gripd run`; ``check`` once a second on the control thread."""

    def __init__(
        self,
        sup: Supervisor,
        loop: ControlLoop,
        io_lag_ticks: Callable[[], int | None],
        wall_period_s: float,
    ) -> None:
        self.sup = sup
        self.loop = loop
        self._io_lag = io_lag_ticks
        self._period_s = wall_period_s
        self.grades = {
            code: Grade(code)
            for code in (
                "overruns",
                "readings_lost",
                "bus_errors",
                "commands_unconfirmed",
                "io_lag",
            )
        }
        self._last: tuple[int, int, int, int, int, int] | None = None

    def realtime(self, report: RealtimeReport) -> None:
        """``realtime_refused`` when a real-time step the config asks for was refused."""
        refused = [
            f"{name}: {detail}"
            for name, ok, detail in report.steps
            if not ok and not detail.startswith("disabled")
        ]
        if refused:
            self.sup.warn("realtime_refused", "; ".join(refused))

    def check(self) -> None:
        """Grade the last second's figures; raise or clear what changed."""
        loop, sup = self.loop, self.sup
        safety = sup.safety
        errors, confirmed, unconfirmed = sup.driver.counters()
        now = (
            loop.ticks_run + loop.overruns,
            loop.overruns,
            safety.arm_lost + safety.finger_lost + sup.late_readings,
            errors,
            confirmed,
            unconfirmed,
        )
        last, self._last = self._last, now
        if last is None:
            return
        deadlines, overruns, readings, errs, good, bad = (
            a - b for a, b in zip(now, last, strict=True)
        )
        if deadlines <= 0:
            return
        ran = deadlines - overruns
        self._grade("overruns", overruns / deadlines, f"{overruns} of {deadlines} ticks overran")
        if ran > 0:
            self._grade(
                "readings_lost",
                readings / (2 * ran),
                f"{readings} of {2 * ran} readings lost or late",
            )
        self._grade("bus_errors", errs / deadlines, f"{errs} link errors in {deadlines} ticks")
        if good + bad:
            self._grade(
                "commands_unconfirmed",
                bad / (good + bad),
                f"{bad} of {good + bad} board status frames did not confirm our commands",
            )
        lag = self._io_lag()
        if lag is not None:
            lag_s = lag * self._period_s
            self._grade("io_lag", lag_s, f"the I/O process is {lag_s:.2f} s of ticks behind")

    def _grade(self, code: str, value: float, message: str) -> None:
        change = self.grades[code].update(value)
        if change is True:
            self.sup.warn(code, f"{message} in the last second")
        elif change is False:
            self.sup.clear_warning(code)
