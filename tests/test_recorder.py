"""gripd.recording.Recorder: split files, retention and the free-space guard, on real files.

Each split file must be complete and readable on its own, and the files together must hold
every tick exactly once, with each event in the file of its tick.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import pytest

from gripd.config import RecordingConfig
from gripd.errors import RecordingError
from gripd.recording import Feed, Recorder, read_recording
from gripd.ring import TICK_DTYPE
from tests.daemon_helpers import gripd_run, run_gripd

PERIOD_S = 0.002
START_NS = 1_700_000_000_000_000_000


def _rows(first: int, n: int) -> np.ndarray:
    rows = np.zeros(n, dtype=TICK_DTYPE)
    rows["tick"] = np.arange(first, first + n)
    rows["t_s"] = rows["tick"] * PERIOD_S
    rng = np.random.default_rng(first)
    rows["arm_position_rad"] = rng.standard_normal(n)  # noise: the file grows as it would
    rows["torque_nm"] = rng.standard_normal(n)
    return rows


def _recorder(tmp: Path, free: Any = None, **policy: Any) -> Recorder:
    feed = Feed(foxglove.Context(), start_ns=START_NS, period_s=PERIOD_S)
    kw: dict[str, Any] = {} if free is None else {"free": free}
    return Recorder(
        feed,
        base=tmp / "recording",
        policy=RecordingConfig(**policy),
        rig="sim",
        attachments={"config.json": b'{"rig": {"name": "sim"}}'},
        **kw,
    )


def _feed(rec: Recorder, ticks: int, batch: int = 25, events: dict[int, Any] | None = None) -> None:
    events = events or {}
    for first in range(0, ticks, batch):
        rows = _rows(first, min(batch, ticks - first))
        # the control thread sends a tick's events before its row; the I/O side may see
        # them a pump later or earlier than the rows around them
        for k in list(events):
            if k < first + len(rows):
                kind, name = events.pop(k)
                rec.add_event({"t_s": k * PERIOD_S, "kind": kind, "name": name, "detail": ""})
        rec.add_rows(rows)
    rec.close()


def _parts(tmp: Path) -> list[Path]:
    return sorted(tmp.glob("recording-*.mcap"))


def _every_tick_once(tmp: Path, ticks: int) -> list[Any]:
    parts = _parts(tmp)
    recs = [read_recording(p) for p in parts]
    for p, r in zip(parts, recs, strict=True):
        assert not r.truncated, p  # complete: summary and indexes written
        assert len(r.rows), p
        assert r.metadata["gripd"]["part"] == int(p.stem.rsplit("-", 1)[1])
        assert r.config == {"rig": {"name": "sim"}}
    joined = np.concatenate([r.rows for r in recs])
    assert joined["tick"].tolist() == list(range(ticks))
    whole = read_recording(tmp)  # `gripd plot DIR` reads the folder the same way
    assert whole.rows.tobytes() == joined.tobytes()
    return recs


def test_split_by_control_time(tmp_path: Path) -> None:
    _feed(_recorder(tmp_path, split_s=1.0), 2600, batch=37)
    recs = _every_tick_once(tmp_path, 2600)
    assert [len(r.rows) for r in recs] == [500, 500, 500, 500, 500, 100]


def test_split_by_size(tmp_path: Path) -> None:
    _feed(_recorder(tmp_path, split_mb=1), 60_000)
    recs = _every_tick_once(tmp_path, 60_000)
    assert len(recs) >= 3
    for p in _parts(tmp_path)[:-1]:
        # a file ends at the first batch after it reaches split_mb: over by < one chunk
        assert 1_000_000 <= p.stat().st_size < 1_000_000 + 200_000


def test_one_file_per_grasp_cycle_with_its_events(tmp_path: Path) -> None:
    events = {
        100: ("mode", "active"),
        1000: ("step", "move_to_object"),
        1500: ("step", "approach"),
        3000: ("step", "done"),
        3500: ("step", "move_to_object"),
        4000: ("step", "fault"),
        4001: ("mode", "fault"),
    }
    _feed(_recorder(tmp_path, split_per_cycle=True), 5000, events=dict(events))
    recs = _every_tick_once(tmp_path, 5000)
    spans = [(int(r.rows["tick"][0]), int(r.rows["tick"][-1])) for r in recs]
    assert spans == [(0, 999), (1000, 3000), (3001, 3499), (3500, 4000), (4001, 4999)]
    names = [[e["name"] for e in r.events] for r in recs]
    assert names == [["active"], ["move_to_object", "approach", "done"], [],
                     ["move_to_object", "fault"], ["fault"]]  # fmt: skip


def test_retention_keeps_the_newest_files(tmp_path: Path) -> None:
    old = tmp_path / "recording-old.mcap"  # an earlier run's file, same prefix: counted
    old.write_bytes(b"x" * 1000)
    later = time.time() + 86_400  # modified "tomorrow": the clock has stepped back since
    os.utime(old, (later, later))
    other = tmp_path / "notes.mcap"  # not a recording of ours: left alone
    other.write_bytes(b"x")
    rec = _recorder(tmp_path, split_s=1.0, keep_files=3)
    _feed(rec, 5000)
    left = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert left == ["notes.mcap", "recording-0007.mcap", "recording-0008.mcap",
                    "recording-0009.mcap"]  # fmt: skip
    assert len(rec.files) == 10


def test_retention_orders_this_runs_parts_by_number_not_by_mtime(tmp_path: Path) -> None:
    # CI, stop 17: parts closed within one kernel tick have equal mtimes (the filesystem's
    # timestamps are coarse), the tie went by size, and part 7 was deleted before part 6.
    # Here every closed part is dated the same moment after each batch, later than the part
    # just closed: ordered by mtime, the newest part would go first.
    rec = _recorder(tmp_path, split_s=1.0, keep_files=3)
    moment = time.time() + 86_400
    for first in range(0, 5000, 25):
        rec.add_rows(_rows(first, 25))
        for part in rec.files:
            with contextlib.suppress(FileNotFoundError):  # retention deletes it meanwhile
                os.utime(part, (moment, moment))
    rec.close()
    left = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert left == ["recording-0007.mcap", "recording-0008.mcap", "recording-0009.mcap"]


def test_retention_by_total_size(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, split_mb=1, keep_mb=2.5)
    _feed(rec, 120_000)
    sizes = [p.stat().st_size for p in tmp_path.glob("recording-*.mcap")]
    assert sum(sizes) <= 2_500_000
    assert len(rec.files) > len(sizes)  # some were deleted
    assert _parts(tmp_path)[-1] == rec.files[-1]  # never the newest


def test_low_disk_stops_the_recording_and_keeps_the_file_whole(tmp_path: Path) -> None:
    free = {"bytes": 10**12}
    now = {"s": 0.0}
    feed = Feed(foxglove.Context(), start_ns=START_NS, period_s=PERIOD_S)
    rec = Recorder(
        feed,
        base=tmp_path / "recording",
        policy=RecordingConfig(min_free_mb=500),
        rig="sim",
        attachments={},
        free=lambda _p: free["bytes"],
        clock=lambda: now["s"],
    )
    for first in range(0, 3000, 25):
        if first == 1500:
            free["bytes"] = 100_000_000  # 100 MB < 500 MB
        now["s"] += 0.05
        rec.add_rows(_rows(first, 25))  # never raises, whatever the disk does
    warnings = rec.warnings()
    rec.close()
    assert rec.stopped
    assert [code for code, _ in warnings] == ["recording_stopped_low_disk"]
    assert "100 MB free" in warnings[0][1] and "min_free_mb (500 MB)" in warnings[0][1]
    r = read_recording(tmp_path / "recording.mcap")
    assert not r.truncated
    # the check runs once a second: the file ends within a second of the drop, whole
    assert r.rows["tick"].tolist() == list(range(len(r.rows)))
    assert 1500 <= len(r.rows) <= 1500 + 500 + 25
    assert feed.rows == 3000  # the feed (the live view) went on


def test_no_room_at_the_start_records_nothing(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, free=lambda _p: 0, min_free_mb=1)
    rec.add_rows(_rows(0, 10))
    assert [c for c, _ in rec.warnings()] == ["recording_stopped_low_disk"]
    rec.close()
    assert list(tmp_path.iterdir()) == []


def test_a_new_recording_replaces_the_parts_of_an_old_one(tmp_path: Path) -> None:
    _feed(_recorder(tmp_path, split_s=1.0), 3000)
    assert len(_parts(tmp_path)) == 6
    _feed(_recorder(tmp_path), 100)  # same --out, no split this time
    assert sorted(p.name for p in tmp_path.iterdir()) == ["recording.mcap"]
    assert len(read_recording(tmp_path).rows) == 100


def test_a_folder_of_two_runs_is_refused(tmp_path: Path) -> None:
    for start in (1, 2):
        feed = Feed(foxglove.Context(), start_ns=start, period_s=PERIOD_S)
        rec = Recorder(
            feed, base=tmp_path / f"gripd-{start}", policy=RecordingConfig(), rig="sim",
            attachments={},
        )  # fmt: skip
        rec.add_rows(_rows(0, 10))
        rec.close()
    with pytest.raises(RecordingError, match="files of 2 runs"):
        read_recording(tmp_path)
    assert len(read_recording(tmp_path / "gripd-1.mcap").rows) == 10


def test_file_metadata_and_attachments(tmp_path: Path) -> None:
    _feed(_recorder(tmp_path), 10)
    r = read_recording(tmp_path / "recording.mcap")
    md = r.metadata["gripd"]
    assert md["rig"] == "sim" and md["run_start_unix_ns"] == START_NS
    assert md["period_s"] == PERIOD_S and md["version"]
    assert "part" not in md
    assert json.loads(r.attachments["config.json"]) == {"rig": {"name": "sim"}}


# ---------------------------------------------------------------------- real `gripd run`


def test_split_recording_of_a_real_run_holds_every_tick_once(tmp_path: Path) -> None:
    with gripd_run(tmp_path, "recording.split_s=1", cycle=True, duration_s=3.5) as d:
        rc, err, stats = d.finish(timeout_s=60)
    assert rc == 0, err
    parts = sorted(d.out.glob("recording-*.mcap"))
    assert len(parts) >= 4
    recs = [read_recording(p) for p in parts]
    assert all(not r.truncated and len(r.rows) for r in recs)
    joined = np.concatenate([r.rows for r in recs])
    # every tick the loop ran (and the shutdown tick) exactly once, in order
    assert np.all(np.diff(joined["tick"]) >= 1)
    assert len(joined) == stats["loop"]["ticks"] + 1
    assert stats["loop"]["overruns"] == int(np.sum(np.diff(joined["tick"]) - 1))
    for r in recs[1:-1]:  # one second of control time each, skipped ticks included
        span = int(r.rows["tick"][-1] - r.rows["tick"][0]) + 1
        assert span <= 500
    # gripd plot and gripd export take the folder
    png, csv = tmp_path / "fig8.png", tmp_path / "ticks.csv"
    r = run_gripd("plot", str(d.out), "-o", str(png))
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 10_000
    r = run_gripd("export", str(d.out), "--csv", str(csv))
    assert r.returncode == 0, r.stderr
    assert f"{len(joined)} rows" in r.stdout


def test_a_real_run_without_disk_space_goes_on_unrecorded(tmp_path: Path) -> None:
    with gripd_run(tmp_path, "recording.min_free_mb=1e9", cycle=True, duration_s=1.0) as d:
        out, err = d.proc.communicate(timeout=60)
    stats = json.loads(d.stats.read_text())
    assert d.proc.returncode == 0, err
    assert "recording_stopped_low_disk" in out and "below recording.min_free_mb" in out
    assert not list(d.out.glob("*.mcap"))
    assert stats["loop"]["ticks"] >= 400  # the loop ran its second
    assert stats["mode"] == "shutdown"
