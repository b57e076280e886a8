"""`gripctl`: command-line client of gripd's Zenoh API (docs/api.md).

    gripctl [--connect ENDPOINT]... [--rig NAME] [--user U --password-file F]
            [--tls-ca PEM [--tls-cert PEM --tls-key PEM]] [--timeout S] [--json] COMMAND

Exit codes: 0 done, 1 refused by the daemon (its message printed), 2 usage,
3 no daemon reachable within the timeout.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from gripd.api.client import Client
from gripd.api.protocol import Keys
from gripd.api.zconfig import ClientOptions, SecretFileError, read_password
from gripd.commands import VERB_BY_NAME, VERB_TABLE, Arg, Reply
from gripd.errors import ApiError, ApiRefusedError, ApiUnreachableError, GripdError, UsageError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


# ---------------------------------------------------------------------- output


def _out(args: argparse.Namespace, data: Any, text: str) -> None:
    print(json.dumps(data) if args.json else text, flush=True)


def _num(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, int | float) else "-"


def _status_text(s: Reply) -> str:
    arm, fin, lp = s.get("arm", {}), s.get("finger", {}), s.get("loop", {})
    faults = ", ".join(s.get("faults") or []) or "-"
    return "\n".join(
        [
            f"rig {s.get('rig')}  mode {s.get('mode')}  step {s.get('step')}  "
            f"t {_num(s.get('t_s'), '.3f')} s  faults {faults}",
            f"arm     θ {_num(arm.get('position_rad'), '+.4f')} rad  "
            f"θ* {_num(arm.get('reference_rad'), '+.4f')} rad  "
            f"u {_num(arm.get('voltage_v'), '+.3f')} V  "
            f"homed {'yes' if arm.get('homed') else 'no'}",
            f"finger  Γ {_num(fin.get('torque_nm'), '+.5f')} N·m  "
            f"Γ* {_num(fin.get('reference_nm'), '+.5f')} N·m  "
            f"u {_num(fin.get('voltage_v'), '+.4f')} V  "
            f"contact {'yes' if fin.get('contact') else 'no'}",
            f"loop    wake p99 {_num((lp.get('wake_p99_s') or 0) * 1e6, '.0f')} µs  "
            f"compute p99 {_num((lp.get('compute_p99_s') or 0) * 1e6, '.0f')} µs  "
            f"overruns {lp.get('overruns')}  rows lost {lp.get('rows_lost')}",
        ]
    )


def _reply_text(verb: str, r: Reply) -> str:
    extra = {k: v for k, v in r.items() if k not in ("ok", "applied_tick", "applied_t_s", "mode")}
    details = "  ".join(f"{k} {v}" for k, v in extra.items())
    return (
        f"{verb}: done at tick {r.get('applied_tick')} (t {_num(r.get('applied_t_s'), '.3f')} s), "
        f"mode {r.get('mode')}" + (f"  {details}" if details else "")
    )


def _check(verb: str, r: Reply) -> Reply:
    """An error reply becomes ApiRefusedError with the daemon's code and message."""
    if not r.get("ok"):
        err = r.get("error") or {}
        raise ApiRefusedError(f"{verb} refused: {err.get('code')}: {err.get('message')}")
    return r


# ---------------------------------------------------------------------- commands


def _rig(c: Client, args: argparse.Namespace) -> str:
    if args.rig:
        return str(args.rig)
    rigs = c.rigs()
    if len(rigs) == 1:
        return rigs[0]
    if not rigs:
        raise ApiUnreachableError(f"no rig alive at {', '.join(c.opts.connect)}")
    raise UsageError(f"several rigs are up ({', '.join(rigs)}): name one with --rig")


def cmd_list(c: Client, args: argparse.Namespace) -> int:
    rigs = c.rigs()
    if not rigs:
        raise ApiUnreachableError(f"no rig alive at {', '.join(c.opts.connect)}")
    rows: list[dict[str, Any]] = []
    lines: list[str] = []
    for rig in rigs:
        try:
            st: Reply | None = c.call(rig, "status")
        except ApiError:
            st = None
        rows.append({"rig": rig, "status": st})
        if st is not None and st.get("ok"):
            faults = ",".join(st.get("faults") or []) or "-"
            lines.append(f"{rig:<16} {st.get('mode'):<12} {st.get('step'):<16} {faults}")
        else:
            lines.append(f"{rig:<16} (status not available)")
    _out(args, rows, "\n".join(lines))
    return 0


def cmd_status(c: Client, args: argparse.Namespace) -> int:
    r = _check("status", c.call(_rig(c, args), "status"))
    _out(args, r, _status_text(r))
    return 0


def cmd_faults(c: Client, args: argparse.Namespace) -> int:
    r = _check("faults", c.call(_rig(c, args), "faults"))
    lines = [
        f"active faults: {', '.join(r.get('active') or []) or '-'}   "
        f"warnings: {', '.join(r.get('warnings') or []) or '-'}"
    ]
    for f in [*r.get("faults", []), *r.get("warning_records", [])]:
        state = "ACTIVE" if f.get("active") else "cleared"
        lines += [
            f"  {f.get('code'):<20} {f.get('level', 'fault'):<7} {state:<8} "
            f"count {f.get('count')}  last {_num(f.get('last_s'), '.3f')} s  {f.get('message')}",
            f"  {'':<20} cause: {f.get('cause')}",
            f"  {'':<20} fix:   {f.get('fix')} (cleared by {f.get('clears')})",
        ]
        if f.get("blackbox"):
            lines.append(f"  {'':<20} black box: {f['blackbox']}")
    _out(args, r, "\n".join(lines))
    return 0


def cmd_config(c: Client, args: argparse.Namespace) -> int:
    r = _check("config", c.call(_rig(c, args), "config"))
    _out(args, r, json.dumps(r.get("config"), indent=2))
    return 0


def cmd_simple(c: Client, args: argparse.Namespace) -> int:
    """A verb of the table whose command-line options are its arguments."""
    verb = VERB_BY_NAME[args.command]
    payload = {
        a.name: getattr(args, a.name) for a in verb.args if getattr(args, a.name) is not None
    }
    timeout = None
    if verb.name == "tare":  # the tare runs that many ticks before it replies
        ticks = payload.get("ticks") or _default("tare", "ticks")
        timeout = c.opts.timeout_s + 0.01 * float(ticks)
    r = _check(verb.name, c.call(_rig(c, args), verb.name, payload, timeout_s=timeout))
    _out(args, r, _reply_text(verb.name, r))
    if verb.name == "tare" and r.get("file") and not r.get("saved"):
        # applied, but gripd will come back with the old offset after a restart
        raise ApiError(f"tare applied but not saved to {r['file']}: {r.get('save_error')}")
    return 0


def _default(verb: str, arg: str) -> Any:
    return next(a.default for a in VERB_BY_NAME[verb].args if a.name == arg)


def cmd_call(c: Client, args: argparse.Namespace) -> int:
    """Any verb with a raw JSON payload (scripts, debugging)."""
    r = c.call(_rig(c, args), args.verb, payload=args.payload.encode() if args.payload else None)
    _out(args, r, json.dumps(r))
    return 0 if r.get("ok") else 1


_FINISHED = {"done": 0, "fault": 1, "cancelled": 1}
#: how long `grasp --wait` waits for the event after the state showed the end (s)
_EVENT_GRACE_S = 0.5


def cmd_grasp(c: Client, args: argparse.Namespace) -> int:
    rig = _rig(c, args)
    keys = Keys(rig)
    params = {
        a.name: getattr(args, a.name) for a in VERB_BY_NAME["grasp"].args if hasattr(args, a.name)
    }
    inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    subs = []
    if args.wait:
        subs.append(c.subscribe(keys.events, lambda s: inbox.put(("event", s.payload.to_bytes()))))
        subs.append(c.subscribe(keys.state, lambda s: inbox.put(("state", s.payload.to_bytes()))))
        subs.append(c.watch_alive(lambda name, up: inbox.put(("alive", (name, up)))))
    r = _check("grasp", c.call(rig, "grasp", params))
    _out(args, r, _reply_text("grasp", r))
    if not args.wait:
        return 0
    t0 = float(r.get("applied_t_s", 0.0))
    deadline = time.monotonic() + args.wait_timeout if args.wait_timeout else math.inf
    #: a finished step seen in the state; used if its event does not follow soon
    from_state: tuple[float, str, dict[str, Any]] | None = None
    while True:
        now = time.monotonic()
        if from_state is not None and now >= from_state[0]:
            return _grasp_end(args, from_state[1], from_state[2])
        if now >= deadline:
            raise ApiUnreachableError(f"the grasp did not finish within {args.wait_timeout:g} s")
        wake = min(deadline, from_state[0] if from_state else math.inf)
        try:
            kind, data = inbox.get(timeout=None if math.isinf(wake) else wake - now)
        except queue.Empty:
            continue
        if kind == "alive":
            name, up = data
            if name == rig and not up:
                raise ApiUnreachableError(f"rig {rig!r} vanished during the grasp")
            continue
        msg = json.loads(data)
        if (msg.get("t_s") or 0.0) < t0:
            continue
        if kind == "state":
            # events are the record; the state carries the step too, for an event lost
            step = msg.get("step")
            if from_state is None and step in _FINISHED:
                from_state = (time.monotonic() + _EVENT_GRACE_S, step, msg)
            continue
        if not args.json:
            print(
                f"  t {msg.get('t_s'):9.3f} s  {msg.get('kind'):<8} {msg.get('name'):<16} "
                f"{msg.get('detail') or ''}",
                flush=True,
            )
        else:
            print(json.dumps(msg), flush=True)
        ev_kind, name = msg.get("kind"), msg.get("name")
        # every ending sends one final step event (done, fault, cancelled) before the
        # mode or fault events it causes; a fault event first means that one was lost
        if ev_kind == "step" and name in _FINISHED:
            return _grasp_end(args, name, msg)
        if ev_kind == "fault":
            return _grasp_end(args, "fault", msg)


def _grasp_end(args: argparse.Namespace, step: str, msg: dict[str, Any]) -> int:
    """The grasp's end: its outcome (the final step event's, or the state's) and exit code.

    Exit 0 when the cycle completed and kept the object (``held``, ``slipped``)."""
    data = msg.get("data")
    outcome = data.get("outcome") if isinstance(data, dict) else msg.get("outcome")
    if outcome is None:
        outcome = "fault" if step == "fault" else None
    if args.json:
        print(json.dumps({"end": step, "outcome": outcome, "t_s": msg.get("t_s")}), flush=True)
    if _FINISHED.get(step, 1) or outcome not in ("held", "slipped"):
        detail = msg.get("detail") or ", ".join(msg.get("faults") or []) or step
        raise ApiRefusedError(f"the grasp ended {outcome or step}: {detail}")
    if not args.json:
        print(f"grasp: {outcome} at t {msg.get('t_s'):.3f} s", flush=True)
    return 0


def cmd_campaign(c: Client, args: argparse.Namespace) -> int:
    """The grasp's parameters swept on a live rig, one cycle after another (gripd.campaign)."""
    from gripd.campaign import LiveRig, Sweep, run_live
    from gripd.cli import progress_bar
    from gripd.config import parse_override

    if not args.trial_timeout > 0:
        raise UsageError(f"--trial-timeout must be > 0, got {args.trial_timeout}")
    sweeps = [Sweep.parse(s) for s in args.sweep]
    fixed: dict[str, Any] = {}
    for item in args.overrides:
        path, value = parse_override(item)
        if len(path) != 2 or path[0] != "sequence":
            raise UsageError(f"--set {item!r}: a live campaign sets sequence.* keys only")
        fixed[path[1]] = value
    rig = LiveRig(
        c, _rig(c, args), trial_timeout_s=args.trial_timeout, reset=args.reset_sequence_faults
    )
    bar, progress = progress_bar(f"campaign on {rig.rig}", not args.json)
    try:
        outcome = run_live(rig, sweeps, args.trials, args.out, fixed=fixed, progress=progress)
    finally:
        if bar is not None:
            bar.stop()
    done = len(outcome.table.rows)
    summary = {
        "rig": rig.rig,
        "done": done,
        "total": outcome.total,
        "ran": outcome.ran,
        "interrupted": outcome.interrupted,
        **{k: str(v) for k, v in outcome.paths.items()},
    }
    _out(
        args,
        summary,
        f"{done} of {outcome.total} trials done on {rig.rig} ({outcome.ran} run now)\n"
        + "\n".join(f"{k}: {v}" for k, v in outcome.paths.items()),
    )
    return 130 if outcome.interrupted else 0


def cmd_watch(c: Client, args: argparse.Namespace) -> int:
    from rich.live import Live
    from rich.text import Text

    rig = _rig(c, args)
    latest: list[tuple[float, dict[str, Any]]] = []
    alive = [True]

    def on_state(sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        if args.json:
            print(json.dumps(msg), flush=True)
        latest[:] = [(time.monotonic(), msg)]

    def on_alive(name: str, up: bool) -> None:
        if name == rig:
            alive[0] = up

    subs = [c.subscribe(Keys(rig).state, on_state), c.watch_alive(on_alive)]
    end = time.monotonic() + args.duration if args.duration else None

    def render() -> Text:
        if not latest:
            return Text(f"waiting for {Keys(rig).state} ...")
        at, msg = latest[0]
        age = time.monotonic() - at
        text = Text(_status_text(msg))
        if not alive[0]:
            text.append(f"\nrig {rig!r} is gone (no liveliness token)", style="bold red")
        elif age > 1.0:
            text.append(f"\nno state for {age:.1f} s", style="bold red")
        else:
            text.append(f"\nstate #{msg.get('seq')}  {age * 1e3:.0f} ms ago", style="dim")
        return text

    try:
        if args.json:
            while end is None or time.monotonic() < end:
                time.sleep(0.1)
        else:
            with Live(render(), refresh_per_second=10, transient=False) as live:
                while end is None or time.monotonic() < end:
                    time.sleep(0.1)
                    live.update(render())
    except KeyboardInterrupt:
        pass
    del subs
    return 0


def cmd_record(c: Client, args: argparse.Namespace) -> int:
    import numpy as np

    from gripd.api import telemetry
    from gripd.recording import RecordingWriter

    rig = _rig(c, args)
    keys = Keys(rig)
    info = _check("config", c.call(rig, "config"))
    clock = info["clock"]
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    subs = [
        c.subscribe(keys.telemetry, lambda s: inbox.put(("t", s.payload.to_bytes()))),
        c.subscribe(keys.events, lambda s: inbox.put(("e", s.payload.to_bytes()))),
    ]
    writer = RecordingWriter(
        args.out,
        start_ns=int(clock["start_unix_ns"]),
        period_s=float(clock["period_s"]),
        config=info.get("config"),
    )
    chunks: list[np.ndarray] = []
    events = 0
    # the window starts at the daemon's present tick: telemetry still queued from before
    # (a backlog after a stalled subscriber) and repeated batches are not written
    status = _check("status", c.call(rig, "status"))
    last_tick = int(status.get("tick") or -(1 << 62)) - 1
    end = time.monotonic() + args.duration
    try:
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                kind, data = inbox.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            if kind == "t":
                _, rows = telemetry.decode(data)
                rows = rows[rows["tick"] > last_tick]
                if len(rows):
                    last_tick = int(rows["tick"][-1])
                    writer.add_rows(rows)
                    chunks.append(rows[["tick", "flags"]].copy())
            else:
                ev = json.loads(data)
                writer.add_event_record(ev)
                events += 1
    except KeyboardInterrupt:
        pass
    finally:
        del subs
        writer.close()
    got = (
        np.concatenate(chunks) if chunks else np.zeros(0, dtype=[("tick", "<i8"), ("flags", "<u2")])
    )
    got = got[np.unique(got["tick"], return_index=True)[1]]
    lost, skipped = telemetry.gaps(got)
    summary = {
        "path": str(args.out),
        "ticks": len(got),
        "first_tick": int(got["tick"][0]) if len(got) else None,
        "last_tick": int(got["tick"][-1]) if len(got) else None,
        "lost": lost,
        "skipped_by_the_loop": skipped,
        "events": events,
    }
    _out(
        args,
        summary,
        f"recorded {len(got)} ticks ({summary['first_tick']}..{summary['last_tick']}; "
        f"{lost} lost, {skipped} skipped by the loop's overruns) and {events} events "
        f"-> {args.out}",
    )
    return 0


# ---------------------------------------------------------------------- parser


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


_TYPES: dict[str, Callable[[str], Any]] = {"number": float, "integer": int, "string": str}


def _arg_help(a: Arg) -> str:
    """An argument's help: what it is, its range and default as the verb table says."""
    extra = []
    if a.lo is not None or a.hi is not None:
        extra.append(
            f"{a.lo if a.lo is not None else '...'}..{a.hi if a.hi is not None else '...'}"
        )
    if a.default is not None:
        extra.append(f"default {a.default}")
    return a.help + (f" ({', '.join(extra)})" if extra else "")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="gripctl", description="client of gripd's Zenoh API (docs/api.md)")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"daemon endpoint, repeatable (first that answers; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--rig", metavar="NAME", help="the rig (default: the only one alive)")
    p.add_argument("--user", metavar="U", help="Zenoh user name")
    p.add_argument("--password-file", metavar="F", help="file holding the user's password")
    p.add_argument("--tls-ca", metavar="PEM", help="CA certificate for tls/ endpoints")
    p.add_argument("--tls-cert", metavar="PEM", help="client certificate (mutual TLS)")
    p.add_argument("--tls-key", metavar="PEM", help="client private key (mutual TLS)")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="per request (default 2 s)"
    )
    p.add_argument("--json", action="store_true", help="print replies as JSON")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sub.add_parser("list", help="rigs alive (and their mode)").set_defaults(func=cmd_list)
    for name, func in (("status", cmd_status), ("faults", cmd_faults), ("config", cmd_config)):
        sub.add_parser(name, help=VERB_BY_NAME[name].help).set_defaults(func=func)
    w = sub.add_parser("watch", help="live view of the state")
    w.add_argument("--duration", type=float, metavar="S", help="stop after S s (default: Ctrl-C)")
    w.set_defaults(func=cmd_watch)
    for verb in VERB_TABLE:
        if verb.read or verb.internal:
            continue
        v = sub.add_parser(verb.name, help=verb.help)
        for a in verb.args:
            v.add_argument(
                _flag(a.name),
                dest=a.name,
                type=_TYPES[a.kind],
                # grasp: only the fields given go over the configured ones
                default=argparse.SUPPRESS if verb.name == "grasp" else None,
                required=a.required,
                help=_arg_help(a),
            )
        v.set_defaults(func=cmd_grasp if verb.name == "grasp" else cmd_simple)
    g = sub.choices["grasp"]
    g.add_argument("--wait", action="store_true", help="follow the events until done or fault")
    g.add_argument("--wait-timeout", type=float, metavar="S", help="give up waiting after S s")

    rec = sub.add_parser("record", help="save telemetry and events to MCAP (gripd plot reads it)")
    rec.add_argument("--duration", type=float, required=True, metavar="S")
    rec.add_argument("--out", "-o", type=Path, required=True, metavar="FILE")
    rec.set_defaults(func=cmd_record)

    camp = sub.add_parser(
        "campaign",
        help="sweep the grasp's parameters on the rig, one cycle after another: one table",
    )
    camp.add_argument(
        "--sweep",
        action="append",
        required=True,
        metavar="sequence.KEY=V1,V2,...",
        help="a grasp parameter and its values; repeatable (the grid of all of them)",
    )
    camp.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="sequence.KEY=V",
        help="a grasp parameter for every trial; repeatable",
    )
    camp.add_argument("--trials", type=int, default=1, metavar="N", help="cycles per point")
    camp.add_argument(
        "--out",
        "-o",
        type=Path,
        required=True,
        metavar="DIR",
        help="campaign.csv, campaign.jsonl, campaign.png, trials/<id>/ (a stopped one resumes)",
    )
    camp.add_argument(
        "--trial-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="a cycle that has not ended after S s stops the campaign (default 120)",
    )
    camp.add_argument(
        "--reset-sequence-faults",
        action="store_true",
        help="after a cycle that ended in no_object, lost, grasp_not_settled or "
        "arm_not_arrived, reset and go on (default: stop)",
    )
    camp.set_defaults(func=cmd_campaign)

    c = sub.add_parser("call", help="any verb with a raw JSON payload")
    c.add_argument("verb")
    c.add_argument("payload", nargs="?", help="JSON object (default: none)")
    c.set_defaults(func=cmd_call)
    return p


def _options(args: argparse.Namespace) -> ClientOptions:
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    if (args.user is None) != (args.password_file is None):
        raise UsageError("--user and --password-file go together")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise UsageError("--tls-cert and --tls-key go together")
    password = None
    if args.password_file is not None:
        try:
            password = read_password(args.password_file)
        except SecretFileError as exc:
            raise UsageError(f"--password-file: {exc}") from None
    return ClientOptions(
        connect=tuple(args.connect or [DEFAULT_ENDPOINT]),
        user=args.user,
        password=password,
        tls_ca=args.tls_ca,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        timeout_s=args.timeout,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        opts = _options(args)
        with Client(opts) as client:
            rc: int = args.func(client, args)
            return rc
    except GripdError as exc:
        kind = "refused" if isinstance(exc, ApiRefusedError) else "error"
        print(f"gripctl: {kind}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
