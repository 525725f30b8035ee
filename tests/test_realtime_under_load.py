"""Real-time convergence judged whatever the load: a formation with wide margins converges in
real time while two CPU hogs compete with the run for this machine's cores.

The real-time checks on the paper's rectangle (``test_distributed_lockstep.py``,
``test_deploy_netns.py``) skip their convergence when a hypervisor steals over 10 % of the CPU:
the rectangle's ``dt * lambda_max = 1.36`` leaves no room for late commands. This test does not
skip. Its triangle (the flood test's, at half the gains: ``formation check`` predicts a rate of
about 1.1 1/s and ``dt * lambda_max`` about 0.11) keeps its sampled loop stable with every command
applied up to 13 periods late (``dt * lambda_max < 2 sin(pi / (2 (2 tau + 1)))``), so stale
commands slow it down but cannot make it diverge, and the 10 s of the run leave an error bound
(initial error times ``exp(-rate t)``) hundreds of times below the tolerance. What it checks is
computed here from the final positions, not taken from the summary's own verdict.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis import analyse
from formation.plugins import load_spec
from tests.distributed_support import formation, new_run_id, stop, summary
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.processes import free_port

pytestmark = pytest.mark.slow

PORTS = worker_ports(18400, 18599)  # this file's loopback range
DT = 0.01  # s
TICKS = 1000  # 10 s of real time
TOLERANCE = 1e-3  # m
SIDE = 1.0  # m
TARGET = np.array([[0.0, 0.0], [SIDE, 0.0], [SIDE / 2, SIDE * math.sqrt(3) / 2]])
START = TARGET + np.array([[0.1, -0.1], [0.1, 0.1], [-0.1, -0.07]])
HOGS = 2  # busy processes, one per core of a 2-core machine


def triangle(tmp: Path) -> Path:
    doc: dict[str, Any] = {
        "name": "loaded-triangle", "dimension": 2,
        "agents": [{"id": i + 1, "position": [float(x) for x in START[i]]} for i in range(3)],
        "edges": [{"agents": [1, 2], "distance": SIDE}, {"agents": [2, 3], "distance": SIDE},
                  {"agents": [1, 3], "distance": SIDE}],
        "orientation": [{"agents": [1, 2], "vector": [SIDE, 0.0]}],
        "control": {"shape_gain": 1.0, "orientation_gain": 3.0},
        "run": {"dt": DT, "duration": TICKS * DT, "seed": 5, "mode": "realtime", "tolerance": TOLERANCE},
    }
    path = tmp / "triangle.toml"
    path.write_text(dumps(doc))
    return path


@contextmanager
def cpu_hogs(n: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``n`` processes that spin on the CPU until the block is left (then stopped and reaped)."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield hogs
    finally:
        for h in hogs:
            stop(h)


def test_the_triangles_margins() -> None:
    """The theory behind the choice (``formation check``'s analysis): far from the sampling limit,
    and the error bound after the run far below the tolerance."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        a = analyse(load_spec(triangle(Path(tmp))))
    assert DT * a.rates.fastest < 2 * math.sin(math.pi / (2 * (2 * 13 + 1)))  # stable 13 periods late
    assert a.rates.discrete > 1.0  # 1/s
    assert float(np.linalg.norm(START - TARGET)) * math.exp(-a.rates.discrete * TICKS * DT) < TOLERANCE / 100


def test_realtime_run_converges_beside_two_cpu_hogs(tmp_path: Path) -> None:
    spec = triangle(tmp_path)
    out = tmp_path / "out"
    with cpu_hogs(HOGS) as hogs:
        run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--no-record", "--quiet",
                                         "--port", str(free_port(within=PORTS)), "--run-id", new_run_id("hog")),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _, err = run.communicate(timeout=180)  # (bounds only a run that hangs; it lasts 10 s)
        finally:
            stop(run)
        assert all(h.poll() is None for h in hogs)  # they competed for the whole run
    assert run.returncode == 0, err
    doc = summary(out)
    assert (doc["status"], doc["completed"], doc["mode"]) == ("completed", True, "realtime")
    p = np.array(doc["final_positions"])
    for i, j in ((0, 1), (1, 2), (0, 2)):
        assert abs(float(np.linalg.norm(p[j] - p[i])) - SIDE) < TOLERANCE, (i + 1, j + 1, p)
    assert float(np.linalg.norm(p[1] - p[0] - np.array([SIDE, 0.0]))) < TOLERANCE, p  # the orientation edge
    print(f"beside {HOGS} hogs: stale {doc['timing']['stale_command_fraction']:.3f}, lost "
          f"{doc['timing']['lost_reading_fraction']:.3f}, steal {doc['cpu_steal_fraction']}")
