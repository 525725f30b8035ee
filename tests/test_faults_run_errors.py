"""Distributed runs that cannot finish: a diverging formation, a tick that times out (exit 4).

* dt far beyond the sampling limit 2/lambda_max (``formation check`` warns): the state grows
  cubically and within a few ticks an agent's command no longer fits the wire format (|u| <=
  1e9); the agent sends the limit and the coordinator stops: ``formation: error: the formation
  diverged at tick K (|u| >= 1e+09 m/s); is dt too large?``, exit 4, the outputs up to tick K
  (the reference's prefix, exactly). In both timing modes: real time once ended "completed" with
  the commands silently refused.
* an agent that is alive (its lease of 30 s has not run out) but answers nothing (SIGSTOP):
  ``formation coordinator --tick-timeout 2`` gives up with exit 4 naming the tick and the agents
  whose commands are missing.

Observed through the CLI and the output files only. Ports 25400-25999.
"""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from formation.analysis import analyse
from formation.plugins import load_spec
from tests.distributed_support import (
    formation,
    kill_quietly,
    new_run_id,
    reference,
    router,
    stop,
    summary,
    trajectory,
    wait_checkpoint,
    write_spec,
)
from tests.worker_ports import worker_ports
from transport.processes import free_port

pytestmark = pytest.mark.slow

PORTS = worker_ports(25400, 25999)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_diverging_run_stops_with_exit_4_at_the_tick_it_diverges(tmp_path: Path, mode: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=1, run={"dt": 0.05, "duration": 10.0})
    analysis = analyse(load_spec(spec))
    assert analysis.rates.dt_max < 0.05  # unstable by theory: dt = 0.05 s > 2/lambda_max ~ 0.0147 s
    out = tmp_path / "out"
    done = subprocess.run(formation("run", str(spec), "--out", str(out), "--no-record", "--quiet", "--mode", mode,
                                    "--port", str(free_port(within=PORTS)), "--run-id", new_run_id("diverge")),
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 4, done.stderr
    # (dt is beyond the stability bound: that is named, not the stale commands a loaded machine may add in real
    # time, whose line then follows)
    m = re.fullmatch(r"formation: error: the formation diverged at tick (\d+) \(\|u\| >= 1e\+09 m/s\); "
                     r"is dt too large\?\n(real time not held: .*\n)?", done.stderr)
    assert m, done.stderr
    k = int(m.group(1))
    s = summary(out)
    assert (s["status"], s["completed"], s["ticks"]) == ("error", False, k)
    assert s["error"] == done.stderr.splitlines()[0].removeprefix("formation: error: ")
    with np.errstate(all="ignore"):  # the reference overflows to inf and nan
        ref = reference(spec)
        # where it diverged, independently: the commands of the reference's tick k (each agent's
        # step in its own frame, over dt) have a component beyond 1e9 m/s (or inf, nan), those of
        # the ticks before do not
        local = np.einsum("nba,tnb->tna", analysis.model.frames, np.diff(ref.p, axis=0)) / 0.05
        beyond = ~(np.abs(local) < 1e9).all(axis=(1, 2))
    if mode == "lockstep":  # the same numbers as the reference, up to the tick it stopped at
        assert 0 < k < 200
        _, p, _ = trajectory(out)
        np.testing.assert_array_equal(p, ref.p[: k + 1])
        assert beyond[k]
        assert not beyond[:k].any()
    else:  # real time: the commands applied are the newest in by each deadline, not the reference's
        assert 0 < k < 200
        assert np.all(np.isfinite(trajectory(out)[1]))


def test_tick_timeout_names_the_tick_and_the_missing_agents(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=20_000)
    out = tmp_path / "out"
    run_id = new_run_id("ticktimeout")
    # a lease far longer than the test: the stopped agent is not noticed as gone, it just says nothing
    common = ["--run-id", run_id, "--no-record", "--lease-ms", "30000"]
    with router(PORTS) as endpoint:
        agents = {i: subprocess.Popen(formation("agent", str(spec), "--id", str(i), "--connect", endpoint, *common),
                                      stderr=subprocess.PIPE, text=True) for i in (1, 2, 3, 4)}
        coordinator = subprocess.Popen(formation("coordinator", str(spec), "--out", str(out), "--quiet",
                                                 "--tick-timeout", "2", "--connect", endpoint, *common),
                                       stderr=subprocess.PIPE, text=True)
        try:
            wait_checkpoint(out, coordinator)
            kill_quietly(agents[3].pid, signal.SIGSTOP)
            stopped_at = time.time()
            _, err = coordinator.communicate(timeout=120)
        finally:
            kill_quietly(agents[3].pid, signal.SIGCONT)
            for proc in [coordinator, *agents.values()]:
                stop(proc)
                if proc.stderr:
                    proc.stderr.close()
    assert coordinator.returncode == 4, err
    m = re.fullmatch(r"formation: error: tick (\d+): no command from agent\(s\) ([\d, ]+) within 2 s\n", err)
    assert m, err
    k, missing = int(m.group(1)), {int(x) for x in m.group(2).split(", ")}
    # agent 3 itself, and maybe the neighbours still waiting for its position (1, 2 and 4)
    assert 3 in missing <= {1, 2, 3, 4}, missing
    s = summary(out)
    assert (s["status"], s["completed"], s["ticks"]) == ("error", False, k)
    assert s["error"] == err.strip().removeprefix("formation: error: ")
    assert s["lost_agents"] == {}  # timed out, not lost: the lease had not run out
    assert (out / "summary.json").stat().st_mtime - stopped_at >= 2.0  # not before the timeout
    _, positions, _ = trajectory(out)
    np.testing.assert_array_equal(positions, reference(spec).p[: k + 1])
