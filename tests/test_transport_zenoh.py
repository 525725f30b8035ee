"""Real Zenoh sessions on loopback: the router command, liveliness, the waker, CLI errors."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.distributed_support import PORT_RANGE, formation, new_run_id, router, stop, wait_port, write_spec
from transport.liveliness import watch_tokens
from transport.processes import free_port
from transport.session import client_options, open_session

HOLDER = textwrap.dedent("""
    import sys, time
    from transport.liveliness import declare_token
    from transport.session import client_options, open_session
    with open_session(client_options([sys.argv[1]], None)) as s:
        token = declare_token(s, sys.argv[2])
        print("up", flush=True)
        time.sleep(60)
""")


def _token_holder(endpoint: str, key: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, endpoint, key], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline() == "up\n"
    return proc


@pytest.mark.parametrize(("signum", "within_s"), [(signal.SIGKILL, 1.0), (signal.SIGSTOP, 2.5)])
def test_liveliness_notices_a_killed_or_frozen_process(signum: int, within_s: float) -> None:
    """SIGKILL: the link closes, seen at once; SIGSTOP: the 1 s lease expires (Zenoh's default is 10 s).

    A token's arrival may be reported more than once (the subscriber's history and the live
    declaration can both deliver it); what counts is the first report that it is gone.
    """
    key = f"formation/{new_run_id('live')}/alive/agent/1"
    seen: list[tuple[str, bool, float]] = []
    with router() as endpoint, open_session(client_options([endpoint], None)) as s:
        changes: queue.SimpleQueue[tuple[str, bool, float]] = queue.SimpleQueue()
        watch_tokens(s, key, lambda k, alive: changes.put((k, alive, time.monotonic())))
        holder = _token_holder(endpoint, key)
        try:
            seen.append(changes.get(timeout=10))
            sent = time.monotonic()
            holder.send_signal(signum)
            while seen[-1][1]:
                seen.append(changes.get(timeout=15))
        finally:
            holder.kill()
            holder.wait()
            if holder.stdout:
                holder.stdout.close()
    events = [(k == key, alive, round(at - sent, 3)) for k, alive, at in seen]
    assert all(same_key for same_key, _, _ in events), events
    assert events[-1][2] < within_s, events


def test_router_runs_until_sigterm_and_exits_0() -> None:
    port = free_port(within=PORT_RANGE)
    proc = subprocess.Popen(formation("router", "--listen", f"tcp/127.0.0.1:{port}"), stderr=subprocess.PIPE, text=True)
    try:
        wait_port(port, proc)  # it listens: its handlers were installed before it opened the session
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        stop(proc)
    assert proc.returncode == 0
    assert err.startswith(f"formation router: listening on tcp/127.0.0.1:{port} (zid ")


def test_router_on_a_busy_port_is_a_one_line_error() -> None:
    with router() as endpoint:
        done = subprocess.run(formation("router", "--listen", endpoint), capture_output=True, text=True, timeout=30,
                              check=False)
    assert done.returncode == 4
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"formation: error: cannot open a Zenoh router session on {endpoint}: ")
    assert "Address already in use" in lines[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["agent", "{spec}", "--id", "9"], r"--id: agent 9 is not in {spec} \(ids: 1, 2, 3, 4\)"),
        (["agent", "{spec}", "--id", "1", "--run-id", "a/b"], r"--run-id: expected 1-64 characters .*got 'a/b'"),
        (["agent", "{spec}", "--id", "1", "--connect", "nowhere"],
         r"--connect: expected an endpoint like tcp/127\.0\.0\.1:7447, got 'nowhere'"),
        (["coordinator", "{spec}", "--out", "{tmp}/o", "--wait-agents", "0"],
         r"--wait-agents: expected a number > 0, got 0"),
        (["run", "{spec}", "--out", "{tmp}/o", "--port", "70000"],
         r"--port: expected a TCP port in \[1, 65535\], got 70000"),
        (["run", "{tmp}/missing.toml", "--out", "{tmp}/o"], r"{tmp}/missing\.toml: no such file"),
    ],
)
def test_bad_command_lines_fail_before_anything_starts(tmp_path: Path, args: list[str], message: str,
                                                      cli: Callable[..., tuple[int, str, str]]) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    fill = {"spec": str(spec), "tmp": str(tmp_path)}
    code, _out, err = cli(*(a.format(**fill) for a in args))
    assert code == 2
    assert re.fullmatch(f"formation: error: {message.format(**fill)}\n", err), err
    assert not (tmp_path / "o").exists()


def test_coordinator_without_agents_gives_up_naming_them(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    run_id = new_run_id("noagents")
    with router() as endpoint:
        done = subprocess.run(formation("coordinator", str(spec), "--out", str(tmp_path / "o"), "--connect", endpoint,
                                        "--run-id", run_id, "--wait-agents", "1", "--no-record"),
                              capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 4
    assert done.stderr == (f"formation: error: agents 1, 2, 3, 4 of run '{run_id}' not up within 1 s "
                           "(started with the same --run-id and router?)\n")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_agent_without_coordinator_exits_non_zero(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    run_id = new_run_id("nocoord")
    with router() as endpoint:
        done = subprocess.run(formation("agent", str(spec), "--id", "1", "--connect", endpoint, "--run-id", run_id,
                                        "--wait-coordinator", "2", "--no-record"),
                              capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 4
    assert done.stderr == f"formation: error: agent 1: no coordinator for run '{run_id}' within 2 s\n"


def test_an_agent_returns_only_once_its_truth_thread_has_ended(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """In process (a real session on a real router): ``formation agent`` returns only after its
    truth thread has ended. A thread still inside Zenoh while the interpreter finalises is unwound
    by force and the process aborts: exit -6, "FATAL: exception not rethrown" (seen under 2 CPU
    hogs, where the thread is slow to get the CPU once the session is closed). The thread is made
    slow here (0.5 s after it leaves the channel): without the join it is still alive at the return."""
    import threading

    from agents.process import AgentProcess
    from formation.cli import main

    read = AgentProcess._read_truths

    def slow(self: AgentProcess, subscriber: object) -> None:
        read(self, subscriber)
        time.sleep(0.5)

    monkeypatch.setattr(AgentProcess, "_read_truths", slow)
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    with router() as endpoint:
        code = main(["agent", str(spec), "--id", "1", "--connect", endpoint, "--run-id", new_run_id("join"),
                     "--wait-coordinator", "0.3", "--no-record"])
    assert code == 4
    assert "no coordinator for run" in capsys.readouterr().err
    assert [t.name for t in threading.enumerate() if t.name == "truths"] == []
