"""``formation run`` (Zenoh, one OS process per agent) writes one recording, from the bus.

The run's recorder process is the only writer: it records the coordinator's world truth and every
agent's telemetry. Expected values come from the run's own outputs and from geometry (the
agents' measurements placed with their true frames land on the true neighbour positions).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conftest import spec_dict
from tests.recording_support import PORT_RANGE, Recording, read_recording, run_cli, verify
from tests.tomlwriter import dumps
from transport.processes import free_port

pytestmark = pytest.mark.slow


def _run(tmp: Path, base: str, ticks: int, *extra: str) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    doc = spec_dict(base)
    doc["run"]["duration"] = ticks * doc["run"]["dt"]
    spec = tmp / f"{base}.toml"
    spec.write_text(dumps(doc))
    out = tmp / base
    port = str(free_port(within=PORT_RANGE))
    done = run_cli("run", str(spec), "--out", str(out), "--quiet", "--port", port, *extra, timeout=180)
    assert done.returncode == 0, done.stderr
    return out, doc, json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    return _run(tmp_path_factory.mktemp("run"), "rectangle_2d", 150, "--mode", "lockstep")


@pytest.fixture(scope="module")
def realtime(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    return _run(tmp_path_factory.mktemp("run"), "tetrahedron_3d", 150, "--mode", "realtime")


def _check_common(out: Path, doc: dict[str, Any], summary: dict[str, Any]) -> Recording:
    rec = read_recording(out / "recording.rrd")
    assert len(rec.recording_ids) == 1
    assert rec.blueprints == 1
    verify(out / "recording.rrd")
    assert not (out / "parts").exists()
    ids = sorted(a["id"] for a in doc["agents"])
    for i in ids:
        assert {f"/world/agents/{i}", f"/world/agents/{i}/view", f"/world/agents/{i}/command",
                f"/metrics/stale/{i}", f"/metrics/lost/{i}"} <= rec.entities
    for a, b in (e["agents"] for e in doc["edges"]):
        assert {f"/world/edges/{a}-{b}", f"/metrics/distance_error/{a}-{b}"} <= rec.entities
    for a, b in (e["agents"] for e in doc["orientation"]):
        assert {f"/world/orientation/{a}-{b}", f"/metrics/orientation_error_deg/{a}-{b}"} <= rec.entities
    d = doc["dimension"]
    tick, positions = rec.last("/world/positions", f"Points{d}D:positions")
    assert tick == summary["ticks"]
    np.testing.assert_array_equal(np.array(positions, dtype=np.float32),
                                  np.array(summary["final_positions"]).astype(np.float32))
    _, texts = rec.rows("/log", "TextLog:text")
    flat = [t[0] for t in texts]
    assert flat[0].startswith(f"run start: spec {doc['name']!r}")
    assert all(f"agent {i} joined" in flat for i in ids)
    assert sum(t.startswith("recording cost: ") for t in flat) == 1  # one writer: the recorder
    return rec


def test_lockstep_run_recording(lockstep: tuple[Path, dict[str, Any], dict[str, Any]]) -> None:
    out, doc, summary = lockstep
    rec = _check_common(out, doc, summary)
    with np.load(out / "trajectory.npz") as data:
        p = data["p"]
    ids = sorted(a["id"] for a in doc["agents"])
    edges = [tuple(e["agents"]) for e in doc["edges"]]
    for tick in (0, 77, 149):
        for i in ids:
            nbrs = sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i})
            z = np.array(rec.at(f"/world/agents/{i}/view", "Points2D:positions", tick))
            (q,) = rec.at(f"/world/agents/{i}", "Transform3D:quaternion", tick)
            (t,) = rec.at(f"/world/agents/{i}", "Transform3D:translation", tick)
            world = Rotation.from_quat(np.array(q)).apply(np.c_[z, np.zeros(len(z))]) + np.array(t)
            np.testing.assert_allclose(world[:, :2], p[tick][[ids.index(j) for j in nbrs]], atol=2e-5)
    batches = [b for b in rec.batches["/world/positions"] if "tick" in b.schema.names]
    assert not any("wall_time" in b.schema.names for b in batches)
    table = summary["recording"]  # nothing sent was lost on the way
    assert table["status"] == "complete"
    assert table["telemetry_batches_recorded"] == table["telemetry_batches_sent"]
    assert table["world_batches_recorded"] == table["world_batches_sent"] > 0
    assert table["batches_missing"] == table["garbage_dropped"] == 0


def test_simulate_and_run_record_the_same_entities(lockstep: tuple[Path, dict[str, Any], dict[str, Any]],
                                                   tmp_path: Path) -> None:
    out, doc, _summary = lockstep
    spec = tmp_path / "spec.toml"
    spec.write_text(dumps(doc))
    done = run_cli("simulate", str(spec), "--out", str(tmp_path / "sim"), "--quiet")
    assert done.returncode == 0, done.stderr
    simulated = read_recording(tmp_path / "sim" / "recording.rrd").entities
    recorded = read_recording(out / "recording.rrd").entities
    assert simulated == recorded


def test_realtime_run_recording(realtime: tuple[Path, dict[str, Any], dict[str, Any]]) -> None:
    out, doc, summary = realtime
    rec = _check_common(out, doc, summary)
    batches = [b for b in rec.batches["/world/positions"] if "tick" in b.schema.names]
    assert batches
    assert all("wall_time" in b.schema.names for b in batches)
    assert any(f"/metrics/latency_ms/{a['id']}" in rec.entities for a in doc["agents"])

