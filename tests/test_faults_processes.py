"""Process faults: a SIGKILLed agent, an interrupted run, a dead coordinator, a frozen agent.

Every test runs real processes on loopback and checks the exit code, the one-line message, the
outputs written so far (against the reference simulator's prefix) and that no child survives.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tests.distributed_support import (
    TruthWatcher,
    alive,
    assert_equals_frozen_reference,
    cmdline,
    descendants,
    find_child,
    formation,
    kill_quietly,
    new_run_id,
    process_state,
    reference,
    router,
    stop,
    summary,
    trajectory,
    wait_checkpoint,
    wait_gone,
    watched_run,
    write_spec,
)
from transport.processes import ephemeral_ports

pytestmark = pytest.mark.slow

LONG = 20_000  # ticks: far more than any test waits for (the run is always cut short)


def assert_prefix_of_reference(spec: Path, out: Path, ticks: int) -> None:
    """The outputs written so far hold exactly ticks 0..``ticks`` of the reference trajectory."""
    t, p, _ = trajectory(out)
    assert p.shape[0] == ticks + 1
    ref = reference(spec)
    np.testing.assert_array_equal(p, ref.p[: ticks + 1])  # bit for bit (tests/test_distributed_lockstep.py)
    np.testing.assert_array_equal(t, ref.t[: ticks + 1])


def test_sigkilled_agent_aborts_with_exit_3_naming_agent_and_tick(tmp_path: Path) -> None:
    """Once failed in a local run without a message (the first assertion had none): every
    assertion now shows the timeline of the test, the run's exit code and output, the children
    and their state, and the summary, so that a failure says what happened."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("kill")
    events: list[str] = []
    t0 = time.monotonic()

    def note(what: str) -> None:
        events.append(f"{time.monotonic() - t0:7.3f} s  {what}")

    err = out_text = ""
    with watched_run(spec, out, run_id, "--no-record") as (run, watcher):
        note(f"run started, pid {run.pid}")
        victim = find_child(run.pid, "--id", "3")
        note(f"agent 3 is pid {victim}")
        note(f"truth of tick {watcher.wait_tick(100)} seen")
        kids = descendants(run.pid)
        note("children: " + ", ".join(f"{k} {' '.join(cmdline(k)[3:5])} ({process_state(k)})" for k in kids))
        kill_quietly(victim)
        killed_at = time.monotonic()
        note("agent 3 SIGKILLed")
        out_text, err = run.communicate(timeout=60)
        note(f"run exited with {run.returncode}")
    elapsed = time.monotonic() - killed_at
    left = wait_gone(kids, 5.0)
    note(f"children left after 5 s: {[(k, process_state(k)) for k in left]}")
    s = summary(out) if (out / "summary.json").exists() else None

    def context() -> str:
        return "\n".join(["timeline:", *events, f"exit code {run.returncode}; stderr:", err, "stdout:", out_text,
                          f"summary: {s}"])

    assert run.returncode == 3, context()
    lines = err.strip().splitlines()
    assert len(lines) == 1, context()
    m = re.fullmatch(r"formation: error: agent 3 lost at tick (\d+) \(on_agent_loss = 'abort'\)", lines[0])
    assert m, context()
    tick = int(m.group(1))
    assert tick >= 100, context()
    # liveliness sees a SIGKILL in milliseconds; what takes time is the end: the coordinator waits
    # up to 3 s for the others' reports, the launcher up to 4 s for the agents to leave. The
    # alternative to liveliness would be the tick timeout (30 s, and exit 4, not 3)
    assert elapsed < 25.0, context()
    assert s is not None, context()
    assert (s["status"], s["completed"], s["ticks"]) == ("agent-lost", False, tick), context()
    assert s["error"] == lines[0].removeprefix("formation: error: "), context()
    assert_prefix_of_reference(spec, out, tick)
    assert not left, context()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_stops_every_child_keeps_outputs_and_names_the_signal(tmp_path: Path, signum: int) -> None:
    """Ctrl-C (SIGINT) or a SIGTERM (a service manager, ``docker stop``): exit 128 + the signal,
    with a line that names the signal that arrived."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("int")
    with watched_run(spec, out, run_id, "--no-record") as (run, watcher):
        find_child(run.pid, "--id", "4")
        watcher.wait_tick(50)
        kids = descendants(run.pid)
        assert len(kids) == 6  # coordinator + `formation agents` + its 4 agents (the router is the test's)
        run.send_signal(signum)
        _, err = run.communicate(timeout=60)
    name = signal.Signals(signum).name
    assert run.returncode == 128 + signum, err
    m = re.search(rf"^formation: interrupted by {name} at tick (\d+); outputs written to (.+)$", err, re.M)
    assert m, err
    assert m.group(2) == str(out)
    assert not wait_gone(kids, 5.0)
    s = summary(out)
    assert (s["status"], s["completed"]) == ("interrupted", False)
    assert s["error"] == f"interrupted by {name} at tick {s['ticks']}"
    assert s["ticks"] == int(m.group(1)) >= 50
    assert_prefix_of_reference(spec, out, s["ticks"])


def test_run_started_router_is_stopped_too(tmp_path: Path) -> None:
    """Without --connect the launcher's own router is a child: it must go as well. Without --port
    its port is drawn from the default range 28000-32767 (--help, docs/distributed.md), outside the
    kernel's ephemeral range (which outgoing connections draw from)."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--no-record",
                                     "--quiet", "--run-id", new_run_id("own")),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        router_pid = find_child(run.pid, "router")
        find_child(run.pid, "--id", "4")
        kids = descendants(run.pid)
        args = cmdline(router_pid)
        port = int(args[args.index("--listen") + 1].rsplit(":", 1)[1])
        wait_checkpoint(out, run)  # the run is under way: its router really serves that port
        run.send_signal(signal.SIGINT)
        run.communicate(timeout=60)
    finally:
        stop(run)
    assert run.returncode == 130
    assert router_pid in kids
    assert not wait_gone(kids, 5.0)
    assert 28000 <= port <= 32767
    ephemeral = ephemeral_ports() or (32768, 60999)
    assert not ephemeral[0] <= port <= ephemeral[1]
    assert summary(out)["ticks"] >= 1


def test_default_router_port_range_and_its_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    """The range is used where it lies outside the ephemeral one; where the machine's ephemeral
    range covers it, a port the kernel picks (the only choice that cannot be raced there)."""
    from transport import processes

    monkeypatch.delenv(processes.ROUTER_PORTS_ENV, raising=False)  # (the suite sets it per worker)
    assert processes.ROUTER_PORTS == (28000, 32767)
    monkeypatch.setattr(processes, "ephemeral_ports", lambda: (32768, 60999))  # Linux's default
    assert all(28000 <= processes.router_port() <= 32767 for _ in range(20))
    monkeypatch.setattr(processes, "ephemeral_ports", lambda: (1024, 65535))  # covers the range
    picked = [processes.router_port() for _ in range(20)]
    assert all(1024 <= p <= 65535 for p in picked)
    assert any(not 28000 <= p <= 32767 for p in picked)  # the kernel's choice, not the range


def test_the_router_port_range_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from transport import processes

    monkeypatch.setattr(processes, "ephemeral_ports", lambda: (32768, 60999))
    monkeypatch.setenv(processes.ROUTER_PORTS_ENV, "29000-29009")
    assert processes.router_ports() == (29000, 29009)
    assert all(29000 <= processes.router_port() <= 29009 for _ in range(20))


@pytest.mark.parametrize("value", ["29000", "a-b", "29010-29000", "0-10", "1-70000"])
def test_a_bad_router_port_range_names_the_variable_and_what_it_expects(monkeypatch: pytest.MonkeyPatch,
                                                                        value: str) -> None:
    from formation.errors import UsageError
    from transport import processes

    monkeypatch.setenv(processes.ROUTER_PORTS_ENV, value)
    with pytest.raises(UsageError) as err:
        processes.router_ports()
    assert str(err.value) == (f"FORMATION_ROUTER_PORTS: expected LOW-HIGH with 1 <= LOW <= HIGH <= 65535, "
                              f"got {value!r}")


def test_a_bad_router_port_range_stops_formation_run_before_any_process(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    env = {**os.environ, "FORMATION_ROUTER_PORTS": "29010-29000"}
    done = subprocess.run(formation("run", str(spec), "--out", str(tmp_path / "out"), "--no-record", "--quiet"),
                          capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "formation: error: FORMATION_ROUTER_PORTS: expected LOW-HIGH with 1 <= LOW <= HIGH <= 65535, got '29010-29000'"]
    assert not (tmp_path / "out").exists()


def test_taken_port_for_the_own_router_is_a_one_line_error_before_any_process(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    run_id = new_run_id("busy")
    with router() as endpoint:  # another router holds the port
        port = endpoint.rsplit(":", 1)[1]
        run = subprocess.Popen(formation("run", str(spec), "--out", str(tmp_path / "out"), "--port", port,
                                         "--no-record", "--quiet", "--run-id", run_id),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started: set[int] = set()
        while run.poll() is None:
            started |= set(descendants(run.pid))
            time.sleep(0.005)
        _, err = run.communicate(timeout=60)
    assert run.returncode == 4
    assert err == f"formation: error: --port: port {port} on 127.0.0.1 is already in use\n"
    assert started == set()  # no child, not even the router
    assert not (tmp_path / "out").exists()


def test_dead_coordinator_makes_agents_exit_within_seconds(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    run_id = new_run_id("coord")
    with router() as endpoint:
        common = ["--connect", endpoint, "--run-id", run_id, "--no-record"]
        agents = [subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common),
                                   stderr=subprocess.PIPE, text=True) for i in (1, 2, 3, 4)]
        coordinator = subprocess.Popen(formation("coordinator", str(spec), "--out", str(tmp_path / "out"), "--quiet",
                                                 *common), stderr=subprocess.PIPE, text=True)
        watcher = TruthWatcher(endpoint, run_id)
        try:
            watcher.wait_tick(50)
            coordinator.kill()
            killed_at = time.monotonic()
            errors = [a.communicate(timeout=30)[1] for a in agents]
            elapsed = time.monotonic() - killed_at
        finally:
            watcher.close()
            for p in [*agents, coordinator]:
                stop(p)
                if p.stderr:
                    p.stderr.close()
    # they give the coordinator 2 s to come back, then leave; the bound (generous for a loaded
    # machine) rules out an agent that stays until --wait-coordinator (60 s) or for good
    assert elapsed < 15.0
    assert [a.returncode for a in agents] == [4, 4, 4, 4]
    for i, err in zip((1, 2, 3, 4), errors, strict=True):
        assert re.fullmatch(rf"formation: error: agent {i}: the coordinator of run '{run_id}' was lost at tick "
                            r"\d+; stopping\n", err), err


@pytest.mark.parametrize("who", ["coordinator", "agent"])
def test_sigterm_on_coordinator_or_agent_exits_143_and_keeps_the_outputs(tmp_path: Path, who: str) -> None:
    """``formation coordinator`` and ``formation agent`` started by hand (as under Compose or a
    service manager) exit 128 + 15 on SIGTERM. The coordinator names the signal and writes its
    outputs, an exact prefix of the reference; a SIGTERMed agent is a lost agent to the coordinator
    (exit 3), whose outputs are kept all the same."""
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id(f"term-{who}")
    with router() as endpoint:
        common = ["--connect", endpoint, "--run-id", run_id, "--no-record"]
        agents = [subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common),
                                   stderr=subprocess.PIPE, text=True) for i in (1, 2, 3, 4)]
        coordinator = subprocess.Popen(formation("coordinator", str(spec), "--out", str(out), "--quiet", *common),
                                       stderr=subprocess.PIPE, text=True)
        watcher = TruthWatcher(endpoint, run_id)
        try:
            watcher.wait_tick(50)
            victim = coordinator if who == "coordinator" else agents[2]
            victim.send_signal(signal.SIGTERM)
            errors = {p.pid: p.communicate(timeout=60)[1] for p in [coordinator, *agents]}
        finally:
            watcher.close()
            for p in [*agents, coordinator]:
                stop(p)
    assert victim.returncode == 128 + signal.SIGTERM, errors[victim.pid]
    s = summary(out)
    if who == "coordinator":
        assert errors[coordinator.pid] == (f"formation: interrupted by SIGTERM at tick {s['ticks']}; "
                                           f"outputs written to {out}\n")
        assert (s["status"], s["error"]) == ("interrupted", f"interrupted by SIGTERM at tick {s['ticks']}")
    else:
        assert coordinator.returncode == 3, errors[coordinator.pid]
        assert s["status"] == "agent-lost"
        assert errors[coordinator.pid].endswith(f"formation: error: {s['error']}\n"), errors[coordinator.pid]
        assert s["error"].startswith("agent 3 lost at tick ")
    assert s["ticks"] >= 50
    assert_prefix_of_reference(spec, out, s["ticks"])


def test_tick0_checkpoint_is_on_disk_before_the_first_truth(tmp_path: Path) -> None:
    """The coordinator is SIGKILLed from the callback that receives its first truth (tick 0),
    microseconds after it was put: ``trajectory.npz`` must already hold tick 0, and whatever it
    holds must be exactly the reference's first rows. A checkpoint that came only after tick 0 (or
    after the first 2 s) would not be there."""
    import zenoh

    from transport.keys import KeySpace
    from transport.session import client_options, open_session

    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("tick0")
    with router() as endpoint:
        common = ["--connect", endpoint, "--run-id", run_id, "--no-record"]
        coordinator = subprocess.Popen(formation("coordinator", str(spec), "--out", str(out), "--quiet", *common),
                                       stderr=subprocess.PIPE, text=True)
        session = open_session(client_options([endpoint], None))
        killed: list[float] = []

        def on_truth(_sample: zenoh.Sample) -> None:
            if not killed:
                os.kill(coordinator.pid, signal.SIGKILL)
                killed.append(time.monotonic())

        session.declare_subscriber(KeySpace(run_id).truth(1), on_truth)
        agents = [subprocess.Popen(formation("agent", str(spec), "--id", str(i), *common),
                                   stderr=subprocess.PIPE, text=True) for i in (1, 2, 3, 4)]
        try:
            coordinator.communicate(timeout=120)  # (bounds only a run that never starts)
        finally:
            session.close()  # type: ignore[no-untyped-call]
            for proc in [*agents, coordinator]:
                stop(proc)
                if proc.stderr:
                    proc.stderr.close()
    assert killed, "no truth seen"
    assert coordinator.returncode == -signal.SIGKILL
    t, p, _ = trajectory(out)
    assert p.shape[0] >= 1
    ref = reference(spec)
    np.testing.assert_array_equal(p, ref.p[: p.shape[0]])  # bit for bit (the reference's contract)
    np.testing.assert_array_equal(t, ref.t[: t.shape[0]])


def test_freeze_policy_keeps_going_with_the_lost_agent_frozen(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=600, run={"on_agent_loss": "freeze"})
    out = tmp_path / "out"
    run_id = new_run_id("freeze")
    with watched_run(spec, out, run_id, "--no-record") as (run, watcher):
        victim = find_child(run.pid, "--id", "4")
        watcher.wait_tick(100)
        kill_quietly(victim)
        _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    assert re.search(r"agent 4 lost at tick \d+ \(on_agent_loss = 'freeze'\); frozen in place", err), err
    s = summary(out)
    assert (s["completed"], s["ticks"]) == (True, 600)
    k = s["lost_agents"]["4"]
    assert 100 <= k < 600
    _, p, ids = trajectory(out)
    row = list(ids).index(4)
    assert np.all(p[k:, row] == p[k, row])  # frozen from the tick it was lost
    assert float(np.max(np.abs(p[k:, 0] - p[k, 0]))) > 0  # the others keep moving
    # ... exactly as the reference with agent 4 frozen from tick k and its neighbours holding
    # their last reading of it
    print(f"lost at tick {k}; neighbours silent from {assert_equals_frozen_reference(spec, out, 4)}")
    assert s["rejected_messages"]["agent-4"] is None  # no report from a dead process
    assert not alive(victim)


def test_frozen_agent_process_is_detected_through_the_short_lease(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=LONG)
    out = tmp_path / "out"
    run_id = new_run_id("stop")
    with watched_run(spec, out, run_id, "--no-record") as (run, watcher):
        victim = -1
        try:
            victim = find_child(run.pid, "--id", "2")
            watcher.wait_tick(50)
            kill_quietly(victim, signal.SIGSTOP)
            stopped_at = time.time()
            _, err = run.communicate(timeout=60)
        finally:
            kill_quietly(victim, signal.SIGCONT)
    assert run.returncode == 3
    assert re.fullmatch(r"formation: error: agent 2 lost at tick \d+ \(on_agent_loss = 'abort'\)\n", err), err
    detected = (out / "summary.json").stat().st_mtime - stopped_at  # the coordinator wrote it on detection
    # The bound tells the run's 1 s lease from Zenoh's default 10 s one, with room for a loaded
    # machine: the 1 s lease notices in about 0.75 s, confirms in 0.3 s, then the coordinator waits
    # for the other agents' reports (at most 3 s): about 4 s. The 10 s lease alone would take about
    # 7.5 s to notice, 10.8 s with the rest. (6 s was exceeded once, under two CPU hogs and a suite.)
    found = summary(out)
    assert detected < 9.0, (f"detected {detected:.2f} s after SIGSTOP; load {os.getloadavg()}; "
                            f"status {found.get('status')}, lost {found.get('lost_agents')}, stderr {err!r}")
    assert not wait_gone([victim], 5.0)
