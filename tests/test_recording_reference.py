"""The recording of ``formation simulate``: read back with the SDK's reader and checked against theory,
the spec file and the run's own outputs (summary.json, trajectory.npz)."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formation.cli import main
from tests.conftest import spec_dict
from tests.recording_support import Recording, read_recording, verify
from tests.tomlwriter import dumps


class Run:
    """A simulate run: its spec dict, outputs and recording."""

    def __init__(self, out: Path, doc: dict[str, Any]) -> None:
        self.out = out
        self.doc = doc
        self.summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
        with np.load(out / "trajectory.npz") as data:
            self.t, self.p = data["t"], data["p"]
        self.rec: Recording = read_recording(out / "recording.rrd")


def _simulate(tmp: Path, name: str, base: str, ticks: int, *extra: str, **sections: dict[str, Any]) -> Run:
    doc = spec_dict(base)
    doc.update(sections)
    spec = tmp / f"{name}.toml"
    spec.write_text(dumps(doc))
    out = tmp / name
    assert main(["simulate", str(spec), "--out", str(out), "--quiet", "--ticks", str(ticks), *extra]) == 0
    return Run(out, doc)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    tmp = tmp_path_factory.mktemp("reference")
    return {
        "rectangle": _simulate(tmp, "rectangle", "rectangle_2d", 300),
        "tetrahedron": _simulate(tmp, "tetrahedron", "tetrahedron_3d", 200),
        "shape_only": _simulate(tmp, "shape_only", "rectangle_2d_shape_only", 150),
        "strided": _simulate(tmp, "strided", "rectangle_2d", 300, "--stride", "40"),
        "lossy": _simulate(tmp, "lossy", "rectangle_2d", 200, delay={"steps": 2}, loss={"probability": 0.3}),
        "noisy": _simulate(tmp, "noisy", "rectangle_2d", 200, noise={"position_sigma": 0.05}),
    }


def _names(doc: dict[str, Any], key: str) -> list[str]:
    return [f"{a}-{b}" for a, b in (e["agents"] for e in doc.get(key, []))]


def _ids(doc: dict[str, Any]) -> list[int]:
    return sorted(a["id"] for a in doc["agents"])


def _rows_xyz(values: list[Any]) -> np.ndarray:
    return np.array(values, dtype=np.float64)


@pytest.mark.parametrize("name", ["rectangle", "tetrahedron", "shape_only"])
def test_every_agent_and_every_edge_has_its_entities(runs: dict[str, Run], name: str) -> None:
    run = runs[name]
    ents = run.rec.entities
    for i in _ids(run.doc):
        for path in (f"/world/agents/{i}", f"/world/agents/{i}/view", f"/world/agents/{i}/command",
                     f"/metrics/lost/{i}", f"/metrics/stale/{i}"):
            assert path in ents, path
    for e in _names(run.doc, "edges"):
        assert f"/world/edges/{e}" in ents
        assert f"/metrics/distance_error/{e}" in ents
    orient = _names(run.doc, "orientation")
    assert len(orient) == len(run.doc.get("orientation", []))
    for e in orient:
        assert f"/world/orientation/{e}" in ents
        assert f"/metrics/orientation_error_deg/{e}" in ents
    if not orient:
        assert not any(x.startswith("/world/orientation/") for x in ents)
    for path in ("/world/positions", "/world/trail", "/world/velocity", "/world/centroid", "/world/target",
                 "/metrics/potential", "/metrics/target_error", "/log"):
        assert path in ents, path


@pytest.mark.parametrize("name", ["rectangle", "tetrahedron", "shape_only", "strided", "lossy"])
def test_last_logged_positions_are_the_final_positions(runs: dict[str, Run], name: str) -> None:
    run = runs[name]
    d = run.doc["dimension"]
    final = np.array(run.summary["final_positions"])
    tick, positions = run.rec.last("/world/positions", f"Points{d}D:positions")
    assert tick == run.summary["ticks"]
    # Rerun stores positions as float32: exactly the float32 rounding of the final state
    np.testing.assert_array_equal(np.array(positions, dtype=np.float32), final.astype(np.float32))
    for row, i in enumerate(_ids(run.doc)):
        tick, translation = run.rec.last(f"/world/agents/{i}", "Transform3D:translation")
        assert tick == run.summary["ticks"]
        expected = np.zeros(3, dtype=np.float32)
        expected[:d] = final[row]
        np.testing.assert_array_equal(np.array(translation[0], dtype=np.float32), expected)


@pytest.mark.parametrize("name", ["rectangle", "tetrahedron", "strided"])
def test_one_recording_with_blueprint_that_verifies(runs: dict[str, Run], name: str) -> None:
    rec = runs[name].rec
    assert len(rec.recording_ids) == 1
    assert rec.application_ids == ["formation"]
    assert rec.blueprints == 1
    verify(rec.path)


def test_timelines_tick_and_sim_time(runs: dict[str, Run]) -> None:
    run = runs["rectangle"]
    rb = next(b for b in run.rec.batches["/world/positions"] if "tick" in b.schema.names)
    ticks = rb.column("tick").to_numpy()
    sim_ns = rb.column("sim_time").cast("int64").to_numpy()
    np.testing.assert_allclose(sim_ns * 1e-9, ticks * run.doc["run"]["dt"], atol=1e-9)
    assert "wall_time" not in rb.schema.names  # lockstep semantics: no wall clock


def _frame_to_world(rec: Recording, agent: int, tick: int, local: np.ndarray) -> np.ndarray:
    """What the viewer draws: ``local`` (k, d) points of /world/agents/<agent> placed in the world."""
    d = local.shape[1]
    (q,) = rec.at(f"/world/agents/{agent}", "Transform3D:quaternion", tick)
    (t,) = rec.at(f"/world/agents/{agent}", "Transform3D:translation", tick)
    pts = np.zeros((local.shape[0], 3))
    pts[:, :d] = local
    world: np.ndarray = Rotation.from_quat(np.array(q)).apply(pts) + np.array(t)
    return world[:, :d]


def _neighbours(doc: dict[str, Any], i: int) -> list[int]:
    return sorted({b for a, b in (e["agents"] for e in doc["edges"]) if a == i}
                  | {a for a, b in (e["agents"] for e in doc["edges"]) if b == i})


@pytest.mark.parametrize("name", ["rectangle", "tetrahedron"])
def test_each_agent_view_is_the_world_seen_from_its_own_frame(runs: dict[str, Run], name: str) -> None:
    """No noise, no delay: placing z_ij with the agent's frame transform lands on p_j exactly."""
    run = runs[name]
    d = run.doc["dimension"]
    ids = _ids(run.doc)
    for tick in (0, 1, 57, run.summary["ticks"] - 1):
        for row, i in enumerate(ids):
            z = np.array(run.rec.at(f"/world/agents/{i}/view", f"Points{d}D:positions", tick))
            nbrs = _neighbours(run.doc, i)
            assert z.shape == (len(nbrs), d)
            truth = run.p[tick][[ids.index(j) for j in nbrs]]
            np.testing.assert_allclose(_frame_to_world(run.rec, i, tick, z), truth, atol=2e-5)
            # the frame's origin is the agent's true position
            np.testing.assert_allclose(_frame_to_world(run.rec, i, tick, np.zeros((1, d)))[0], run.p[tick][row],
                                       atol=2e-5)


def test_velocity_arrows_are_the_applied_velocities(runs: dict[str, Run]) -> None:
    run = runs["rectangle"]
    dt = run.doc["run"]["dt"]
    for tick in (0, 5, 150, 298):
        v = np.array(run.rec.at("/world/velocity", "Arrows2D:vectors", tick))
        np.testing.assert_allclose(v, (run.p[tick + 1] - run.p[tick]) / dt, rtol=1e-5, atol=1e-4)
        origins = np.array(run.rec.at("/world/velocity", "Arrows2D:origins", tick))
        np.testing.assert_allclose(origins, run.p[tick], atol=2e-5)


def test_lost_readings_are_held_and_delayed_ones_lag(runs: dict[str, Run]) -> None:
    """delay 2, loss 0.3: a fresh reading is p_j(k-2); a held one is where the last reading said."""
    run = runs["lossy"]
    ids = _ids(run.doc)
    held_grey = (160 << 24) | (160 << 16) | (160 << 8) | 255
    seen_held = seen_fresh = 0
    for i in ids:
        nbrs = _neighbours(run.doc, i)
        previous = None
        for tick in range(0, 120):
            z = np.array(run.rec.at(f"/world/agents/{i}/view", "Points2D:positions", tick))
            colours = run.rec.at(f"/world/agents/{i}/view", "Points2D:colors", tick)
            believed = _frame_to_world(run.rec, i, tick, z)
            for s, j in enumerate(nbrs):
                if colours[s] == held_grey:
                    seen_held += 1
                    assert tick > 0
                    assert previous is not None
                    np.testing.assert_allclose(believed[s], previous[s], atol=5e-5)
                else:
                    seen_fresh += 1
                    np.testing.assert_allclose(believed[s], run.p[max(tick - 2, 0)][ids.index(j)], atol=5e-5)
            previous = believed
    n_readings = sum(len(_neighbours(run.doc, i)) for i in ids) * 120
    assert seen_held + seen_fresh == n_readings
    assert 0.2 < seen_held / n_readings < 0.4  # loss probability 0.3 (readings at tick 0 always arrive)
    for i in ids:  # the cumulative counter agrees with the simulator's own count in summary.json
        _, lost = run.rec.last(f"/metrics/lost/{i}", "Scalars:scalars")
        assert lost[0] == run.summary["lost_readings"][str(i)]


def test_noise_shows_in_the_agents_views(runs: dict[str, Run]) -> None:
    run = runs["noisy"]
    sigma = run.doc["noise"]["position_sigma"]
    ids = _ids(run.doc)
    residuals = []
    for i in ids:
        nbrs = _neighbours(run.doc, i)
        for tick in range(0, 200, 2):
            z = np.array(run.rec.at(f"/world/agents/{i}/view", "Points2D:positions", tick))
            truth = run.p[tick][[ids.index(j) for j in nbrs]]
            residuals.append(_frame_to_world(run.rec, i, tick, z) - truth)
    r = np.concatenate(residuals).reshape(-1)
    assert r.size == 2 * 100 * 10
    assert abs(float(np.mean(r))) < 4 * sigma / math.sqrt(r.size)
    assert 0.9 * sigma < float(np.std(r)) < 1.1 * sigma


def test_ghost_is_the_target_around_the_current_centroid(runs: dict[str, Run]) -> None:
    """The paper's rectangle: p2 - p1 = (0, 3), p4 - p1 = (4, 0), p3 - p1 = (4, 3), centre at the centroid."""
    run = runs["rectangle"]
    offsets = np.array([[-2.0, -1.5], [-2.0, 1.5], [2.0, 1.5], [2.0, -1.5]])
    for tick in (0, 50, 300):
        ghost = np.array(run.rec.at("/world/target", "Points2D:positions", tick))
        centroid = np.array(run.rec.at("/world/centroid", "Points2D:positions", tick))[0]
        np.testing.assert_allclose(centroid, run.p[tick].mean(axis=0), atol=2e-5)
        np.testing.assert_allclose(ghost, centroid + offsets, atol=1e-4)


def test_error_series_follow_the_definitions(runs: dict[str, Run]) -> None:
    run = runs["rectangle"]
    ids = _ids(run.doc)
    tick = 123
    p = run.p[tick]
    for e in run.doc["edges"]:
        a, b = (ids.index(x) for x in e["agents"])
        value = run.rec.at(f"/metrics/distance_error/{e['agents'][0]}-{e['agents'][1]}", "Scalars:scalars", tick)
        assert value[0] == pytest.approx(np.linalg.norm(p[b] - p[a]) - e["distance"], abs=1e-12)
    z = p[1] - p[0]  # edge (1, 2), desired (0, 3): the paper's phi_12 = atan2 angle from the y axis
    expected = math.degrees(math.atan2(0.0 * z[1] - 3.0 * z[0], 3.0 * z[1]))
    value = run.rec.at("/metrics/orientation_error_deg/1-2", "Scalars:scalars", tick)
    assert value[0] == pytest.approx(expected, abs=1e-9)
    terr = run.rec.at("/metrics/target_error", "Scalars:scalars", tick)[0]
    offsets = np.array([[-2.0, -1.5], [-2.0, 1.5], [2.0, 1.5], [2.0, -1.5]])
    assert terr == pytest.approx(np.linalg.norm(p - (p.mean(axis=0) + offsets)), rel=1e-9)
    log10 = run.rec.at("/metrics/log10/target_error", "Scalars:scalars", tick)[0]
    assert log10 == pytest.approx(math.log10(terr), rel=1e-12)


def test_trail_segments_join_into_the_whole_path(runs: dict[str, Run]) -> None:
    run = runs["rectangle"]
    ticks, segments = run.rec.rows("/world/trail", "LineStrips2D:strips")
    assert ticks[-1] == run.summary["ticks"]
    for row in range(len(_ids(run.doc))):
        path = [np.array(segments[0][row])]
        path += [np.array(s[row])[1:] for s in segments[1:]]  # each segment starts where the last ended
        np.testing.assert_allclose(np.concatenate(path), run.p[:, row], atol=2e-5)


def test_text_log_has_run_start_and_end(runs: dict[str, Run]) -> None:
    rec = runs["rectangle"].rec
    ticks, rows = rec.rows("/log", "TextLog:text")
    texts = [r[0] for r in rows]
    assert texts[0].startswith("run start: spec 'rectangle-2d'")
    assert ticks[-1] == 300
    assert texts[-1].startswith("run end: 300 ticks")


def test_stride_keeps_the_samples_and_says_so(runs: dict[str, Run]) -> None:
    run = runs["strided"]
    ticks, _ = run.rec.rows("/world/positions", "Points2D:positions")
    np.testing.assert_array_equal(ticks, np.rint(run.t / run.doc["run"]["dt"]).astype(int))
    assert list(ticks[:3]) == [0, 40, 80]
    assert ticks[-1] == 300
    _, rows = run.rec.rows("/log", "TextLog:text")
    assert any(r[0].startswith("stride > 1:") for r in rows)
    assert "/world/agents/1/view" not in run.rec.entities


def test_no_record_writes_no_recording(tmp_path: Path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(dumps(spec_dict("rectangle_2d")))
    assert main(["simulate", str(spec), "--out", str(tmp_path / "o"), "--quiet", "--ticks", "20", "--no-record"]) == 0
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["spec.toml", "summary.json", "trajectory.npz"]


def test_spec_file_parses_as_documented() -> None:
    """The expectations above use the spec files' own numbers (guards against a silent spec change)."""
    doc = tomllib.loads((Path(__file__).resolve().parent.parent / "specs" / "rectangle_2d.toml").read_text())
    assert doc["orientation"][0] == {"agents": [1, 2], "vector": [0.0, 3.0]}
    assert [a["position"] for a in doc["agents"]] == [[0.0, 0.0], [-1.0, 4.0], [5.0, 3.0], [3.0, 0.0]]
