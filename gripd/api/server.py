"""The Zenoh API of one rig, served from the I/O process of `gripd run` (docs/api.md).

Threads of the I/O process and what each may do:

* the worker's main thread (``IoWorker._pump``) calls :meth:`ApiServer._rows` and
  :meth:`ApiServer._event`: it batches telemetry, rebuilds the state snapshot and
  resolves command futures, whose callbacks send the held replies;
* Zenoh's callback threads run the queryables and the setpoint subscriber: parse,
  check, answer ``status``/``faults``/``config`` from the snapshots, or queue the
  command for the control thread (``IoWorker.submit``) and keep the Query until the
  control thread's reply arrives.  Nothing else, and nothing that blocks;
* ``gripd-api-send`` publishes telemetry and events (reliable, congestion control
  BLOCK) from a bounded queue, so a slow subscriber stalls only this thread; rows it
  cannot queue are counted in each telemetry header's ``dropped``;
* ``gripd-api-state`` publishes ``state`` at ``state_rate_hz`` and times out commands
  the control thread did not answer.

Snapshots are immutable dicts swapped whole, so readers on other threads never see a
half-updated one.  Zenoh does not tell a queryable who sent a query, so roles are
enforced by the session's access control only (gripd.api.zconfig).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import queue
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from gripd.api import telemetry
from gripd.api.protocol import (
    JSON_ENCODING,
    MUTATING_VERBS,
    VERBS,
    Keys,
    check_args,
    encode,
    is_concrete,
    parse_payload,
)
from gripd.api.zconfig import SecretFileError, redact, server_config
from gripd.commands import CommandError, Reply, error, ok
from gripd.config import Config
from gripd.errors import GripdError
from gripd.faults import EVENT_KINDS
from gripd.ring import TICK_DTYPE, Flags

#: telemetry and event messages waiting for the sender (at 25 ticks a batch: ~10 s)
_SEND_QUEUE = 256
_IMPACT = int(Flags.IMPACT)
_HOMED = int(Flags.HOMED)
_JOIN_S = 1.0
#: at most one ``wildcard_refused`` event this often (s); every refusal is counted
_REFUSED_EVENT_S = 1.0


class ApiStartError(GripdError):
    """The API could not start (endpoint in use, unreadable secret file, ...)."""


@dataclass
class ApiCounters:
    """What the API did since start (part of the ``status`` reply)."""

    queries: int = 0
    errors: int = 0
    timeouts: int = 0
    setpoints: int = 0
    setpoints_refused: int = 0
    last_setpoint_error: str | None = None
    telemetry_messages: int = 0
    telemetry_dropped_rows: int = 0
    events: int = 0
    publish_errors: int = 0
    #: mutating queries and setpoint puts on a wildcard key, refused ``bad_key``
    wildcard_refused: int = 0


class _Held:
    """A query waiting for the control thread; answered exactly once (reply, timeout, close)."""

    __slots__ = ("deadline_s", "key", "lock", "query")

    def __init__(self, query: Any, key: str, deadline_s: float) -> None:
        self.query: Any = query
        self.key = key
        self.deadline_s = deadline_s
        self.lock = threading.Lock()

    def send(self, reply: Reply) -> bool:
        with self.lock:
            q, self.query = self.query, None
        if q is None:
            return False
        _send(q, self.key, reply)
        return True


def _send(query: Any, key: str, reply: Reply) -> None:
    """Reply once and finalise the query at once (the querier's get() returns then)."""
    import zenoh

    try:
        query.reply(key, encode(reply), encoding=JSON_ENCODING)
    except zenoh.ZError:
        pass  # the session is closing or the querier went away: nobody to tell
    finally:
        query.drop()


class ApiServer:
    """Serves state, telemetry, events and commands of one rig over Zenoh."""

    #: how long the session's close may take (s).  Zenoh's waits on every client's link,
    #: and three clients that read nothing (stopped, starved) held a daemon's exit
    #: 110-130 ms longer; given up, the process exits and the kernel closes the links.
    #: Six reading clients' links close in 5-10 ms.
    close_s = 0.03

    def __init__(self, worker: Any, config: dict[str, Any]) -> None:
        self.worker = worker
        self.cfg = Config.model_validate(config)
        self.api = self.cfg.api
        self.keys = Keys(self.cfg.rig.name)
        self.period_s = self.cfg.rig.period_s
        self.counters = ApiCounters()
        self._config_reply = ok(
            rig=self.cfg.rig.name,
            config=redact(config),
            clock={"start_unix_ns": worker.spec.start_ns, "period_s": self.period_s},
            telemetry={
                "header": telemetry.HEADER.format,
                "header_size": telemetry.HEADER_SIZE,
                "row_size": telemetry.ROW_SIZE,
                "fields": [list(f) for f in telemetry.ROW_FIELDS],
            },
        )
        self._state: dict[str, Any] = self._build_state()
        self._faults: dict[str, Any] = self._build_faults()
        self._held: dict[int, _Held] = {}
        self._held_lock = threading.Lock()
        self._next_held = 0
        batch = self.api.telemetry_batch_ticks
        self._tbuf = np.zeros(batch, dtype=TICK_DTYPE)
        self._tn = 0
        self._tseq = 0
        self._sendq: queue.Queue[tuple[Any, bytes, int] | None] = queue.Queue(_SEND_QUEUE)
        self._stop = threading.Event()
        self._refused_lock = threading.Lock()
        self._refused_event_s = -math.inf
        self._refused_since = 0
        self._threads: list[threading.Thread] = []
        self.session: Any = None
        self._decls: list[Any] = []
        self._token: Any = None
        self._pub_state: Any = None
        self._pub_telemetry: Any = None
        self._pub_events: Any = None

    # ------------------------------------------------------------------ life cycle

    def start(self) -> None:
        import zenoh

        try:
            conf = zenoh.Config.from_json5(json.dumps(server_config(self.api)))
            self.session = zenoh.open(conf)
        except (zenoh.ZError, SecretFileError) as exc:
            endpoints = ", ".join(self.api.listen + self.api.connect)
            raise ApiStartError(f"cannot open the Zenoh session ({endpoints}): {exc}") from None
        s = self.session
        k = self.keys
        self._pub_state = s.declare_publisher(
            k.state, encoding=JSON_ENCODING, congestion_control=zenoh.CongestionControl.DROP
        )
        block = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        self._pub_telemetry = s.declare_publisher(
            k.telemetry, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM, **block
        )
        self._pub_events = s.declare_publisher(k.events, encoding=JSON_ENCODING, **block)
        for verb in sorted(VERBS):
            self._decls.append(
                s.declare_queryable(k.cmd(verb), functools.partial(self._on_query, verb))
            )
        self._decls.append(s.declare_queryable(k.cmd_any, self._on_other))
        self._decls.append(s.declare_subscriber(k.setpoint, self._on_setpoint))
        self.worker.on_rows.append(self._rows)
        self.worker.on_event.append(self._event)
        for target, name in (
            (self._send_loop, "gripd-api-send"),
            (self._state_loop, "gripd-api-state"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        # last: a client that sees the rig alive finds everything declared
        self._token = s.liveliness().declare_token(k.alive)

    def close(self) -> bool:
        """Undeclare the token (clients see the rig go), answer what is held, close the
        session; False when that close was given up after :attr:`close_s`."""
        if self.session is None:
            return True
        with contextlib.suppress(ValueError):
            self.worker.on_rows.remove(self._rows)
        with contextlib.suppress(ValueError):
            self.worker.on_event.remove(self._event)
        self._flush_telemetry()
        if self._token is not None:
            self._token.undeclare()
        with self._held_lock:
            held, self._held = list(self._held.values()), {}
        for h in held:
            h.send(error("shutting_down", "the daemon is stopping"))
        self._stop.set()
        with contextlib.suppress(queue.Full):
            self._sendq.put(None, timeout=_JOIN_S)
        for t in self._threads:
            t.join(_JOIN_S)
        session, self.session = self.session, None
        closer = threading.Thread(target=session.close, name="gripd-api-close", daemon=True)
        closer.start()
        closer.join(self.close_s)
        return not closer.is_alive()

    # ------------------------------------------------------------------ snapshots (main thread)

    def _build_state(self) -> dict[str, Any]:
        return state_snapshot(self.worker.state, self.keys.rig, self.period_s)

    def _build_faults(self) -> dict[str, Any]:
        return faults_snapshot(self.worker.state)

    def _rows(self, rows: np.ndarray) -> None:
        self._state = self._build_state()
        batch = len(self._tbuf)
        i = 0
        while i < len(rows):
            k = min(batch - self._tn, len(rows) - i)
            self._tbuf[self._tn : self._tn + k] = rows[i : i + k]
            self._tn += k
            i += k
            if self._tn == batch:
                self._flush_telemetry()

    def _flush_telemetry(self) -> None:
        n = self._tn
        if not n:
            return
        self._tn = 0
        c = self.counters
        dropped = self.worker.state.rows_lost + c.telemetry_dropped_rows
        data = telemetry.encode(self._tbuf[:n], self._tseq, dropped)
        try:
            self._sendq.put_nowait((self._pub_telemetry, data, n))
        except queue.Full:
            c.telemetry_dropped_rows += n
            return
        self._tseq += 1

    def _event(self, ev: dict[str, Any]) -> None:
        kind = ev.get("kind")
        if kind in EVENT_KINDS:
            self._faults = self._build_faults()
        self._state = self._build_state()
        msg = {
            "rig": self.keys.rig,
            "seq": ev.get("seq"),
            "t_s": ev.get("t_s"),
            "kind": kind,
            "name": ev.get("name"),
            "detail": ev.get("detail", ""),
        }
        if "data" in ev:
            msg["data"] = ev["data"]
        try:
            self._sendq.put_nowait((self._pub_events, encode(msg), 0))
        except queue.Full:
            self.counters.publish_errors += 1

    # ------------------------------------------------------------------ publishing threads

    def _send_loop(self) -> None:
        import zenoh

        c = self.counters
        while True:
            item = self._sendq.get()
            if item is None:
                return
            pub, data, rows = item
            try:
                pub.put(data)
            except zenoh.ZError:
                c.publish_errors += 1
                continue
            if rows:
                c.telemetry_messages += 1
            else:
                c.events += 1

    def _state_loop(self) -> None:
        import zenoh

        period = 1.0 / self.api.state_rate_hz
        seq = 0
        deadline = time.monotonic()
        while not self._stop.wait(max(0.0, deadline - time.monotonic())):
            now = time.monotonic()
            deadline += period
            if deadline < now:  # late (a stalled VM): skip, do not burst
                deadline = now + period
            msg = {**self._state, "seq": seq, "time_unix_s": time.time()}
            seq += 1
            try:
                self._pub_state.put(encode(msg))
            except zenoh.ZError:
                self.counters.publish_errors += 1
            self._expire(now)

    def _expire(self, now: float) -> None:
        with self._held_lock:
            late = [(i, h) for i, h in self._held.items() if h.deadline_s <= now]
            for i, _ in late:
                del self._held[i]
        for _, h in late:
            if h.send(error("timeout", "the control thread did not answer in time")):
                self.counters.timeouts += 1

    # ------------------------------------------------------------------ requests (Zenoh threads)

    def _on_query(self, verb: str, query: Any) -> None:
        key = self.keys.cmd(verb)
        self.counters.queries += 1
        try:
            self._handle(verb, key, query)
        except CommandError as exc:
            self.counters.errors += 1
            _send(query, key, error(exc.code, exc.message))
        except Exception as exc:
            # a bug of ours must still answer (never silence) and leave the API serving
            traceback.print_exc(file=sys.stderr)
            self.counters.errors += 1
            _send(query, key, error("internal", f"{type(exc).__name__}: {exc}"))

    def _handle(self, verb: str, key: str, query: Any) -> None:
        if verb in MUTATING_VERBS and not is_concrete(asked := str(query.key_expr)):
            self._wildcard_refused(f"query {asked}")
            raise CommandError(
                "bad_key", f"a command goes to one named rig: query {key} without wildcards"
            )
        payload = query.payload
        args = parse_payload(
            payload.to_bytes() if payload is not None else None, self.api.max_payload_bytes
        )
        ring_args = check_args(verb, args, self.cfg.sequence)
        if verb == "status":
            _send(query, key, ok(**self._state, api=dict(vars(self.counters))))
        elif verb == "faults":
            _send(query, key, ok(**self._faults))
        elif verb == "config":
            _send(query, key, self._config_reply)
        else:
            timeout_s = self.api.command_timeout_s
            if verb == "tare":
                timeout_s += int(ring_args.get("ticks", 50)) * self.period_s
            self._hold(query, key, timeout_s, verb, ring_args)

    def _hold(
        self, query: Any, key: str, timeout_s: float, verb: str, args: dict[str, Any]
    ) -> None:
        held = _Held(query, key, time.monotonic() + timeout_s)
        with self._held_lock:
            hid = self._next_held
            self._next_held += 1
            self._held[hid] = held
        fut = self.worker.submit(verb, args)

        def done(f: Any) -> None:
            with self._held_lock:
                self._held.pop(hid, None)
            reply = f.result()
            if not reply.get("ok"):
                self.counters.errors += 1
            held.send(reply)

        fut.add_done_callback(done)

    def _on_other(self, query: Any) -> None:
        """``cmd/**``: answers a concrete key that names no verb; the verbs answer the rest."""
        key = str(query.key_expr)
        verb = key.removeprefix(self.keys.prefix + "/cmd").lstrip("/")
        if not is_concrete(key) or verb in VERBS:
            query.drop()
            return
        self.counters.queries += 1
        self.counters.errors += 1
        _send(
            query,
            key,
            error("unknown_verb", f"unknown command {verb!r} (verbs: {', '.join(sorted(VERBS))})"),
        )

    def _wildcard_refused(self, what: str) -> None:
        """Count a command refused for its wildcard key; an event at most once a second."""
        self.counters.wildcard_refused += 1
        now = time.monotonic()
        with self._refused_lock:
            self._refused_since += 1
            if now - self._refused_event_s < _REFUSED_EVENT_S:
                return
            self._refused_event_s = now
            n, self._refused_since = self._refused_since, 0
        self.worker.post_event(
            "wildcard_refused", f"{what}: a command goes to one named rig ({n} refused)"
        )

    def _on_setpoint(self, sample: Any) -> None:
        c = self.counters
        c.setpoints += 1
        key = str(sample.key_expr)
        if not is_concrete(key):
            self._wildcard_refused(f"setpoint put on {key}")
            self._setpoint_refused(
                "bad_key", f"a setpoint goes to one named rig: put on {self.keys.setpoint}"
            )
            return
        try:
            args = parse_payload(sample.payload.to_bytes(), self.api.max_payload_bytes)
            ring_args = check_args("setpoint", args, self.cfg.sequence)
        except CommandError as exc:
            self._setpoint_refused(exc.code, exc.message)
            return
        fut = self.worker.submit("setpoint", ring_args)

        def done(f: Any) -> None:
            reply = f.result()
            if not reply.get("ok"):
                err = reply.get("error", {})
                self._setpoint_refused(str(err.get("code")), str(err.get("message")))

        fut.add_done_callback(done)

    def _setpoint_refused(self, code: str, message: str) -> None:
        self.counters.setpoints_refused += 1
        self.counters.last_setpoint_error = f"{code}: {message}"


def state_snapshot(st: Any, rig: str, period_s: float) -> dict[str, Any]:
    """The ``state`` message (without seq/time) from the I/O worker's mirror ``st``."""
    r = st.row

    def num(name: str) -> float | None:
        v = r.get(name)
        return float(v) if v is not None and math.isfinite(v) else None

    return {
        "rig": rig,
        "tick": r.get("tick"),
        "t_s": r.get("t_s"),
        "mode": st.mode,
        "step": st.step,
        "outcome": st.outcome,
        "faults": st.faults.active,
        "warnings": st.faults.warnings,
        "arm": {
            "position_rad": num("arm_position_rad"),
            "reference_rad": num("arm_reference_rad"),
            "voltage_v": num("arm_voltage_v"),
            "homed": bool(int(r.get("flags", 0)) & _HOMED),
        },
        "finger": {
            "torque_nm": num("torque_nm"),
            "reference_nm": num("torque_reference_nm"),
            "voltage_v": num("finger_voltage_v"),
            "contact": bool(int(r.get("flags", 0)) & _IMPACT),
        },
        "loop": {
            "period_s": period_s,
            "wake_p99_s": st.wake_p99_s,
            "compute_p99_s": st.compute_p99_s,
            "overruns": st.overruns,
            "rows_lost": st.rows_lost,
            "events_lost": st.events_lost,
        },
    }


def faults_snapshot(st: Any) -> dict[str, Any]:
    """The ``faults`` reply's data from the I/O worker's mirror ``st`` (its replica)."""
    faults: dict[str, Any] = st.faults.as_dict()
    return faults
