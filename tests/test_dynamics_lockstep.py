"""The robot models distributed: lockstep over Zenoh equals ``formation simulate`` bit for bit
(positions and the state beyond them), with noise, delay and loss; the recording shows a
unicycle's body frame turning with its heading while what its readings and commands mean in the
world does not change (Lemma 2 in motion).

Only through the CLI and the output files (``trajectory.npz``, ``summary.json``, ``recording.rrd``).
Real processes on loopback: one router per test, the specs of a model run at once (distinct run
ids). Ports 19400-19999.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import spec_dict
from tests.distributed_support import formation, new_run_id, router, summary
from tests.recording_support import read_recording
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports

pytestmark = pytest.mark.slow

PORTS = worker_ports(19400, 19999)
TICKS = 300


def model_spec(tmp: Path, name: str, base: str, dynamics: dict[str, Any], **sections: Any) -> Path:
    doc = spec_dict(base)
    doc["dynamics"] = dynamics
    doc["run"]["duration"] = TICKS * doc["run"]["dt"]
    for agent_id, fields in sections.pop("agents", {}).items():
        next(a for a in doc["agents"] if a["id"] == agent_id).update(fields)
    doc.update(sections)
    path = tmp / f"{name}.toml"
    path.write_text(dumps(doc))
    return path


def run_and_simulate(tmp: Path, specs: list[Path], recorded: set[Path]) -> None:
    """``formation run`` of every spec at once on one router, and ``formation simulate`` of each."""
    with router(PORTS) as endpoint:
        procs = [subprocess.Popen(formation("run", str(s), "--out", str(tmp / f"run-{s.stem}"), "--quiet",
                                            *(() if s in recorded else ("--no-record",)), "--connect", endpoint,
                                            "--run-id", new_run_id(s.stem)),
                                  stderr=subprocess.PIPE, text=True) for s in specs]
        for s in specs:
            done = subprocess.run(formation("simulate", str(s), "--out", str(tmp / f"sim-{s.stem}"), "--quiet",
                                            *(() if s in recorded else ("--no-record",))),
                                  capture_output=True, text=True, timeout=180, check=False)
            assert done.returncode == 0, done.stderr
        for p in procs:
            _, err = p.communicate(timeout=180)
            assert p.returncode == 0, err


def assert_run_equals_simulate(tmp: Path, spec: Path, state: str) -> None:
    run, sim = tmp / f"run-{spec.stem}", tmp / f"sim-{spec.stem}"
    with np.load(run / "trajectory.npz") as r, np.load(sim / "trajectory.npz") as s:
        assert sorted(r.files) == sorted(s.files) == sorted(["t", "p", "ids", state])
        for key in s.files:
            np.testing.assert_array_equal(r[key], s[key])  # bit for bit
        assert r["p"].shape[0] == TICKS + 1
        assert float(np.max(np.abs(s["p"][-1] - s["p"][0]))) > 0.05  # the agents did move
        assert float(np.max(np.abs(s[state][-1] - s[state][0]))) > 0.01  # and so did their state
    got, want = summary(run), summary(sim)
    assert got["completed"] is True
    assert got["dynamics"] == want["dynamics"]
    assert got["lost_readings"] == want["lost_readings"]


ROUGH = {"noise": {"position_sigma": 0.02}, "delay": {"steps": 2}, "loss": {"probability": 0.2}}


def test_unicycles_equal_the_reference_and_their_readings_turn_with_their_headings(tmp_path: Path) -> None:
    uni = {"model": "unicycle", "projection_distance": 0.5, "max_turn_rate": 20.0}
    rough = model_spec(tmp_path, "rough", "rectangle_2d", {**uni, "max_forward_speed": 4.0}, **ROUGH,
                       agents={3: {"heading_deg": 200.0}, 1: {"heading_deg": 45.0}})
    hexagon = model_spec(tmp_path, "hexagon", "hexagon_2d", {"model": "unicycle"}, noise={"position_sigma": 0.01})
    plain = model_spec(tmp_path, "plain", "rectangle_2d", uni, agents={3: {"heading_deg": -90.0},
                                                                        4: {"heading_deg": 180.0}})
    run_and_simulate(tmp_path, [rough, hexagon, plain], {plain})
    for spec in (rough, hexagon, plain):
        assert_run_equals_simulate(tmp_path, spec, "heading")
    assert sum(summary(tmp_path / "run-rough")["lost_readings"].values()) > 0

    # the recording of the distributed run: agent 3 has no compass, so its frame is its body frame
    out = tmp_path / "run-plain"
    rec = read_recording(out / "recording.rrd")
    assert rec.entities == read_recording(tmp_path / "sim-plain" / "recording.rrd").entities
    with np.load(out / "trajectory.npz") as data:
        p, heading = data["p"], data["heading"]
    doc = spec_dict("rectangle_2d")
    d2 = {frozenset(e["agents"]): e["distance"] ** 2 for e in doc["edges"]}
    agent, neighbours = 3, [1, 2, 4]  # ids 1..4 are rows 0..3
    seen = []
    for tick in (0, 5, 30, 100, 200, 299):
        theta = float(heading[tick, agent - 1])
        rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        world = p[tick, [j - 1 for j in neighbours]] - p[tick, agent - 1]  # the world geometry
        z = np.array(rec.at(f"/world/agents/{agent}/view", "Points2D:positions", tick))  # its readings
        np.testing.assert_allclose(z, world @ rot, rtol=0, atol=2e-5)  # z = R(theta)^T (p_j - p_i)
        (u,) = rec.at(f"/world/agents/{agent}/command", "Arrows2D:vectors", tick)  # its command, body frame
        wanted = sum(((w @ w) - d2[frozenset((agent, j))]) * w for j, w in zip(neighbours, world, strict=True))
        np.testing.assert_allclose(rot @ np.array(u), wanted, rtol=2e-5, atol=2e-5)  # the paper's law in the world
        (q,) = rec.at(f"/world/agents/{agent}", "Transform3D:quaternion", tick)  # the frame drawn turns with it
        np.testing.assert_allclose(q, [0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)], atol=1e-6)
        (deg,) = rec.at(f"/metrics/heading_deg/{agent}", "Scalars:scalars", tick)
        assert math.remainder(deg - math.degrees(theta), 360.0) == pytest.approx(0.0, abs=1e-9)
        seen.append(theta)
    assert max(seen) - min(seen) > math.radians(45)  # it turned, and its readings with it


def test_double_integrators_equal_the_reference_in_2d_and_3d(tmp_path: Path) -> None:
    di = {"model": "double-integrator", "tracking_gain": 30.0}
    rough = model_spec(tmp_path, "rough", "rectangle_2d", {**di, "max_acceleration": 40.0}, **ROUGH,
                       control={"shape_gain": 1.0, "orientation_gain": 1.0, "max_speed": 3.0})
    tetra = model_spec(tmp_path, "tetra", "tetrahedron_3d", di, noise={"position_sigma": 0.01},
                       loss={"probability": 0.1})
    plain = model_spec(tmp_path, "plain", "hexagon_2d", {"model": "double-integrator"})
    run_and_simulate(tmp_path, [rough, tetra, plain], {plain})
    for spec in (rough, tetra, plain):
        assert_run_equals_simulate(tmp_path, spec, "velocity")
    assert sum(summary(tmp_path / "run-rough")["lost_readings"].values()) > 0
    rec = read_recording(tmp_path / "run-plain" / "recording.rrd")
    assert rec.entities == read_recording(tmp_path / "sim-plain" / "recording.rrd").entities
    with np.load(tmp_path / "run-plain" / "trajectory.npz") as data:
        velocity = data["velocity"]
    for tick in (1, 150, 298):  # the velocity arrows are the velocity state
        arrows = rec.at("/world/velocity", "Arrows2D:vectors", tick)
        np.testing.assert_array_equal(np.array(arrows, dtype=np.float32), velocity[tick].astype(np.float32))
        (speed,) = rec.at("/metrics/speed/2", "Scalars:scalars", tick)
        assert speed == pytest.approx(float(np.linalg.norm(velocity[tick, 1])), rel=1e-6)
