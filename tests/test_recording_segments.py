"""A long run's recording in segments (``recording/segments.py``): the recorder's memory stays
bounded, and the segments together are the recording one file would have held.

In-process: :class:`~recording.recorder.RunRecorder` is fed the batches the bus would carry, and
writes real ``.rrd`` files that are read back with Rerun's reader and checked with ``rerun rrd``.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from formation.analysis import Analysis, analyse
from formation.plugins import load_spec
from protocol.codec import FlushRequest
from protocol.telemetry import Telemetry, WorldRows
from recording.recorder import RunRecorder
from recording.segments import SegmentedStream, segment_path, segments_of
from recording.stream import rerun_executable
from tests.recording_support import ROOT, Recording, read_recording, verify

TICKS, BATCH = 1200, 10
#: What is compared between the one file and the segments: (entity, column).
SERIES = [("/world/positions", "Points2D:positions"), ("/world/velocity", "Arrows2D:vectors"),
          *((f"/world/agents/{i}/view", "Points2D:positions") for i in (1, 2, 3, 4)),
          *((f"/world/agents/{i}/command", "Arrows2D:vectors") for i in (1, 2, 3, 4)),
          *((f"/metrics/lost/{i}", "Scalars:scalars") for i in (1, 2, 3, 4))]


@pytest.fixture(scope="module")
def analysis() -> Analysis:
    return analyse(load_spec(ROOT / "specs" / "rectangle_2d.toml"))


def record(analysis: Analysis, out: Path, segment_chunks: int) -> tuple[RunRecorder, FlushRequest]:
    """A lockstep run's batches (random rows, the same for every call), recorded into ``out``."""
    model = analysis.model
    rng = np.random.default_rng(7)
    rec = RunRecorder(analysis, out, "segments-test", segment_chunks=segment_chunks)
    seq = 0
    for start in range(0, TICKS, BATCH):
        ticks = np.arange(start, start + BATCH, dtype=np.int64)
        wall = 1.0e9 + 0.01 * ticks
        rec.world(WorldRows(seq, ticks, rng.normal(size=(BATCH, model.n, model.d)), wall, ()))
        for a in model.ids:
            k = len(model.neighbour_ids(int(a)))
            rec.telemetry(Telemetry(int(a), seq, ticks, rng.normal(size=(BATCH, k, model.d)),
                                    rng.random((BATCH, k)) < 0.8, rng.normal(size=(BATCH, model.d)),
                                    rng.integers(0, 5, BATCH), np.zeros(BATCH, np.int64), np.full(BATCH, np.nan),
                                    wall))
        seq += 1
        if seq % 10 == 0:
            rec.flush()  # (the service flushes every CHUNK_S seconds)
    request = FlushRequest(TICKS - 1, world_batches=seq, telemetry_batches=dict.fromkeys(map(int, model.ids), seq))
    return rec, request


def rows(recordings: list[Recording], entity: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    """Every temporal row of ``entity`` over several files, sorted by tick."""
    ticks: list[int] = []
    values: list[object] = []
    for r in recordings:
        t, v = r.rows(entity, column)
        ticks.extend(t.tolist())
        values.extend(v)
    order = np.argsort(np.array(ticks), kind="stable")
    return np.array(ticks)[order], np.array(values, dtype=np.float64)[order]


def test_segments_together_hold_what_one_file_holds(tmp_path: Path, analysis: Analysis) -> None:
    one, seg = tmp_path / "one", tmp_path / "seg"
    whole, request = record(analysis, one, segment_chunks=10**9)
    assert whole.close(request) == 0
    parts, request = record(analysis, seg, segment_chunks=200)
    assert parts.close(request) == 0
    assert segments_of(one / "recording.rrd") == [one / "recording.rrd"]  # a short run: one file, as before
    files = segments_of(seg / "recording.rrd")
    assert len(files) >= 4, files  # (about 68 chunks a flush here: a segment every three flushes)
    assert [f.name for f in files[:3]] == ["recording.rrd", "recording.001.rrd", "recording.002.rrd"]
    assert sorted(p.name for p in seg.iterdir()) == sorted(f.name for f in files)  # nothing else
    for f in files:
        verify(f)  # each segment a finished file (its footer written when the next began)
    reference = read_recording(one / "recording.rrd")
    segments = [read_recording(f) for f in files]
    assert {rid for s in segments for rid in s.recording_ids} == {"segments-test"}  # one recording
    for entity, column in SERIES:
        ticks, values = rows(segments, entity, column)
        ref_ticks, ref_values = rows([reference], entity, column)
        assert ref_ticks.size > 0, entity
        np.testing.assert_array_equal(ticks, ref_ticks, err_msg=entity)  # no row lost or doubled at a seam
        np.testing.assert_array_equal(values, ref_values, err_msg=entity)
    for s in segments:  # each segment opens on its own too: its static layer, and it says where it starts
        assert s.static("/world/positions", "Points2D:labels") == ["1", "2", "3", "4"]
    texts = [t[0] for s in segments for t in s.rows("/log", "TextLog:text")[1]]
    assert f"recording: segment {len(files) - 1} ({files[-1].name}) starts here" in texts
    assert f"recording: {len(files)} segments, recording.rrd to {files[-1].name}: open them together " \
           "(formation view does)" in texts


def test_rerun_merges_the_segments_into_one_file(tmp_path: Path, analysis: Analysis) -> None:
    """``rerun rrd merge recording*.rrd`` (what the docs tell a user who wants one file)."""
    rec, request = record(analysis, tmp_path, segment_chunks=300)
    rec.close(request)
    files = segments_of(tmp_path / "recording.rrd")
    assert len(files) > 1
    merged = tmp_path.parent / f"{tmp_path.name}-merged.rrd"
    done = subprocess.run([str(rerun_executable()), "rrd", "merge", *map(str, files), "-o", str(merged)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    one = read_recording(merged)
    assert one.recording_ids == ["segments-test"]
    ticks, _ = one.rows("/world/positions", "Points2D:positions")
    np.testing.assert_array_equal(np.unique(ticks), np.arange(TICKS))  # every tick, once each source row


def test_segments_of_an_earlier_run_into_the_same_directory_are_removed(tmp_path: Path, analysis: Analysis) -> None:
    (tmp_path / "recording.003.rrd").write_bytes(b"an earlier run's segment")
    (tmp_path / "recording.notes.rrd").write_bytes(b"not a segment name")
    rec, request = record(analysis, tmp_path, segment_chunks=10**9)
    rec.close(request)
    assert segments_of(tmp_path / "recording.rrd") == [tmp_path / "recording.rrd"]
    assert (tmp_path / "recording.notes.rrd").exists()  # only names of the segment pattern


def test_simulate_into_a_long_runs_directory_leaves_no_foreign_segment(tmp_path: Path) -> None:
    """``formation simulate`` writes its recording in one go: a segment of an earlier run there
    would otherwise be opened with it as one recording."""
    from formation.cli import main

    (tmp_path / "recording.001.rrd").write_bytes(b"an earlier run's segment")
    assert main(["simulate", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", str(tmp_path), "--quiet",
                 "--ticks", "20"]) == 0
    assert segments_of(tmp_path / "recording.rrd") == [tmp_path / "recording.rrd"]


def test_segment_names_and_bad_arguments(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    assert segment_path(path, 0) == path
    assert segment_path(path, 12) == tmp_path / "recording.012.rrd"
    assert segment_path(path, 1234) == tmp_path / "recording.1234.rrd"
    assert segments_of(path) == []  # no recording
    with pytest.raises(ValueError, match="segment number: expected >= 0, got -1"):
        segment_path(path, -1)
    with pytest.raises(ValueError, match="segment_chunks: expected >= 1, got 0"):
        SegmentedStream(object(), path, segment_chunks=0)  # type: ignore[arg-type]
