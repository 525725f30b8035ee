"""The router fails under a lockstep run (the real-time case is in test_faults_more_processes.py).

* the router is SIGKILLed and restarted on the same endpoint: every process reconnects, the tick
  in progress waits, and the run completes with the reference trajectory, bit for bit;
* the router is SIGKILLed and stays away: 5 s later (``ROUTER_OUTAGE_GRACE_S``, not at once, so a
  restart is not mistaken for lost agents) the coordinator reports an agent lost (exit 3) and
  every agent stops with its one line (exit 4).

Everything is observed through the CLI and the output files (the first checkpoint of
``trajectory.npz`` says the run is under way), not through protocol messages. Ports 25400-25999.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

from tests.distributed_support import (
    descendants,
    new_run_id,
    reference,
    run_on_restartable_router,
    summary,
    trajectory,
    wait_checkpoint,
    wait_gone,
    write_spec,
)
from tests.worker_ports import worker_ports
from transport.liveliness import ROUTER_OUTAGE_GRACE_S

pytestmark = pytest.mark.slow

PORTS = worker_ports(25400, 25999)


def test_router_restart_during_a_lockstep_run_changes_nothing(tmp_path: Path) -> None:
    ticks = 1000  # about 3 s of work at a few hundred ticks/s: still running when the router dies
    spec = write_spec(tmp_path, "rectangle_2d", ticks=ticks, noise={"position_sigma": 0.01}, delay={"steps": 2})
    out = tmp_path / "out"
    with run_on_restartable_router(spec, out, new_run_id("lsrestart"), "--no-record", ports=PORTS) as (run, rtr):
        at = wait_checkpoint(out, run)
        kids = descendants(run.pid)
        rtr.kill()
        time.sleep(1.0)  # the fault itself: no router for a second
        rtr.restart()
        _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    s = summary(out)
    assert (s["completed"], s["status"], s["ticks"], s["lost_agents"]) == (True, "completed", ticks, {})
    assert at < ticks
    t, p, ids = trajectory(out)
    ref = reference(spec)
    np.testing.assert_array_equal(t, ref.t)
    np.testing.assert_array_equal(p, ref.p)  # the outage delayed ticks, it changed no number
    assert s["lost_readings"] == {str(int(i)): int(c) for i, c in zip(ids, ref.lost, strict=True)}
    for i in (1, 2, 3, 4):  # every agent reported at the end: each one reconnected
        assert s["rejected_messages"][f"agent-{i}"] == 0
    print(f"router killed after tick {at}; truth re-sends {s['truth_resends']}")
    assert not wait_gone(kids, 5.0)


def test_router_that_stays_away_ends_the_run_after_the_grace(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=20_000)
    out = tmp_path / "out"
    run_id = new_run_id("raway")
    with run_on_restartable_router(spec, out, run_id, "--no-record", ports=PORTS) as (run, rtr):
        wait_checkpoint(out, run)
        kids = descendants(run.pid)
        killed_at = time.time()
        rtr.kill()
        _, err = run.communicate(timeout=120)
    assert run.returncode == 3, err
    lines = err.strip().splitlines()
    lost = [ln for ln in lines if re.fullmatch(r"formation: error: agent \d lost at tick \d+ "
                                               r"\(on_agent_loss = 'abort'\)", ln)]
    assert len(lost) == 1, err
    stopped = sorted(int(m.group(1)) for ln in lines
                     if (m := re.fullmatch(rf"formation: error: agent (\d): the coordinator of run '{run_id}' was "
                                           r"lost at tick \d+; stopping", ln)))
    assert stopped == [1, 2, 3, 4], err
    assert len(lines) == 5, err
    s = summary(out)
    assert (s["status"], s["completed"]) == ("agent-lost", False)
    assert s["error"] == lost[0].removeprefix("formation: error: ")
    # not before the grace: a router that comes back within it is no fault (test above)
    assert (out / "summary.json").stat().st_mtime - killed_at >= ROUTER_OUTAGE_GRACE_S
    _, p, _ = trajectory(out)
    assert p.shape[0] == s["ticks"] + 1
    np.testing.assert_array_equal(p, reference(spec).p[: s["ticks"] + 1])
    assert not wait_gone(kids, 5.0)
