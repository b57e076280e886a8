"""The supervisor's modes (ros2_control-like lifecycle)::

    UNCONFIGURED --sensors verified--> INACTIVE --activate--> ACTIVE
         any --fault/estop--> FAULT --reset (cause gone)--> INACTIVE
         any --stop--> SHUTDOWN

* UNCONFIGURED: driver open, outputs zero, waiting for ``verify_ticks``
  consecutive fresh, plausible readings.
* INACTIVE: outputs zero, sensors watched (a sensor fault still latches).
* ACTIVE: controllers running; the arm starts holding where it is (bumpless).
* FAULT: latched, outputs zero on the tick the fault is seen; the reason is
  kept in the fault registry; only ``reset`` leaves it, and only when the
  cause is gone.  Two causes ``reset`` acts on: a link fault (``bus_error``: a
  latched bus-off, a serial port that vanished), for which it reopens the link
  (``Driver.recover``), and a board's latched fault (``board_fault``), for which
  it sends the boards CLEAR_FAULTS (``Driver.clear_faults``); then it answers
  once readings taken after that are fresh and show no cause, within 0.5 s
  (gripd.handlers.Recovery).  What each code needs (reset, reset once the
  cause is gone, restart): docs/faults.md.

The value is the ``mode`` column of the tick rows (gripd.ring).
"""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2
    FAULT = 3
    SHUTDOWN = 4
