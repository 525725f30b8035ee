"""End-to-end lockstep runs: real processes on loopback against the reference simulator.

Each test starts ``formation run`` (a router, a coordinator and one OS process per agent) and
compares the trajectory with :func:`formation.reference.simulate` on the same spec: the two
share the control law and the random streams, noise, delay and loss included. The contract is a
maximum difference below 1e-9 m; since the processes evaluate the law, the sensor and the
kinematics on floats with the same operations in the same order as the reference does on arrays,
the tests require the trajectories to be identical (difference 0.0).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from formation.metrics import distance_errors
from formation.model import compile_model
from formation.plugins import load_spec
from tests.distributed_support import (
    PORT_RANGE,
    alive,
    formation,
    new_run_id,
    reference,
    router,
    skip_convergence_if_stolen,
    summary,
    trajectory,
    wait_gone,
    write_spec,
)
from transport.processes import free_port

pytestmark = pytest.mark.slow

TOL = 1e-9


def run(spec: Path, out: Path, *extra: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``formation run SPEC --out OUT`` on a fresh loopback port (unless ``--connect`` is in ``extra``)."""
    args = ["run", str(spec), "--out", str(out), "--no-record", "--quiet", "--run-id", new_run_id("ls")]
    if "--connect" not in extra:
        args += ["--port", str(free_port(within=PORT_RANGE))]
    return subprocess.run(formation(*args, *extra), capture_output=True, text=True, timeout=timeout, check=False)


def assert_matches_reference(spec: Path, out: Path) -> None:
    t, p, ids = trajectory(out)
    ref = reference(spec)
    assert p.shape == ref.p.shape
    np.testing.assert_array_equal(t, ref.t)
    assert float(np.max(np.abs(p - ref.p))) < TOL  # the contract
    np.testing.assert_array_equal(p, ref.p)  # what the implementation gives: the same numbers
    s = summary(out)
    assert s["backend"] == "zenoh"
    assert s["ticks"] == ref.ticks
    assert s["completed"] is True
    assert s["lost_readings"] == {str(int(i)): int(c) for i, c in zip(ids, ref.lost, strict=True)}


def test_rectangle_equals_reference_in_distinct_processes(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=300)
    out = tmp_path / "out"
    done = run(spec, out)
    assert done.returncode == 0, done.stderr
    assert_matches_reference(spec, out)
    s = summary(out)
    procs = s["processes"]
    agent_pids = [procs[f"agent-{i}"]["pid"] for i in (1, 2, 3, 4)]
    # one OS process per agent, none of them the coordinator; all forked by one parent (`formation
    # agents`), which is itself, like the coordinator, a child of the launcher (the test's process)
    assert len(set(agent_pids)) == 4
    assert procs["coordinator"]["pid"] not in agent_pids
    forker = {procs[f"agent-{i}"]["ppid"] for i in (1, 2, 3, 4)}
    assert len(forker) == 1
    assert forker.isdisjoint(agent_pids)
    assert procs["coordinator"]["pid"] not in forker
    assert procs["coordinator"]["ppid"] not in forker  # (the coordinator is not one of them)
    assert s["rejected_messages"] == {"coordinator": 0, "agent-1": 0, "agent-2": 0, "agent-3": 0, "agent-4": 0}
    assert not [p for p in [*agent_pids, procs["coordinator"]["pid"]] if alive(p)]


def test_noise_delay_loss_and_random_frames_equal_reference(tmp_path: Path) -> None:
    spec = write_spec(
        tmp_path, "rectangle_2d", ticks=300,
        noise={"position_sigma": 0.05}, delay={"steps": 3}, loss={"probability": 0.25},
        agents={3: {"frame_deg": 123.4}, 4: {"frame_deg": -71.25}},
    )
    out = tmp_path / "out"
    done = run(spec, out)
    assert done.returncode == 0, done.stderr
    assert_matches_reference(spec, out)
    assert sum(summary(out)["lost_readings"].values()) > 0  # loss really happened (and matched)


def test_a_sample_lost_on_the_way_comes_back_by_query(tmp_path: Path) -> None:
    """Agent 1 never hears agent 2's sample of tick 40 nor agent 3's of tick 41 by subscription
    (``FORMATION_DROP_SAMPLES``, the agents' fault injection): each must ask the neighbour's
    queryable for it (``query_retries``), get it (``recovered_samples``), and the run must still
    equal the reference bit for bit. The other agents lose nothing and ask for nothing."""
    import os

    from agents.process import DROP_SAMPLES_ENV

    spec = write_spec(tmp_path, "rectangle_2d", ticks=120)
    out = tmp_path / "out"
    args = ["run", str(spec), "--out", str(out), "--no-record", "--quiet", "--run-id", new_run_id("drop"),
            "--port", str(free_port(within=PORT_RANGE))]
    done = subprocess.run(formation(*args), capture_output=True, text=True, timeout=120, check=False,
                          env={**os.environ, DROP_SAMPLES_ENV: "1:2:40,1:3:41"})
    assert done.returncode == 0, done.stderr
    assert_matches_reference(spec, out)
    s = summary(out)
    assert s["query_retries"]["1"] >= 2  # one per lost sample at least (a retry if a reply is late)
    assert s["recovered_samples"]["1"] == 2
    assert {i: s["query_retries"][i] for i in ("2", "3", "4")} == {"2": 0, "3": 0, "4": 0}
    assert {i: s["recovered_samples"][i] for i in ("2", "3", "4")} == {"2": 0, "3": 0, "4": 0}


def test_two_runs_share_a_router_without_mixing(tmp_path: Path) -> None:
    """The tetrahedron (3-D) and a rectangle run at the same time on one router, by run id."""
    tetra = write_spec(tmp_path, "tetrahedron_3d", ticks=250, name="tetra")
    rect = write_spec(tmp_path, "rectangle_2d", ticks=250, name="rect", delay={"steps": 2})
    with router() as endpoint:
        procs = []
        for spec in (tetra, rect):
            args = ["run", str(spec), "--out", str(tmp_path / spec.stem), "--no-record", "--quiet",
                    "--connect", endpoint, "--run-id", new_run_id(spec.stem)]
            procs.append(subprocess.Popen(formation(*args), stderr=subprocess.PIPE, text=True))
        for p in procs:
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
    assert_matches_reference(tetra, tmp_path / "tetra")
    assert_matches_reference(rect, tmp_path / "rect")
    assert summary(tmp_path / "tetra")["dimension"] == 3


def test_lemma2_frames_of_non_orientation_agents_do_not_change_the_trajectory(tmp_path: Path) -> None:
    """Lemma 2: the controller only sees local-frame data, so rotating the frames of the agents
    without orientation constraints (3 and 4) leaves the world trajectory unchanged."""
    rng = np.random.default_rng(2017)
    a3, a4 = (float(x) for x in rng.uniform(-180.0, 180.0, size=2))
    rotated = write_spec(tmp_path, "rectangle_2d", ticks=300, name="rotated",
                         agents={3: {"frame_deg": a3}, 4: {"frame_deg": a4}})
    aligned = write_spec(tmp_path, "rectangle_2d", ticks=300, name="aligned",
                         agents={3: {"frame_deg": 0.0}, 4: {"frame_deg": 0.0}})
    out = tmp_path / "out"
    done = run(rotated, out)
    assert done.returncode == 0, done.stderr
    _, p, _ = trajectory(out)
    ref = reference(aligned)  # world-aligned frames: an independent computation
    assert float(np.max(np.abs(p - ref.p))) < TOL  # equal up to the rounding of other rotations
    assert float(np.max(np.abs(p[-1] - p[0]))) > 0.1  # and the agents did move


def test_realtime_mode_reports_latency_jitter_and_converges(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=150, delay={"steps": 1})
    out = tmp_path / "out"
    done = run(spec, out, "--mode", "realtime")
    assert done.returncode == 0, done.stderr
    s = summary(out)
    assert s["mode"] == "realtime"
    assert s["completed"] is True
    # loopback latencies are ~0.3 ms; the bound is generous (a loaded 2-core machine can stall a
    # process for a good fraction of a second) and only rules out garbage such as a unit mix-up
    assert 0.0 < s["latency_ms"]["median"] <= s["latency_ms"]["p99"] < 1000.0
    assert s["loop_jitter_ms"]["median"] is not None
    assert 0.0 <= s["cpu_steal_fraction"] <= 1.0  # read from this Linux machine's /proc/stat
    assert set(s["agents"]) == {"1", "2", "3", "4"}
    model = compile_model(load_spec(spec))
    ticks = s["ticks"]
    for agent_id, degree in zip(model.ids, model.degrees, strict=True):
        stats = s["agents"][str(agent_id)]
        # an agent reads each neighbour once per tick it samples (at most every tick): at most one
        # stale or lost reading per neighbour and tick
        assert 0 < stats["readings"] <= ticks * degree, stats
        for key in ("stale_readings", "lost_readings"):
            assert isinstance(stats[key], int), (key, stats)
            assert 0 <= stats[key] <= stats["readings"], (key, stats)
        assert stats["lost_readings"] == s["lost_readings"][str(agent_id)]  # one count, two places
        # every reading that was not lost (nothing new: held) had a sample, whose age was measured
        assert stats["reading_age_ms"]["count"] == stats["readings"] - stats["lost_readings"], stats
    _, p, _ = trajectory(out)
    assert p.shape[0] == 151
    skip_convergence_if_stolen(s)
    # wall-clock timing differs from lockstep, but the control still works: the error shrinks
    initial = float(np.max(np.abs(distance_errors(model, p[0]))))
    assert s["max_distance_error"] < 0.1 * initial


def test_pieces_started_one_by_one(tmp_path: Path) -> None:
    """What docker-compose does: router, coordinator and agents as separate commands."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=200)
    out = tmp_path / "out"
    run_id = new_run_id("pieces")
    with router() as endpoint:
        common = ["--connect", endpoint, "--run-id", run_id, "--no-record"]
        agents = [subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common)) for i in (4, 3, 2, 1)]
        coordinator = subprocess.run(formation("coordinator", str(spec), "--out", str(out), "--quiet", *common),
                                     capture_output=True, text=True, timeout=120, check=False)
        codes = [a.wait(timeout=30) for a in agents]
    assert coordinator.returncode == 0, coordinator.stderr
    assert codes == [0, 0, 0, 0]
    assert not wait_gone([a.pid for a in agents], 1.0)
    assert_matches_reference(spec, out)


def test_a_strided_trajectory_keeps_every_nth_tick_and_the_last(tmp_path: Path) -> None:
    """``formation coordinator --stride 40`` over 210 ticks: ``trajectory.npz`` holds ticks 0, 40,
    ..., 200 and the last, 210, exactly the reference's rows there (the rows go through
    ``trajectory.stream`` during the run, which is gone afterwards)."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=210)
    out = tmp_path / "out"
    run_id = new_run_id("stride")
    with router() as endpoint:
        common = ["--connect", endpoint, "--run-id", run_id, "--no-record"]
        agents = [subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common)) for i in (1, 2, 3, 4)]
        coordinator = subprocess.run(formation("coordinator", str(spec), "--out", str(out), "--quiet", "--stride",
                                               "40", *common), capture_output=True, text=True, timeout=120, check=False)
        codes = [a.wait(timeout=30) for a in agents]
    assert coordinator.returncode == 0, coordinator.stderr
    assert codes == [0, 0, 0, 0]
    t, p, _ = trajectory(out)
    ref = reference(spec)
    kept = [*range(0, 211, 40), 210]
    np.testing.assert_array_equal(p, ref.p[kept])
    np.testing.assert_array_equal(t, ref.t[kept])
    assert not (out / "trajectory.stream").exists()
    assert summary(out)["ticks"] == 210


def test_the_coordinator_as_the_router_equals_reference(tmp_path: Path) -> None:
    """``formation coordinator --serve EP``: no router process; the agents connect to the coordinator."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=200, noise={"position_sigma": 0.05}, delay={"steps": 2})
    out = tmp_path / "out"
    run_id = new_run_id("serve")
    endpoint = f"tcp/127.0.0.1:{free_port(within=PORT_RANGE)}"
    agents = subprocess.Popen(formation("agents", str(spec), "--connect", endpoint, "--run-id", run_id),
                              stderr=subprocess.PIPE, text=True)
    try:
        done = subprocess.run(formation("coordinator", str(spec), "--out", str(out), "--serve", endpoint,
                                        "--run-id", run_id, "--quiet"),
                              capture_output=True, text=True, timeout=120, check=False)
        _, err = agents.communicate(timeout=60)
    finally:
        if agents.poll() is None:
            agents.kill()
            agents.wait()
    assert done.returncode == 0, done.stderr
    assert agents.returncode == 0, err
    assert_matches_reference(spec, out)
    bad = subprocess.run(formation("coordinator", str(spec), "--out", str(tmp_path / "bad"), "--serve", endpoint,
                                   "--connect", endpoint), capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode == 2
    assert bad.stderr.strip() == ("formation: error: --serve: the coordinator is then the router; "
                                  "drop --connect and --listen")


def test_formation_run_with_the_router_in_the_coordinator_equals_reference(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=200, loss={"probability": 0.2})
    out = tmp_path / "out"
    done = run(spec, out, "--router-in-coordinator")
    assert done.returncode == 0, done.stderr
    assert_matches_reference(spec, out)
    bad = run(spec, tmp_path / "bad", "--router-in-coordinator", "--secure")
    assert bad.returncode == 2
    assert bad.stderr.strip() == ("formation: error: --router-in-coordinator: the run's own router is the "
                                  "coordinator; drop --secure")
