"""Recording parts written by separate OS processes merge into one recording with one id."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from formation.analysis import analyse
from formation.errors import RunError
from formation.reference import simulate
from formation.spec import load_spec
from recording.agent import AgentRecorder
from recording.merge import merge_recordings, verify_recording
from recording.world import WorldRecorder
from tests.recording_support import ROOT, read_recording

SPEC = ROOT / "specs" / "rectangle_2d.toml"
TICKS = 60


def _children(tmp: Path, rid: str, mode: str) -> list[Path]:
    """A world process and one process per agent, all at once; returns their parts."""
    spec = load_spec(SPEC)
    traj = simulate(analyse(spec).model, ticks=TICKS)
    np.savez(tmp / "traj.npz", p=traj.p)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    base = [sys.executable, "-m", "tests.recording_support"]
    args = [[*base, "world", str(SPEC), str(tmp / "traj.npz"), str(tmp / "out"), rid, mode]]
    args += [[*base, "agent", str(SPEC), str(tmp / "traj.npz"), str(tmp / "out"), rid, str(i)] for i in spec.ids]
    procs = [subprocess.Popen(a, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for a in args]
    parts = []
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        parts.append(Path(out.strip().splitlines()[-1]))
    return parts


@pytest.fixture(scope="module")
def merged(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, list[Path]]:
    tmp = tmp_path_factory.mktemp("merge")
    rid = str(uuid.uuid4())
    parts = _children(tmp, rid, "lockstep")
    assert sorted(p.name for p in parts) == ["agent-1.rrd", "agent-2.rrd", "agent-3.rrd", "agent-4.rrd", "world.rrd"]
    for p in parts:
        verify_recording(p)
        assert [r for r in read_recording(p).recording_ids] == [rid]
    out = merge_recordings(parts, tmp / "out" / "recording.rrd")
    return out, rid, parts


def test_parts_from_separate_processes_make_one_recording(merged: tuple[Path, str, list[Path]]) -> None:
    out, rid, parts = merged
    assert out.name == "recording.rrd"
    assert out.is_file()
    rec = read_recording(out)
    assert rec.recording_ids == [rid]
    assert rec.blueprints == 1  # sent by the world process only
    verify_recording(out)
    for i in (1, 2, 3, 4):  # the agents' own entities and the coordinator's frame transforms, together
        assert {f"/world/agents/{i}", f"/world/agents/{i}/view", f"/world/agents/{i}/command",
                f"/metrics/latency_ms/{i}", f"/metrics/stale/{i}", f"/metrics/lost/{i}"} <= rec.entities
    assert not any(p.exists() for p in parts)
    assert not (out.parent / "parts").exists()


def test_merged_content_from_each_process(merged: tuple[Path, str, list[Path]]) -> None:
    out, _, _ = merged
    rec = read_recording(out)
    spec = load_spec(SPEC)
    traj = simulate(analyse(spec).model, ticks=TICKS)
    tick, positions = rec.last("/world/positions", "Points2D:positions")
    assert tick == TICKS
    np.testing.assert_array_equal(np.array(positions, dtype=np.float32), traj.p[-1].astype(np.float32))
    ticks, commands = rec.rows("/world/agents/3/command", "Arrows2D:vectors")
    np.testing.assert_array_equal(ticks, np.arange(TICKS))
    np.testing.assert_allclose(np.array(commands)[:, 0], 0.3, rtol=1e-6)
    held_grey = (160 << 24) | (160 << 16) | (160 << 8) | 255
    colours = rec.at("/world/agents/2/view", "Points2D:colors", 14)
    assert [c == held_grey for c in colours] == [(14 + s) % 7 == 0 for s in range(len(colours))]
    ticks, latency = rec.rows("/metrics/latency_ms/4", "Scalars:scalars")
    np.testing.assert_array_equal(ticks, np.arange(10, TICKS + 1, 10))  # tick 0 had no latency
    np.testing.assert_allclose(np.array(latency)[:, 0], 0.254)
    ticks, lost = rec.rows("/metrics/lost/1", "Scalars:scalars")
    np.testing.assert_array_equal(np.array(lost)[:, 0], ticks // 10)
    _, texts = rec.rows("/log", "TextLog:text")
    flat = [t[0] for t in texts]
    assert flat[0].startswith("run start: spec 'rectangle-2d'")
    assert "agent 4 joined" in flat
    assert "run end: test" in flat
    costs = sorted(t.split(" us per tick")[0].split(": ")[0] for t in flat if " recording cost: " in t or
                   t.startswith("recording cost: "))
    assert costs == ["agent 1 recording cost", "agent 2 recording cost", "agent 3 recording cost",
                     "agent 4 recording cost", "recording cost"]


def test_realtime_adds_a_wall_clock_timeline(tmp_path: Path) -> None:
    rid = str(uuid.uuid4())
    spec = load_spec(SPEC)
    rec = WorldRecorder(spec, analyse(spec), tmp_path, rid, "realtime", batch_ticks=8)
    p = np.array([a.position for a in sorted(spec.agents, key=lambda a: a.id)])
    for k in range(20):
        rec.tick(k, k * 0.01, p + 0.01 * k, np.zeros_like(p), 1.7e9 + 0.01 * k)
    part = rec.close()
    batches = [b for b in read_recording(part).batches["/world/positions"] if "tick" in b.schema.names]
    assert all("wall_time" in b.schema.names for b in batches)
    wall = np.concatenate([b.column("wall_time").cast("int64").to_numpy() for b in batches]) * 1e-9
    np.testing.assert_allclose(np.sort(wall), 1.7e9 + 0.01 * np.arange(20), atol=1e-6)


def test_keep_parts(tmp_path: Path) -> None:
    rid = str(uuid.uuid4())
    spec = load_spec(SPEC)
    w = WorldRecorder(spec, analyse(spec), tmp_path, rid, "lockstep")
    a = AgentRecorder(spec, 1, tmp_path, rid)
    a.sense(0, 0.0, np.ones((3, 2)), (2, 3, 4), np.ones(3, dtype=bool), np.zeros(2))
    parts = [w.close(), a.close()]
    assert w.close() == parts[0]  # idempotent
    out = merge_recordings(parts, tmp_path / "recording.rrd", keep_parts=True)
    assert all(p.is_file() for p in parts)
    assert out.is_file()
    assert read_recording(out).recording_ids == [rid]


def test_merge_errors_keep_the_parts(tmp_path: Path) -> None:
    with pytest.raises(RunError, match=r"^merge .*recording\.rrd: missing part .*nope\.rrd$"):
        merge_recordings([tmp_path / "nope.rrd"], tmp_path / "recording.rrd")
    with pytest.raises(RunError, match=r"^merge .*recording\.rrd: no recording parts to merge$"):
        merge_recordings([], tmp_path / "recording.rrd")
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"this is not an rrd file")
    with pytest.raises(RunError, match=r"^merge .*recording\.rrd: \S"):
        merge_recordings([bad], tmp_path / "recording.rrd")
    assert bad.is_file()
    assert not (tmp_path / "recording.rrd").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.rrd"]  # no temporary left behind
    with pytest.raises(RunError, match=r"^verify .*bad\.rrd: \S"):
        verify_recording(bad)


def test_recorder_input_errors(tmp_path: Path) -> None:
    spec = load_spec(SPEC)
    analysis = analyse(spec)
    with pytest.raises(ValueError, match=r"^mode: expected one of lockstep, realtime, got 'fast'$"):
        WorldRecorder(spec, analysis, tmp_path, "x", "fast")
    w = WorldRecorder(spec, analysis, tmp_path, str(uuid.uuid4()), "lockstep")
    try:
        with pytest.raises(ValueError, match=r"^positions/velocities: expected shape \(4, 2\), got \(4, 3\)"):
            w.tick(0, 0.0, np.zeros((4, 3)), np.zeros((4, 3)))
        levels = "TRACE, DEBUG, INFO, WARN, ERROR, CRITICAL"
        with pytest.raises(ValueError, match=rf"^level: expected one of {levels}, got 'loud'$"):
            w.event("x", "loud")
    finally:
        w.close()
    a = AgentRecorder(spec, 2, tmp_path, str(uuid.uuid4()))
    try:
        with pytest.raises(ValueError, match=r"^neighbour_ids: expected \(1, 3\) \(agent 2\), got \(1, 4\)$"):
            a.sense(0, 0.0, np.zeros((2, 2)), (1, 4), np.ones(2, dtype=bool), np.zeros(2))
    finally:
        a.close()


def test_summary_text_for_the_run_end_line() -> None:
    from recording.world import summary_text

    line = summary_text({"spec": "s", "backend": "zenoh", "ticks": 10, "converged": True, "max_distance_error": 1e-4,
                         "orientation_error_deg": [0.5], "final_target_error": 2e-4, "measured_rate": 0.3462,
                         "predicted_rate_discrete": 0.34616})
    assert line == ("run end: s (zenoh), 10 ticks; converged=True; max |e| = 1.000e-04 m; orientation error "
                    "5.000e-01 deg; |p - p*| = 2.000e-04 m; rate 0.3462 1/s (predicted 0.3462)")
