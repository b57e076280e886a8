"""The rehearsal: a twin of the supervisor, ticked in the spin before each deadline.

Why (``python -m tests.bench.tick_split``, docs/control.md section 11): on the sim
driver a tick costs 3.6 µs back to back but 29-50 µs (p99 76-102) paced at 2 ms.
The difference is not Python work but the CPU's caches: during the 1.8 ms sleep the
host's other work (on a VM, the hypervisor's too) takes them, and the tick then runs
its code from memory.  A second supervisor on its own plant, ticked just before the
deadline, brings the same code back into the caches, and the real tick that follows
finds it there (p99 14-18 µs in that bench).

The twin shares nothing with the rig: its own simulated plant (no fault knobs, so it
never stalls or raises), its own tick ring, its own empty command queue, no event
sink.  Its outputs go nowhere.  It runs in the spin, where the control thread burns
its CPU anyway, and only when enough of the spin is left (``ControlLoop``); it keeps
running the grasp cycle, so the controllers' and the sequence's code is the code it
warms.  An exception inside it ends the rehearsals, never the loop.
"""

from __future__ import annotations

from typing import Final

from gripd.commands import CommandError, Request
from gripd.config import Config, SimDriverConfig
from gripd.drivers.sim import SimDriver
from gripd.lifecycle import Mode
from gripd.ring import TickRing
from gripd.supervisor import Supervisor

#: the twin looks at its cycle this often (ticks): restarting it allocates
CHECK_EVERY: Final = 256
#: the twin's own ring (its rows are never read)
RING_TICKS: Final = 64
#: the verbs that bring the twin from each mode to ACTIVE (then a grasp starts its cycle)
_TO_ACTIVE: Final = {Mode.FAULT: ("reset", "activate"), Mode.INACTIVE: ("activate",)}


class Rehearsal:
    """Call it once per period, before the real tick, with time to spare."""

    def __init__(self, cfg: Config) -> None:
        twin_cfg = cfg.model_copy(update={"driver": SimDriverConfig()})
        driver = SimDriver(twin_cfg)
        driver.open()
        self.sup = Supervisor(twin_cfg, driver, TickRing.in_memory(RING_TICKS))
        self.tick_index = 0
        #: grasp cycles the twin has started (faults it cleared count as a restart too)
        self.restarts = 0
        # before the loop: its sensors verified and its first cycle started, so that the
        # loop's rehearsals do not allocate that cycle's objects
        while self.sup.mode is Mode.UNCONFIGURED and self.tick_index < CHECK_EVERY:
            self()
        self._keep_cycling()

    def __call__(self) -> None:
        sup = self.sup
        k = self.tick_index
        sup.tick(k)
        self.tick_index = k + 1
        if k % CHECK_EVERY == 0:
            self._keep_cycling()

    def _keep_cycling(self) -> None:
        """Back into a running grasp cycle: faults cleared, active, a new grasp."""
        sup = self.sup
        mode = sup.mode
        if mode is Mode.UNCONFIGURED:
            return  # still verifying its sensors
        seq = sup.sequence
        if mode is Mode.ACTIVE and seq is not None and not seq.finished:
            return
        self.restarts += 1
        for verb in (*_TO_ACTIVE.get(mode, ()), "grasp"):
            try:
                reply = sup.apply(Request(verb))
            except CommandError:
                return  # tried again CHECK_EVERY ticks later
            if reply is None or not reply["ok"]:
                return  # refused, or a reset waiting for readings: the same


def rehearsal_for(cfg: Config) -> Rehearsal | None:
    """The daemon's rehearsal: on the wall clock when ``loop.rehearse``, else none."""
    if cfg.loop.rehearse and cfg.loop.clock == "wall":
        return Rehearsal(cfg)
    return None
