"""The black box (gripd/blackbox.py, docs/recording.md): on every fault episode the I/O
process writes the seconds before and after it to an MCAP file of its own, and the
fault event names it.

On real `gripd run` processes (sim driver): faults from the sim driver's knobs, SIGUSR1
and an `estop` over the API; the files' ticks are the main recording's, every one of
the window, the fault tick among them; `gripd plot` draws them; a second fault inside
the window joins its episode; with the recording off the black box is still written;
an unwritable folder and a full disk (an 8 KiB tmpfs) give a `blackbox_failed` event
and nothing else.  In process: the episode rules, the exit inside a window, retention,
a write that hits ENOSPC (/dev/full), the replica keeping the file's path.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from gripd.api.protocol import Keys
from gripd.blackbox import FAILED, WRITTEN, BlackBox, file_name
from gripd.faults import FaultRegistry
from gripd.recording import Recording, read_recording
from gripd.ring import TICK_DTYPE, Flags
from tests.api_helpers import gripd_api, run_gripd, wait_until, write_secrets
from tests.daemon_helpers import gripd_run

pytestmark = pytest.mark.timeout(240)

PERIOD_S = 0.002
WAIT_S = 90.0


class Lines:
    """A daemon's stdout, line by line as it prints them (a reader thread)."""

    def __init__(self, stream: IO[str] | None) -> None:
        assert stream is not None
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait(self, text: str, count: int = 1, timeout_s: float = WAIT_S) -> list[str]:
        """The lines holding ``text``, once there are ``count`` of them."""

        def found() -> list[str]:
            return [x for x in self.lines if text in x]

        with self._cond:
            self._cond.wait_for(lambda: len(found()) >= count or self._eof, timeout_s)
            got = found()
        assert len(got) >= count, f"{count} x {text!r} not printed; got {self.lines[-10:]}"
        return got

    def join(self, timeout_s: float = 30.0) -> None:
        """Until the stream ends (the daemon and its I/O process have exited)."""
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), "gripd's stdout still open"


def _tick(ev: dict[str, Any]) -> int:
    return round(float(ev["t_s"]) / PERIOD_S)


def _raised(rec: Recording) -> list[dict[str, Any]]:
    return [e for e in rec.events if e["kind"] == "fault" and e["data"]["what"] == "raised"]


def _gaps_are_skips(rows: np.ndarray) -> None:
    """Ticks in order, and a tick missing only where the loop skipped deadlines (the
    row after the gap says OVERRUN): every tick the loop ran is there."""
    ticks = rows["tick"]
    step = np.diff(ticks)
    assert np.all(step >= 1)
    after_gap = rows["flags"][1:][step > 1]
    assert np.all(after_gap & int(Flags.OVERRUN)), "a tick the loop ran is missing"


def _events_json(events: list[dict[str, Any]]) -> list[str]:
    return sorted(json.dumps(e, sort_keys=True) for e in events)


def _plot(path: Path, png: Path) -> None:
    r = run_gripd("plot", str(path), "-o", str(png))
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------- real processes

#: the sim driver opens the bridge here (control s); its write fails FAULT_S + 0.4 on
FAULT_S = 6.0


def test_each_fault_episode_has_its_file_and_the_recording_is_unaffected(tmp_path: Path) -> None:
    with gripd_run(
        tmp_path,
        "driver.faults.bridge_fault=open",
        f"driver.faults.bridge_fault_after_s={FAULT_S}",
        # a second fault inside the first one's window, then a storm of its repeats
        f"driver.faults.write_fail_after_s={FAULT_S + 0.4}",
    ) as d:
        out = Lines(d.proc.stdout)
        out.wait(WRITTEN)  # the first episode's window has closed
        d.signal(signal.SIGUSR1)  # an e-stop after it: an episode of its own
        out.wait(WRITTEN, 2)
        d.signal(signal.SIGTERM)
        out.join()
        rc, err, stats = d.finish()
    assert rc == 0, err
    main = read_recording(d.out / "recording.mcap")
    # the main recording as without a black box: every tick the loop ran, once
    assert not main.truncated
    assert len(main.rows) == stats["loop"]["ticks"] + 1
    _gaps_are_skips(main.rows)

    raised = _raised(main)
    assert [e["name"] for e in raised] == ["bridge_open", "driver_io", "estop"]
    assert round(raised[0]["t_s"], 6) == FAULT_S
    first, joined, own = (Path(e["data"]["blackbox"]) for e in raised)
    assert joined == first  # 0.4 s after the first fault: inside its 1 s after-window
    assert own != first
    assert sorted((d.out / "blackbox").glob("*.mcap")) == sorted([first, own])
    written = [e for e in main.events if e["name"] == WRITTEN]
    assert [e["detail"].split(" ")[0] for e in written] == [str(first), str(own)]
    assert all(isinstance(e["seq"], int) for e in written)  # numbered like every event
    repeats = [e for e in main.events if e["name"] == "driver_io" and e["data"]["what"] != "raised"]
    assert len(repeats) >= 3  # the storm: repeats, no episode of their own

    for ev, codes in ((raised[0], ["bridge_open", "driver_io"]), (raised[2], ["estop"])):
        path = Path(ev["data"]["blackbox"])
        assert path.name.startswith("blackbox-") and path.name.endswith(f"-{ev['name']}.mcap")
        box = read_recording(path)
        fault = _tick(ev)
        md = box.metadata["blackbox"]
        assert (md["fault_tick"], md["complete"]) == (fault, True)
        assert [f["code"] for f in md["faults"]] == codes
        lo, hi = fault - round(5.0 / PERIOD_S), fault + round(1.0 / PERIOD_S)
        assert main.rows["tick"][0] <= lo and main.rows["tick"][-1] >= hi  # the run had them
        window = main.rows[(main.rows["tick"] >= lo) & (main.rows["tick"] <= hi)]
        # contiguous: every tick of the window the loop ran, as the recording has it
        assert box.rows.tobytes() == window.tobytes()
        assert fault in box.rows["tick"]
        assert (md["first_tick"], md["last_tick"], md["ticks"]) == (
            int(window["tick"][0]),
            int(window["tick"][-1]),
            len(window),
        )
        assert _events_json(box.events) == _events_json(
            [e for e in main.events if lo <= _tick(e) <= hi]
        )
        assert box.config == main.config and "gains.json" in box.attachments
    _plot(first, tmp_path / "blackbox.png")
    print(f"black boxes: {first.name} ({len(read_recording(first).rows)} rows), {own.name}")


RIG = "blackbox"


def test_an_estop_over_the_api_names_its_file_with_the_recording_off(tmp_path: Path) -> None:
    secrets = write_secrets(tmp_path / "secrets")
    before_s, after_s = 2.0, 0.5
    with gripd_api(
        tmp_path,
        RIG,
        secrets,
        "recording.enabled=false",
        f"recording.blackbox_s={before_s}",
        f"recording.blackbox_after_s={after_s}",
    ) as d:
        c = d.client()
        keys = Keys(RIG)
        events: list[dict[str, Any]] = []
        states: list[dict[str, Any]] = []
        subs = [
            c.subscribe(keys.events, lambda s: events.append(json.loads(s.payload.to_bytes()))),
            c.subscribe(keys.state, lambda s: states.append(json.loads(s.payload.to_bytes()))),
        ]
        try:
            assert c.call(RIG, "status")["ok"]
            # the run has the seconds before the e-stop
            wait_until(
                lambda: states and (states[-1]["tick"] or 0) * PERIOD_S > before_s + 1, "ticks"
            )
            assert c.call(RIG, "estop", {"reason": "black box test"})["ok"]
            done = wait_until(lambda: [e for e in events if e["name"] == WRITTEN], WRITTEN)[0]
            assert c.call(RIG, "estop", {"reason": "again"})["ok"]  # a repeat
            wait_until(
                lambda: any(
                    e["kind"] == "fault" and e["data"]["what"] == "repeated" for e in events
                ),
                "the repeat",
            )
            faults = c.call(RIG, "faults")
            printed = d.gripctl("faults")
            assert c.call(RIG, "reset")["ok"]
            cleared = c.call(RIG, "faults")
        finally:
            del subs
            c.close()
        rc, err, _stats = d.stop()
    assert rc == 0, err
    assert not list(d.out.glob("*.mcap"))  # no recording: the black box alone
    raised = [e for e in events if e["kind"] == "fault" and e["data"]["what"] == "raised"]
    assert [e["name"] for e in raised] == ["estop"]
    path = raised[0]["data"]["blackbox"]
    assert done["detail"].split(" ")[0] == path and isinstance(done["seq"], int)
    # the faults replica's record names it, through the repeat and the clearing
    for reply in (faults, cleared):
        (estop,) = (f for f in reply["faults"] if f["code"] == "estop")
        assert estop["blackbox"] == path
    assert not estop["active"]
    assert printed.returncode == 0, printed.stderr
    assert f"black box: {path}" in printed.stdout

    box = read_recording(path)
    fault = _tick(raised[0])
    lo, hi = fault - round(before_s / PERIOD_S), fault + round(after_s / PERIOD_S)
    ticks = box.rows["tick"]
    _gaps_are_skips(box.rows)
    assert fault in ticks
    # the window: from its first tick (or the first the loop ran after it) to its last
    assert ticks[0] == lo or (ticks[0] > lo and box.rows["flags"][0] & int(Flags.OVERRUN))
    assert lo <= ticks[0] and ticks[-1] <= hi and box.metadata["blackbox"]["complete"]
    assert [e["name"] for e in box.events if e["kind"] == "fault"] == ["estop"]
    _plot(Path(path), tmp_path / "estop.png")


def test_an_unwritable_folder_is_a_warning_event_and_the_loop_goes_on(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    with gripd_run(
        tmp_path,
        f"recording.blackbox_dir={blocker}/blackbox",
        "driver.faults.bridge_fault=open",
        "driver.faults.bridge_fault_after_s=1.0",
    ) as d:
        out = Lines(d.proc.stdout)
        out.wait(FAILED, 2)  # at start, and the fault's
        d.signal(signal.SIGTERM)
        out.join()
        rc, err, stats = d.finish()
    assert rc == 0, err
    assert "Traceback" not in err
    main = read_recording(d.out / "recording.mcap")
    assert len(main.rows) == stats["loop"]["ticks"] + 1  # nothing lost, no stall
    assert stats["mode"] == "shutdown" and [e["name"] for e in _raised(main)] == ["bridge_open"]
    # a warning in the one registry: raised at start, counted again at the fault
    told = [e for e in main.events if e["kind"] == "warning" and e["name"] == FAILED]
    assert [e["data"]["what"] for e in told] == ["raised", "repeated"]
    assert "Not a directory: black boxes cannot be written to" in told[0]["detail"]
    assert told[1]["detail"].startswith("Not a directory: black box of fault bridge_open")
    (rec,) = (f for f in stats["faults"]["warning_records"] if f["code"] == FAILED)
    assert (rec["level"], rec["active"], rec["count"]) == ("warning", True, 2)


def _unshare_works() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True, check=False)
    return probe.returncode == 0


@pytest.mark.skipif(not _unshare_works(), reason="needs unshare -rm for a private tmpfs")
def test_a_full_disk_is_a_warning_event_and_no_partial_file(tmp_path: Path) -> None:
    small = tmp_path / "small"  # an 8 KiB tmpfs, in the daemon's own mount namespace
    small.mkdir()
    mount = 'mount -t tmpfs -o size=8k gripd-blackbox "$0" && exec "$@"'
    with gripd_run(
        tmp_path,
        f"recording.blackbox_dir={small}",
        "driver.faults.bridge_fault=open",
        "driver.faults.bridge_fault_after_s=1.0",
        prefix=["unshare", "-rm", "sh", "-c", mount, str(small)],
    ) as d:
        out = Lines(d.proc.stdout)
        (line,) = out.wait(FAILED)
        d.signal(signal.SIGTERM)
        out.join()
        rc, err, stats = d.finish()
    assert rc == 0, err
    detail = line.split(": ", 2)[2]
    assert detail.startswith("No space left on device: black box of fault bridge_open"), line
    main = read_recording(d.out / "recording.mcap")
    assert len(main.rows) == stats["loop"]["ticks"] + 1
    told = [e for e in main.events if e["kind"] == "warning" and e["name"] == FAILED]
    assert [(e["data"]["what"], e["detail"]) for e in told] == [("raised", detail[:200])]
    assert not any(e["name"] == WRITTEN for e in main.events)
    assert FAILED in stats["faults"]["warnings"]


# ---------------------------------------------------------------------- in process

START_NS = 1_700_000_000_000_000_000


def _rows(ticks: list[int] | np.ndarray) -> np.ndarray:
    rows = np.zeros(len(ticks), dtype=TICK_DTYPE)
    rows["tick"] = ticks
    rows["t_s"] = rows["tick"] * PERIOD_S
    return rows


def _fault(tick: int, code: str, what: str = "raised") -> dict[str, Any]:
    data = {"code": code, "level": "fault", "message": code, "what": what, "count": 1}
    data |= {"first_s": tick * PERIOD_S, "last_s": tick * PERIOD_S, "active": True}
    return {"seq": tick, "t_s": tick * PERIOD_S, "kind": "fault", "name": code, "data": data}


class Pump:
    """Rows and events in the order the I/O worker's pump hands them over: a batch of
    rows, then the events sent up to its last row (a tick's events come before its row)."""

    def __init__(self, box: BlackBox, batch: int = 7) -> None:
        self.box, self.batch = box, batch

    def run(self, ticks: np.ndarray, events: list[dict[str, Any]]) -> None:
        pending = sorted(events, key=_tick)
        for i in range(0, len(ticks), self.batch):
            rows = _rows(ticks[i : i + self.batch])
            self.box.add_rows(rows)
            while pending and _tick(pending[0]) <= int(rows["tick"][-1]):
                self.box.on_event(pending.pop(0))
            self.box.poll()


def _box(folder: Path, **kw: Any) -> BlackBox:
    return BlackBox(folder, before_s=0.1, after_s=0.04, period_s=PERIOD_S, start_ns=START_NS, **kw)


def _drain(box: BlackBox) -> list[Any]:
    assert box.close(30.0)
    return box.outcomes()


def test_one_file_per_episode_a_fault_inside_the_window_joins_it(tmp_path: Path) -> None:
    box = _box(tmp_path)
    ticks = np.array([k for k in range(600) if k not in (205, 206)])  # two skipped
    a, joins, repeat, b = (
        _fault(200, "estop"),
        _fault(210, "torque_limit"),
        _fault(215, "estop", "repeated"),
        _fault(300, "driver_io"),  # 100 ticks after a: past its 20-tick after-window
    )
    Pump(box).run(ticks, [a, joins, repeat, b, {"t_s": 0.5, "kind": "mode", "name": "fault"}])
    outcomes = _drain(box)
    assert [o.name for o in outcomes] == [WRITTEN, WRITTEN]
    first = tmp_path.absolute() / file_name("estop", START_NS + 200 * 2_000_000)
    assert first.name == "blackbox-20231114T221320.400Z-estop.mcap"
    assert a["data"]["blackbox"] == joins["data"]["blackbox"] == str(first)
    assert "blackbox" not in repeat["data"]
    assert b["data"]["blackbox"] != str(first)
    one, two = (read_recording(o.path) for o in outcomes)
    assert one.rows["tick"].tolist() == [k for k in range(150, 221) if k not in (205, 206)]
    assert two.rows["tick"].tolist() == list(range(250, 321))
    assert [f["code"] for f in one.metadata["blackbox"]["faults"]] == ["estop", "torque_limit"]
    assert [e["name"] for e in one.events] == ["estop", "torque_limit", "estop"]
    assert [e["name"] for e in two.events] == ["fault", "driver_io"]


def test_a_batch_longer_than_the_ring_after_its_fault_event(tmp_path: Path) -> None:
    """The I/O worker's first batch holds every tick since the loop started (seconds on
    a slow start): it drains the events first, and the window is cut from the batch."""
    box = _box(tmp_path)
    box.on_event(_fault(3000, "estop"))
    box.add_rows(_rows(np.arange(0, 6000)))
    box.poll()
    (o,) = _drain(box)
    assert read_recording(o.path).rows["tick"].tolist() == list(range(2950, 3021))


def test_the_exit_inside_a_window_writes_what_arrived(tmp_path: Path) -> None:
    box = _box(tmp_path)
    Pump(box).run(np.arange(0, 110), [_fault(100, "estop")])  # 10 of its 20 ticks after
    (o,) = _drain(box)
    rec = read_recording(o.path)
    assert rec.rows["tick"].tolist() == list(range(50, 110))
    assert rec.metadata["blackbox"]["complete"] is False


def test_a_full_disk_leaves_no_file_and_the_next_fault_is_written(tmp_path: Path) -> None:
    box = _box(tmp_path)
    name = file_name("estop", START_NS + 100 * 2_000_000)
    (tmp_path / f".{name}.part").symlink_to("/dev/full")  # its writes fail with ENOSPC
    Pump(box).run(np.arange(0, 400), [_fault(100, "estop"), _fault(300, "estop")])
    failed, written = _drain(box)
    assert failed.name == FAILED and failed.detail.startswith("No space left on device"), failed
    assert "fault estop at tick 100" in failed.detail
    assert written.name == WRITTEN
    assert sorted(p.name for p in tmp_path.iterdir()) == [written.path.name]


def test_the_oldest_black_boxes_beyond_keep_files_are_deleted(tmp_path: Path) -> None:
    faults = [_fault(k, "estop") for k in (100, 200, 300, 400)]
    for f in faults:  # one at a time: the files get their times in this order
        box = _box(tmp_path, keep_files=2)
        Pump(box).run(np.arange(_tick(f) - 60, _tick(f) + 30), [f])
        assert box.close(30.0)
    kept = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert kept == sorted(Path(f["data"]["blackbox"]).name for f in faults[2:])


def test_retention_goes_by_the_time_in_the_names_not_the_mtimes(tmp_path: Path) -> None:
    """Three earlier black boxes whose mtimes run against their names' times (a copied
    folder, a clock stepped back): the oldest by name go, and the file just written, the
    oldest by mtime, stays; a file not named like a black box is left alone."""
    earlier = [file_name("estop", START_NS - s * 1_000_000_000) for s in (30, 20, 10)]
    now_s = os.stat(tmp_path).st_mtime
    for i, name in enumerate(earlier):  # the oldest name the newest mtime
        (tmp_path / name).write_bytes(b"")
        os.utime(tmp_path / name, (now_s + 3600 - i, now_s + 3600 - i))
    (tmp_path / "blackbox-notes.mcap").write_bytes(b"")
    box = _box(tmp_path, keep_files=2)
    f = _fault(100, "estop")
    Pump(box).run(np.arange(0, 200), [f])
    assert box.close(30.0)
    kept = sorted(p.name for p in tmp_path.glob("*.mcap"))
    new = Path(f["data"]["blackbox"]).name
    assert kept == sorted([earlier[-1], new, "blackbox-notes.mcap"]), kept


def test_the_replica_keeps_the_file_through_repeats_and_the_clearing() -> None:
    reg = FaultRegistry()
    raised = _fault(10, "estop")
    raised["data"]["blackbox"] = "/x/blackbox-1-estop.mcap"
    reg.apply(raised)
    reg.apply(_fault(20, "estop", "repeated"))
    cleared = _fault(30, "estop", "cleared")
    cleared["data"]["active"] = False
    cleared["kind"] = "fault_cleared"
    reg.apply(cleared)
    (rec,) = reg.as_dict()["faults"]
    assert (rec["blackbox"], rec["active"]) == ("/x/blackbox-1-estop.mcap", False)
    reg.apply(_fault(40, "estop"))  # raised again, without a black box: no stale file
    assert reg.as_dict()["faults"][0]["blackbox"] is None
