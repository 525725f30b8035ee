"""``formation run --secure``: a rogue client cannot steer, forge or eavesdrop.

The run starts its own router with per-run credentials and the access-control policy of
:mod:`transport.security`. A rogue client then tries, during the whole run, (1) to connect
without credentials, and (2) with the valid credentials of agent 4 (read from agent 4's
``--credentials`` file, as a thief would): to publish commands for agent 3 for every tick, to
forge agent 2's position (its own queryable on agent 2's key, and forged truths on agent 2's
feed), to end the run (a forged ``control`` message) and to read the truth feed. Every attempt
must be refused: the trajectory equals the reference simulator's (what an undisturbed lockstep
run produces, to rounding), nobody counted a rejected message (nothing even arrived), the
rogue's subscribers received nothing and its queryable was never asked.
"""

from __future__ import annotations

import json
import stat
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.distributed_support import (
    children,
    cmdline,
    find_child,
    formation,
    new_run_id,
    reference,
    stop,
    summary,
    trajectory,
    wait_gone,
    write_spec,
)
from tests.distributed_support import free_port as shared_free_port
from transport.keys import KeySpace

pytestmark = pytest.mark.slow
zenoh = pytest.importorskip("zenoh")

PORTS = (57400, 57999)
TICKS = 900


def free_port() -> int:
    return shared_free_port(PORTS)


def config(endpoint: str, creds: dict[str, str] | None) -> Any:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if creds is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": creds["user"], "password": creds["password"]}))
    return c


def login_when_up(endpoint: str, creds: dict[str, str], timeout: float = 30.0) -> Any:
    """Open a session as soon as the run's router accepts it."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(config(endpoint, creds))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def flag_value(pid: int, flag: str) -> str:
    args = cmdline(pid)
    return args[args.index(flag) + 1]


def pack(doc: dict[str, Any]) -> bytes:
    data: bytes = msgpack.packb(doc)
    return data


def test_rogue_client_is_refused_everything(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, "rectangle_2d", ticks=TICKS, noise={"position_sigma": 0.01})
    out = tmp_path / "out"
    run_id = new_run_id("secure")
    keys = KeySpace(run_id)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--secure", "--port", str(port),
                                     "--run-id", run_id, "--no-record", "--quiet"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    received: list[str] = []
    asked: list[str] = []
    attempts = 0
    try:
        agent4 = find_child(run.pid, "--id", "4")
        secret = Path(flag_value(agent4, "--credentials"))
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
        assert stat.S_IMODE(secret.parent.stat().st_mode) == 0o700
        stolen = json.loads(secret.read_text())
        assert stolen["user"] == "agent-4"
        router_pid = find_child(run.pid, "router")
        assert "--security-config" in cmdline(router_pid)
        assert all("password" not in " ".join(cmdline(p)) for p in children(run.pid))  # no secret on a command line
        kids = children(run.pid)

        rogue = login_when_up(endpoint, stolen)  # (2) agent 4's credentials get in ...
        # (1) ... while a client without credentials does not, or with a wrong password
        with pytest.raises(zenoh.ZError, match=r"^Unable to connect"):
            zenoh.open(config(endpoint, None))
        with pytest.raises(zenoh.ZError, match=r"^Unable to connect"):
            zenoh.open(config(endpoint, {"user": "agent-4", "password": "0" * 32}))
        with rogue:
            lock = threading.Lock()

            def eavesdrop(sample: Any) -> None:
                with lock:
                    received.append(str(sample.key_expr))

            def forge(query: Any) -> None:
                with lock:
                    asked.append(str(query.selector))
                tick = int(query.parameters.get("tick", "0") or 0)
                query.reply(keys.position(2), pack({"v": 1, "t": "position", "k": tick, "i": 2, "p": [50.0, -50.0]}))
                query.drop()

            subs = [rogue.declare_subscriber(f"{keys.prefix}/truth/**", eavesdrop),
                    *(rogue.declare_subscriber(keys.truth(i), eavesdrop) for i in (1, 2, 3)),
                    rogue.declare_subscriber(keys.all_commands, eavesdrop)]
            queryable = rogue.declare_queryable(keys.position(2), forge)
            block = zenoh.CongestionControl.BLOCK
            remote = zenoh.Locality.REMOTE  # not to its own subscribers (session-local traffic skips the router)
            while run.poll() is None:
                for k in range(0, TICKS, 3):
                    forged = {"v": 1, "t": "command", "k": k, "i": 3, "u": [9.0, -9.0], "ts": time.time()}
                    rogue.put(keys.command(3), pack(forged), congestion_control=block, allowed_destination=remote)
                    rogue.put(keys.truth(2), pack({"v": 1, "t": "truth", "k": k, "i": 2, "p": [7.0, 7.0],
                                                   "ts": time.time(), "lost": [], "m": "lockstep"}),
                              congestion_control=block, allowed_destination=remote)
                    attempts += 2
                rogue.put(keys.control, pack({"v": 1, "t": "control", "op": "end", "k": 1, "ids": [], "reason": "x"}),
                          allowed_destination=remote)
                attempts += 1
                time.sleep(0.05)
            queryable.undeclare()
            for sub in subs:
                sub.undeclare()
        _, err = run.communicate(timeout=60)
    finally:
        stop(run)
    assert run.returncode == 0, err
    assert attempts > 1000
    with lock:
        assert received == []  # no truth, no command reached the rogue
        assert asked == []  # nobody asked the forged queryable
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
                                    "tcp/127.0.0.1:57999"), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr == ("formation: error: --secure: the run's credentials are made for its own router; "
                           "drop --connect\n")
    assert not (tmp_path / "o").exists()


def test_secure_run_over_tls_reproduces_the_reference(tmp_path: Path) -> None:
    from tests.test_security_acl import make_certificates

    tls = make_certificates(tmp_path)
    spec = write_spec(tmp_path, "rectangle_2d", ticks=300)
    out = tmp_path / "out"
    run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--secure", "--port", str(free_port()),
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
