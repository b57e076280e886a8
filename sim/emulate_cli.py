"""`gripd emulate`: the rig emulator on a CAN channel or a serial link.

    gripd emulate --config FILE [--set k=v] [--channel CH | --interface IF]
                  [--port TTY | --pty] [--lockstep | --wall-clock]
                  [--duration S] [--stats-json PATH] [fault knob flags]

The link defaults to the config's driver section (``driver.interface`` /
``driver.channel`` of a socketcan config: the boards sit on gripd's bus).  A
serial link needs the boards' end: ``--port TTY``, or ``--pty`` to make a pty
pair and print the path gripd should open.  Once serving it prints one line
``gripd emulate: serving <mode> on <link>`` (tests wait for it).  Every fault
flag is shorthand for ``--set emulator.faults.<key>=<value>`` and is validated
with the config.  SIGTERM/SIGINT end it with exit 0 (stats written);
a bad config exits 2, a link that cannot open exits 1.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tty
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gripd import cli
from gripd import config as config_mod
from gripd.errors import OutputError, UsageError

if TYPE_CHECKING:
    from gripd.sim.emulator import Link

#: flag, emulator.faults key, metavar, help
_FAULT_FLAGS: tuple[tuple[str, str, str, str], ...] = (
    ("--drop-probability", "drop_probability", "P", "lose each sensor frame with probability P"),
    (
        "--drop-burst-at",
        "drop_burst_at_s",
        "S",
        "lose the sensor frames of a burst of SYNCs from S",
    ),
    ("--drop-burst-ticks", "drop_burst_ticks", "N", "SYNCs in that burst (default 3)"),
    ("--delay", "delay_s", "S", "send each sensor frame S seconds after its SYNC"),
    (
        "--delay-probability",
        "delay_probability",
        "P",
        "with --delay: delay each sensor frame with probability P (default 1)",
    ),
    (
        "--corrupt-probability",
        "corrupt_probability",
        "P",
        "damage each sensor frame with probability P (serial: a byte; CAN: its DLC)",
    ),
    (
        "--command-drop-probability",
        "command_drop_probability",
        "P",
        "lose each command frame on its way to the board with probability P",
    ),
    ("--stop-after", "stop_after_s", "S", "stop answering at S (the boards die)"),
    ("--error-frames-at", "error_frames_at_s", "S", "CAN: send error frames at S"),
    ("--error-frame-count", "error_frame_count", "N", "how many (default 5)"),
    ("--bus-off-at", "bus_off_at_s", "S", "CAN: send a bus-off error frame at S"),
    ("--bus-off-duration", "bus_off_s", "S", "silence after the bus-off, then restart"),
    ("--freeze-arm-after", "freeze_arm_after_s", "S", "repeat the last ENCODER frame from S"),
    ("--freeze-finger-after", "freeze_finger_after_s", "S", "repeat the last STRAIN frame from S"),
    ("--arm-range", "arm_range_v", "V", "the arm board rejects commands beyond +-V"),
    ("--finger-range", "finger_range_v", "V", "the finger board rejects commands beyond +-V"),
    (
        "--board-fault",
        "board_fault",
        "KIND",
        "a board reports a fault of its own: overtemp, supply_fault or amp_fault",
    ),
    ("--board-fault-at", "board_fault_at_s", "S", "from S (default 0)"),
    ("--board-fault-duration", "board_fault_s", "S", "its cause lasts S (default: for good)"),
    ("--board-fault-board", "board_fault_board", "B", "which board: arm (default) or finger"),
    ("--fault-seed", "seed", "N", "seed of the random knobs"),
)


def add_parser(subparsers: Any) -> None:
    """Add the ``emulate`` sub-command to gripd's parser."""
    p = subparsers.add_parser(
        "emulate",
        help="run the rig emulator: the simulated rig behind the boards' wire protocol",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    cli._add_config_args(p)
    link = p.add_argument_group("link (default: the config's driver section)")
    link.add_argument("--channel", metavar="CH", help="CAN channel, e.g. vcan0")
    link.add_argument("--interface", metavar="IF", help="python-can interface (socketcan)")
    link.add_argument("--port", metavar="TTY", help="serial port: the boards' end of the link")
    link.add_argument(
        "--pty", action="store_true", help="make a pty pair; print the path gripd should open"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--lockstep",
        dest="mode",
        action="store_const",
        const="lockstep",
        help="advance the plant one period per SYNC (default: emulator.mode)",
    )
    mode.add_argument(
        "--wall-clock",
        dest="mode",
        action="store_const",
        const="wall_clock",
        help="advance the plant with real time",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--stats-json", metavar="PATH", help="write the emulator's figures here at exit")
    p.add_argument(
        "--priority",
        type=int,
        default=0,
        metavar="N",
        help="SCHED_FIFO priority of the emulator (0: keep SCHED_OTHER; refusal is not fatal)",
    )
    p.add_argument(
        "--cpu", type=int, metavar="N", help="pin the emulator to CPU N (refusal is not fatal)"
    )
    faults = p.add_argument_group(
        "fault knobs (emulator.faults.*; times on the emulator's clock: plant time in "
        "lock-step, real time in wall-clock mode)"
    )
    for flag, key, metavar, text in _FAULT_FLAGS:
        faults.add_argument(flag, dest=f"fault_{key}", metavar=metavar, help=text)
    p.set_defaults(func=cmd_emulate)


def _overrides(args: argparse.Namespace) -> list[str]:
    out = list(args.overrides)
    for _flag, key, _m, _h in _FAULT_FLAGS:
        value = getattr(args, f"fault_{key}")
        if value is not None:
            out.append(f"emulator.faults.{key}={value}")
    if args.mode is not None:
        out.append(f"emulator.mode={args.mode}")
    return out


def _open_link(cfg: config_mod.Config, args: argparse.Namespace) -> Link:
    from gripd.drivers.serial import open_port
    from gripd.sim.emulator import CanLink, SerialLink

    d = cfg.driver
    serial_flags = args.port is not None or args.pty
    if serial_flags and (args.channel or args.interface):
        raise UsageError("give a CAN link (--channel/--interface) or a serial one (--port/--pty)")
    if args.port is not None and args.pty:
        raise UsageError("--port and --pty are alternatives")
    baudrate = d.baudrate if isinstance(d, config_mod.SerialDriverConfig) else 1_000_000
    if args.pty:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: the link carries binary frames
        path = os.ttyname(slave)

        def close_pty() -> None:
            os.close(master)
            os.close(slave)

        print(f"gripd emulate: pty {path}", flush=True)
        return SerialLink(master, f"pty {path}", close_pty)
    if args.port is not None:
        port = open_port(args.port, baudrate)
        return SerialLink(port.fileno(), f"serial {args.port}", port.close)
    if isinstance(d, config_mod.SerialDriverConfig) and not args.channel:
        raise UsageError("the config's driver is serial: give the boards' end with --port or --pty")
    can_cfg = d if isinstance(d, config_mod.SocketCanDriverConfig) else None
    channel = args.channel or (can_cfg.channel if can_cfg else None)
    if channel is None:
        raise UsageError("no CAN channel: give --channel (the config's driver is not socketcan)")
    interface = args.interface or (can_cfg.interface if can_cfg else "socketcan")
    bitrate = can_cfg.bitrate if can_cfg else 1_000_000
    return CanLink.open(interface, channel, bitrate)


def _realtime(priority: int, cpu: int | None) -> None:
    """SCHED_FIFO and CPU affinity for the emulator, each tried, neither fatal."""
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            print(f"gripd emulate: CPU {cpu} refused ({exc}); not pinned")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, ValueError) as exc:
            print(f"gripd emulate: SCHED_FIFO {priority} refused ({exc}); running SCHED_OTHER")


def _write_stats(path: str, stats: dict[str, Any]) -> None:
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None


def cmd_emulate(args: argparse.Namespace) -> int:
    from gripd.sim.emulator import Emulator

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0 s, got {args.duration}")
    cfg = config_mod.load(args.config, _overrides(args))
    link = _open_link(cfg, args)
    try:
        emu = Emulator(cfg, link)

        def stop(_signum: int, _frame: object) -> None:
            emu.request_stop()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        _realtime(args.priority, args.cpu)
        print(f"gripd emulate: serving {emu.mode} on {link.name}", flush=True)
        emu.run(args.duration)
    finally:
        link.close()
    if args.stats_json:
        _write_stats(args.stats_json, emu.stats())
    sys.stdout.flush()
    return 0
