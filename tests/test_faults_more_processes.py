"""More process faults (beyond ``test_faults_processes.py``), with recordings on.

* an agent SIGKILLed during a recorded ``formation run``: exit 3 naming agent and tick, no
  orphan, and the recording that was written still passes ``rerun rrd verify``;
* the coordinator SIGKILLed under ``formation run``: the agents leave, the launcher says what
  happened and exits non-zero, no orphan, whatever recording exists still verifies;
* an agent frozen (SIGSTOP) with ``on_agent_loss = "freeze"``: detected through the 1 s lease,
  the run completes with that agent frozen, and the stopped process is cleaned up;
* the router SIGKILLed and restarted on the same port during a real-time run: every process
  reconnects and the run carries on to the end.

Ports 22400-22999 (this file's range). Expected trajectories come from the reference simulator.
"""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from recording.verify import verify_recording
from tests.distributed_support import (
    TruthWatcher,
    assert_equals_frozen_reference,
    find_child,
    kill_quietly,
    new_run_id,
    reference,
    run_on_restartable_router,
    summary,
    trajectory,
    wait_checkpoint,
    watched_run,
    write_spec,
)
from tests.worker_ports import worker_ports
from transport.processes import alive, descendants, wait_gone

pytestmark = pytest.mark.slow

PORTS = worker_ports(22400, 22999)
LONG = 20_000  # ticks: the run is always cut short


def recordings(out: Path) -> list[Path]:
    """The recording files in a run directory (the recorder writes one; nothing else may)."""
    return sorted(p for p in out.rglob("*.rrd"))


def entities(path: Path) -> set[str]:
    """The entity paths of the (single) recording in an ``.rrd`` file."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)
    recording = reader.recordings()[0]
    return {str(chunk.entity_path) for chunk in reader.stream(store=recording)}


def test_sigkilled_agent_in_a_recorded_run_leaves_a_valid_recording(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("krec")
    with watched_run(spec, out, run_id, ports=PORTS) as (run, watcher):
        victim = find_child(run.pid, "--id", "3")
        watcher.wait_tick(100)
        kids = descendants(run.pid)
        kill_quietly(victim)
        _, err = run.communicate(timeout=90)
    assert run.returncode == 3, err
    assert re.search(r"^formation: error: agent 3 lost at tick (\d+) \(on_agent_loss = 'abort'\)$", err, re.M), err
    assert not wait_gone(kids, 5.0)
    files = recordings(out)
    # one recording, by the recorder; agent 3's view is in it up to its last telemetry batch
    assert files == [out / "recording.rrd"]
    assert "/world/agents/3/view" in entities(out / "recording.rrd")
    for path in files:
        verify_recording(path)  # raises RunError when `rerun rrd verify` fails
    s = summary(out)
    _, p, _ = trajectory(out)
    assert p.shape[0] == s["ticks"] + 1
    np.testing.assert_array_equal(p, reference(spec).p[: s["ticks"] + 1])  # bit for bit


def test_sigkilled_coordinator_under_run_stops_everything_with_a_message(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("kcoord")
    with watched_run(spec, out, run_id, ports=PORTS) as (run, watcher):
        coordinator = find_child(run.pid, "coordinator")
        find_child(run.pid, "--id", "4")
        watcher.wait_tick(100)
        on_disk = wait_checkpoint(out, run, ticks=100)  # (appended to trajectory.stream every 0.25 s)
        kids = descendants(run.pid)
        killed_at = time.monotonic()
        kill_quietly(coordinator)
        _, err = run.communicate(timeout=60)
        elapsed = time.monotonic() - killed_at
    assert run.returncode == 128 + signal.SIGKILL
    # the agents notice (liveliness) and leave after a 2 s grace, the launcher stops what is left
    # after 4 s more; generous for a loaded machine, the bound only rules out waiting for a timeout
    assert elapsed < 20.0
    assert re.search(r"^formation: error: the coordinator \(pid \d+\) was killed by SIGKILL; the outputs so far "
                     r"\(the last checkpoint\) are in ", err, re.M), err
    assert not wait_gone(kids, 5.0)
    # the recorder closes its file when the coordinator is lost (or the run salvages it)
    assert recordings(out) == [out / "recording.rrd"]
    verify_recording(out / "recording.rrd")
    # what the coordinator had appended to trajectory.stream, made trajectory.npz by the launcher,
    # is a prefix of the reference; it holds at least what was on disk before the kill
    t, p, _ = trajectory(out)
    assert p.shape[0] >= on_disk + 1  # ticks 0..K
    assert not (out / "trajectory.stream").exists()
    ref = reference(spec)
    np.testing.assert_array_equal(t, ref.t[: p.shape[0]])
    np.testing.assert_array_equal(p, ref.p[: p.shape[0]])
    assert not (out / "summary.json").exists()  # the coordinator died before it could write one


def test_frozen_agent_with_freeze_policy_completes_and_is_cleaned_up(tmp_path: Path) -> None:
    ticks = 900
    spec = write_spec(tmp_path, "rectangle_2d", ticks=ticks, run={"on_agent_loss": "freeze"})
    out = tmp_path / "out"
    run_id = new_run_id("sfreeze")
    with watched_run(spec, out, run_id, "--no-record", ports=PORTS) as (run, watcher):
        victim = -1
        try:
            victim = find_child(run.pid, "--id", "4")
            watcher.wait_tick(100)
            kids = descendants(run.pid)
            kill_quietly(victim, signal.SIGSTOP)
            stopped_at = time.monotonic()
            _, err = run.communicate(timeout=120)
        finally:
            kill_quietly(victim, signal.SIGCONT)
    assert run.returncode == 0, err
    assert re.search(r"agent 4 lost at tick \d+ \(on_agent_loss = 'freeze'\); frozen in place", err), err
    s = summary(out)
    assert (s["completed"], s["ticks"]) == (True, ticks)
    k = s["lost_agents"]["4"]
    assert 100 <= k < ticks
    _, p, ids = trajectory(out)
    row = list(ids).index(4)
    assert np.all(p[k:, row] == p[k, row])
    np.testing.assert_array_equal(p[: k + 1], reference(spec).p[: k + 1])  # bit for bit up to the loss
    # and after it, the reference with agent 4 frozen from k (its neighbours hold their last reading)
    print(f"lost at tick {k}; neighbours silent from {assert_equals_frozen_reference(spec, out, 4)}")
    assert time.monotonic() - stopped_at < 60  # a lost frozen agent does not hold the run: 900 ticks take ~3 s
    assert not wait_gone(kids, 5.0)  # the stopped agent too (SIGTERM + SIGCONT by the launcher)
    assert not alive(victim)


def test_router_restart_during_a_realtime_run_carries_on(tmp_path: Path) -> None:
    seconds, dt = 8.0, 0.02
    # gentle gains and a speed limit: real-time control on stale data (an outage, a loaded
    # machine) must not be what makes the run fail (the paper's gains go unstable with delay)
    spec = write_spec(tmp_path, "rectangle_2d", ticks=1, run={"mode": "realtime", "dt": dt, "duration": seconds},
                      control={"shape_gain": 0.05, "orientation_gain": 0.05, "max_speed": 0.5})
    out = tmp_path / "out"
    run_id = new_run_id("rrestart")
    with run_on_restartable_router(spec, out, run_id, "--no-record", ports=PORTS) as (run, rtr):
        find_child(run.pid, "--id", "4")
        watcher = TruthWatcher(rtr.endpoint, run_id)
        try:
            watcher.wait_tick(100, timeout=60)
        finally:
            watcher.close()
        kids = descendants(run.pid)
        rtr.kill()
        time.sleep(1.0)  # the fault itself: the router is down for a second
        rtr.restart()
        _, err = run.communicate(timeout=60)
    assert run.returncode == 0, err
    s = summary(out)
    assert (s["completed"], s["status"], s["ticks"]) == (True, "completed", round(seconds / dt))
    assert s["lost_agents"] == {}
    for i in (1, 2, 3, 4):  # every agent reported at the end: each one reconnected
        assert s["rejected_messages"][f"agent-{i}"] is not None
        # the outage was felt: no truth reached the agent and no command the coordinator for 1 s = 50
        # periods, so the actuators kept their last commands (>= 10: generous, whatever the reconnection took)
        assert s["agents"][str(i)]["stale_commands"] >= 10
    assert not wait_gone(kids, 5.0)
