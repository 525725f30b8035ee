"""A garbage flood on the bus of a real-time run: counted and survived in the open, shut out under ``--secure``.

A separate Zenoh client (:class:`transport.flood.Flood`) puts garbage, as fast as it can, on
every key the agents, the coordinator and the recorder listen to, and queries their queryables
with garbage, while a real-time ``formation run`` is in progress. Without ``--secure`` every
process must count what it was sent (``rejected_messages``, the recorder's
``garbage_dropped``), and the run must complete and converge. With ``--secure`` the client
(anonymous, or an agent's user name with a wrong password) must never get a session, so nobody
counts anything.

The flood is bounded by events of the run, not by the clock: it starts at the run's first
``trajectory.npz`` checkpoint (written after tick 0), and ends at the first checkpoint holding
``FLOOD_TICKS`` ticks (open run) or when the run exits (secure run).

The formation is a small triangle chosen for its margins (``formation check``): predicted rate
2.3 1/s, and ``dt * lambda_max = 0.22``, so the sampled loop stays stable even when every command
is applied several periods late (a one-period-late command needs ``dt * lambda_max < 1``, six
periods ``< 0.24``), which a flood on two cores does to a share of them. The paper's rectangle has
``dt * lambda_max = 1.36`` at dt = 0.01: a flood that makes its commands late makes it diverge
(``bench/flood.py`` shows it), which tells the rectangle's margins, not the runtime's.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis import analyse
from formation.plugins import load_spec
from tests.distributed_support import formation, new_run_id, stop, summary, wait_checkpoint
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.flood import Flood, FloodReport
from transport.keys import KeySpace
from transport.processes import free_port

pytestmark = pytest.mark.slow

PORTS = worker_ports(19000, 19399)  # this file's loopback range
TICKS = 800  # the open run: 8 s of real time at dt = 0.01
SECURE_TICKS = 500  # the secure run (5 s; nothing gets in, so nothing slows it)
FLOOD_TICKS = 150  # the open run's flood ends at the first checkpoint with this many ticks (about 2 s in)
TOLERANCE = 1e-3  # m: run.tolerance, what the summary's "converged" means
IDS = (1, 2, 3)
SIDE = 1.0  # m
TARGET = np.array([[0.0, 0.0], [SIDE, 0.0], [SIDE / 2, SIDE * math.sqrt(3) / 2]])
START = TARGET + np.array([[0.1, -0.1], [0.1, 0.1], [-0.1, -0.07]])


def triangle_spec(tmp: Path, ticks: int = TICKS) -> Path:
    doc: dict[str, Any] = {
        "name": "flood-triangle", "dimension": 2,
        "agents": [{"id": i, "position": [float(x) for x in START[i - 1]]} for i in IDS],
        "edges": [{"agents": [1, 2], "distance": SIDE}, {"agents": [2, 3], "distance": SIDE},
                  {"agents": [1, 3], "distance": SIDE}],
        "orientation": [{"agents": [1, 2], "vector": [SIDE, 0.0]}],
        "control": {"shape_gain": 2.0, "orientation_gain": 6.0},
        "run": {"dt": 0.01, "duration": ticks * 0.01, "seed": 3, "mode": "realtime", "tolerance": TOLERANCE},
    }
    path = tmp / "triangle.toml"
    path.write_text(dumps(doc))
    return path


def start_run(spec: Path, out: Path, port: int, run_id: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(formation("run", str(spec), "--out", str(out), "--port", str(port), "--run-id", run_id,
                                      "--quiet", *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def assert_converged(doc: dict[str, Any]) -> None:
    """The final formation meets every constraint to :data:`TOLERANCE`, computed here from the
    final positions (not the summary's own figures)."""
    p = np.array(doc["final_positions"])
    for i, j in ((0, 1), (1, 2), (0, 2)):
        assert abs(float(np.linalg.norm(p[j] - p[i])) - SIDE) < TOLERANCE, (i + 1, j + 1, p)
    assert float(np.linalg.norm(p[1] - p[0] - np.array([SIDE, 0.0]))) < TOLERANCE, p  # the orientation edge


def residual_after(spec: Path, quiet_ticks: int) -> float:
    """The theory's bound on the error left ``quiet_ticks`` after the flood: the initial error
    times ``exp(-rate t)`` (the sampled rate of ``formation check``). A flood slows the descent
    (late commands), it cannot undo it (the loop stays stable, see the module docstring), so the
    error when the flood ends is at most the initial one."""
    rate = analyse(load_spec(spec)).rates.discrete
    return float(np.linalg.norm(START - TARGET)) * math.exp(-rate * quiet_ticks * 0.01)


def test_spec_has_the_margins_the_flood_needs(tmp_path: Path) -> None:
    """The theory behind the choice of formation and of the tolerance: fast, far from the
    sampling limit, and after the 6 s of the run that follow a 2 s flood (the open run's flood ends
    at the second checkpoint, 2 s after the first) the error left is far below the tolerance."""
    spec = triangle_spec(tmp_path)
    a = analyse(load_spec(spec))
    assert 0.01 * a.rates.fastest < 0.24  # stable with commands up to 6 periods late (2 sin(pi / 26))
    assert a.rates.discrete > 2.0  # 1/s
    assert residual_after(spec, TICKS - 200) < TOLERANCE / 100


def test_flood_without_secure_is_counted_and_the_run_completes(tmp_path: Path) -> None:
    spec = triangle_spec(tmp_path)
    out = tmp_path / "out"
    port, run_id = free_port(within=PORTS), new_run_id("flood")
    run = start_run(spec, out, port, run_id)
    try:
        wait_checkpoint(out, run)  # tick 0 is done: every process listens
        flood = Flood(f"tcp/127.0.0.1:{port}", KeySpace(run_id), IDS).start()
        try:
            flooded_until = wait_checkpoint(out, run, FLOOD_TICKS)
        finally:
            report: FloodReport = flood.stop()
        _, err = run.communicate(timeout=120)  # (bounds only a run that hangs; it lasts 8 s)
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert report.connected, report
    assert report.puts > 1000, report
    doc = summary(out)
    assert doc["status"] == "completed"
    assert doc["completed"] is True
    assert doc["lost_agents"] == {}
    rejected = doc["rejected_messages"]
    assert set(rejected) == {"coordinator", "agent-1", "agent-2", "agent-3"}
    assert all(n > 0 for n in rejected.values()), rejected  # every process was flooded, and counted it
    assert doc["recording"]["garbage_dropped"] > 0, doc["recording"]
    # the convergence check means something only if the run had time to converge after the flood
    assert residual_after(spec, TICKS - flooded_until) < TOLERANCE / 10, f"the flood lasted until tick {flooded_until}"
    assert_converged(doc)
    print(f"flood: {report.puts} puts ({report.puts_per_s:.0f}/s), {report.queries} queries until tick "
          f"{flooded_until}; rejected {rejected}, recorder {doc['recording']['garbage_dropped']}; stale "
          f"{doc['timing']['stale_command_fraction']:.3f}, lost {doc['timing']['lost_reading_fraction']:.3f}")


def test_flood_against_secure_run_never_gets_in(tmp_path: Path) -> None:
    spec = triangle_spec(tmp_path, SECURE_TICKS)
    out = tmp_path / "out"
    port, run_id = free_port(within=PORTS), new_run_id("floodsec")
    run = start_run(spec, out, port, run_id, "--secure", "--no-record")  # (the recorder would only add start-up time)
    try:
        wait_checkpoint(out, run)  # tick 0 is done: the run's router is up and lets the run's processes in
        flood = Flood(f"tcp/127.0.0.1:{port}", KeySpace(run_id), IDS, logins=[None, ("agent-1", "0" * 32)]).start()
        try:
            _, err = run.communicate(timeout=120)  # the flood lasts until the run exits
        finally:
            report = flood.stop()
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert not report.connected, report
    assert report.refused == report.attempts > 100, report  # it tried, all the time, and was refused every time
    doc = summary(out)
    assert doc["status"] == "completed"
    assert doc["lost_agents"] == {}
    assert doc["rejected_messages"] == {"coordinator": 0, "agent-1": 0, "agent-2": 0, "agent-3": 0}
    assert residual_after(spec, SECURE_TICKS) < TOLERANCE / 10
    assert_converged(doc)
