"""``formation agents``: agents forked from one pre-imported parent; none outlives it.

Real processes on loopback: the parent (`formation agents`), its forked agents (named
``agent-N``), a real router, and for a full run a real coordinator. What is checked is the
operating system's view (``/proc``): every agent its own process with its own session, and none
left once the parent is gone, whether the run succeeded, the agents failed, the parent was
interrupted (SIGINT, as Ctrl-C) or SIGKILLed (it cannot clean up: the kernel's parent-death
signal must).
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.distributed_support import (
    alive,
    children,
    formation,
    new_run_id,
    process_name,
    router,
    summary,
    wait_gone,
    write_spec,
)
from tests.worker_ports import worker_ports

PORTS = worker_ports(20000, 20399)  # this file's loopback range
#: Generous bounds for a loaded 2-core machine: they only stop a test that would hang.
START_S = 60.0
GONE_S = 15.0  # an agent told to stop leaves within a second or two; the parent SIGKILLs after 2 s


def forked_agents(parent: int, count: int) -> dict[str, int]:
    """Wait until ``parent`` has forked ``count`` children named ``agent-N``: name -> pid."""
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        found = {process_name(p): p for p in children(parent)}
        agents = {n: p for n, p in found.items() if n.startswith("agent-")}
        if len(agents) == count:
            return agents
        time.sleep(0.05)
    raise TimeoutError(f"{parent} did not fork {count} agents within {START_S:g} s")


def start_agents(spec: Path, endpoint: str, run_id: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(formation("agents", str(spec), "--connect", endpoint, "--run-id", run_id, *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, process_group=0)


def test_a_run_forks_one_process_per_agent_and_leaves_none(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=100)
    out = tmp_path / "out"
    run_id = new_run_id("fork")
    with router(PORTS) as endpoint:
        agents = start_agents(spec, endpoint, run_id, "--no-record")
        pids = forked_agents(agents.pid, 4)
        done = subprocess.run(formation("coordinator", str(spec), "--out", str(out), "--connect", endpoint,
                                        "--run-id", run_id, "--quiet"),
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        _, err = agents.communicate(timeout=60)
    assert agents.returncode == 0, err
    s = summary(out)
    assert {f"agent-{i}": s["processes"][f"agent-{i}"]["pid"] for i in (1, 2, 3, 4)} == pids
    assert {s["processes"][f"agent-{i}"]["ppid"] for i in (1, 2, 3, 4)} == {agents.pid}
    assert not [p for p in pids.values() if alive(p)]


def test_agents_that_fail_exit_with_their_code_and_leave_none(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=100)
    with router(PORTS) as endpoint:
        agents = start_agents(spec, endpoint, new_run_id("fork"), "--wait-coordinator", "1")  # no coordinator comes
        pids = forked_agents(agents.pid, 4)
        _, err = agents.communicate(timeout=60)
    assert agents.returncode == 4  # each agent's own code for "no coordinator"
    assert err.count("no coordinator for run") == 4
    assert not [p for p in pids.values() if alive(p)]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGKILL])
def test_no_agent_outlives_its_parent(tmp_path: Path, signum: int) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=100)
    with router(PORTS) as endpoint:
        agents = start_agents(spec, endpoint, new_run_id("fork"))
        pids = forked_agents(agents.pid, 4)
        stopped = pids["agent-2"]
        import os

        os.kill(stopped, signal.SIGSTOP)  # a frozen agent must go too
        agents.send_signal(signum)
        agents.communicate(timeout=60)
        left = wait_gone(list(pids.values()), GONE_S)
    assert left == []
    if signum == signal.SIGINT:
        assert agents.returncode == 128 + signal.SIGINT  # the first agent's code: interrupted


@pytest.mark.parametrize(("ids", "message"), [
    ("1,9", "formation: error: --ids: agent 9 is not in {spec} (ids: 1, 2, 3, 4)"),
    ("1,x", "formation: error: --ids: expected agent ids separated by commas (e.g. 1,2,3), got '1,x'"),
    ("2,2", "formation: error: --ids: an agent is named twice in '2,2'"),
])
def test_bad_ids_are_one_line_and_exit_2_before_any_fork(tmp_path: Path, ids: str, message: str) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    done = subprocess.run(formation("agents", str(spec), "--ids", ids, "--connect", "tcp/127.0.0.1:9"),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr == message.format(spec=spec) + "\n"
