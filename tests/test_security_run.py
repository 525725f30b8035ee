"""``formation run --secure``: a rogue client cannot steer, forge or eavesdrop.

The run starts its own router with per-run credentials and the access-control policy of
:mod:`transport.security`. A rogue client (:mod:`tests.security_support`) then tries, during the
whole run, (1) to connect without credentials or with a wrong password, and (2) with the valid
credentials of agent 4 (read from agent 4's ``--credentials`` file, as a thief would): to publish
commands for agent 3 for every tick, to forge agent 2's position (its own queryable on agent 2's
key, and forged truths on agent 2's feed), to end the run (a forged ``control`` message) and to
read the truth feed. Every attempt must be refused: the trajectory equals the reference
simulator's (what an undisturbed lockstep run produces, to rounding), nobody counted a rejected
message (nothing even arrived), the rogue's subscribers received nothing and its queryable was
never asked.
"""

from __future__ import annotations

import json
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.distributed_support import (
    cmdline,
    find_child,
    formation,
    new_run_id,
    reference,
    stop,
    summary,
    trajectory,
    write_spec,
)
from tests.security_support import attack
from tests.worker_ports import worker_ports
from transport.keys import KeySpace
from transport.processes import children, free_port, wait_gone

pytestmark = pytest.mark.slow

PORTS = worker_ports(22400, 22999)
TICKS = 900


def flag_value(pid: int, flag: str) -> str:
    args = cmdline(pid)
    return args[args.index(flag) + 1]


def test_rogue_client_is_refused_everything(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=TICKS, noise={"position_sigma": 0.01})
    out = tmp_path / "out"
    run_id = new_run_id("secure")
    port = free_port(within=PORTS)
    endpoint = f"tcp/127.0.0.1:{port}"
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--secure", "--port", str(port),
                                     "--run-id", run_id, "--no-record", "--quiet"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        agent4 = find_child(run.pid, "--id", "4")
        secret = Path(flag_value(agent4, "--credentials"))
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
        assert stat.S_IMODE(secret.parent.stat().st_mode) == 0o700
        assert stat.S_IMODE(secret.parent.parent.stat().st_mode) == 0o700
        stolen = json.loads(secret.read_text())
        assert stolen["user"] == "agent-4"
        router_pid = find_child(run.pid, "router")
        assert "--security-config" in cmdline(router_pid)
        assert all("password" not in " ".join(cmdline(p)) for p in children(run.pid))  # no secret on a command line
        kids = children(run.pid)
        # (2) agent 4's credentials get in, (1) while none, or a wrong password, do not
        result = attack(endpoint, KeySpace(run_id), stolen, lambda: run.poll() is None, ids=(1, 2, 3, 4),
                        ticks=TICKS, command_for=3, forge=2)
        _, err = run.communicate(timeout=60)
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert result.attempts > 1000
    assert result.received == []  # no truth, no command reached the rogue
    assert result.asked == []  # nobody asked the forged queryable
    _, p, _ = trajectory(out)
    ref = reference(spec)
    assert p.shape == ref.p.shape
    assert float(np.max(np.abs(p - ref.p))) < 1e-9
    s = summary(out)
    assert s["completed"] is True
    assert s["rejected_messages"] == {"coordinator": 0, "agent-1": 0, "agent-2": 0, "agent-3": 0, "agent-4": 0}
    assert not secret.exists()  # the run's secrets are removed at the end
    assert not secret.parent.exists()
    assert not wait_gone(kids, 5.0)


def test_secure_needs_the_runs_own_router(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    done = subprocess.run(formation("run", str(spec), "--out", str(tmp_path / "o"), "--secure", "--connect",
                                    "tcp/127.0.0.1:22999"), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr == ("formation: error: --secure: the run's credentials are made for its own router; "
                           "drop --connect\n")
    assert not (tmp_path / "o").exists()


def test_secure_run_over_tls_reproduces_the_reference(tmp_path: Path) -> None:
    from tests.test_security_acl import make_certificates

    tls = make_certificates(tmp_path)
    spec = write_spec(tmp_path, "rectangle_2d", ticks=300)
    out = tmp_path / "out"
    port = str(free_port(within=PORTS))
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--secure", "--port", port,
                                     "--tls-ca", str(tls.ca_certificate), "--tls-certificate",
                                     str(tls.router_certificate), "--tls-key", str(tls.router_private_key),
                                     "--run-id", new_run_id("tls"), "--no-record", "--quiet"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        router_pid = find_child(run.pid, "router")
        listen = flag_value(router_pid, "--listen")
        _, err = run.communicate(timeout=90)
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert listen.startswith("tls/")
    _, p, _ = trajectory(out)
    assert float(np.max(np.abs(p - reference(spec).p))) < 1e-9


def test_tls_flags_need_secure_and_all_three_files(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=10)
    ca = tmp_path / "ca.pem"
    ca.write_text("")
    cases = [
        (["--tls-ca", str(ca)], "formation: error: --tls-ca/--tls-certificate/--tls-key: only with --secure\n"),
        (["--secure", "--tls-ca", str(ca)],
         "formation: error: --tls-certificate: expected a PEM file, got nothing (TLS needs all three files)\n"),
        (["--secure", "--tls-ca", str(tmp_path / "no.pem"), "--tls-certificate", str(ca), "--tls-key", str(ca)],
         f"formation: error: --tls-ca: expected a PEM file, got {tmp_path / 'no.pem'}\n"),
    ]
    for flags, message in cases:
        done = subprocess.run(formation("run", str(spec), "--out", str(tmp_path / "o"), *flags), capture_output=True,
                              text=True, timeout=60)
        assert (done.returncode, done.stderr) == (2, message)
        assert not (tmp_path / "o").exists()
