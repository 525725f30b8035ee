"""Several hosts on one machine: the router and the agents in separate Linux network namespaces.

Test bed (created here, removed at the end whatever happens; names start with ``fmtest``,
addresses are in 10.231.0.0/24 and exist only inside these namespaces, so no traffic leaves them)::

    fmtest-r  (router, recorder, coordinator)   bridge fmtest-br 10.231.0.1/24
       |- veth fmtest-va <-> fmtest-a0  fmtest-a  10.231.0.11  agents 1, 2
       |- veth fmtest-vb <-> fmtest-b0  fmtest-b  10.231.0.12  agents 3, 4

Every process runs as ``ip netns exec NS python -m formation ...`` and connects to
``tcp/10.231.0.1:PORT`` as it would across machines. A lockstep run (noise, delay and loss
included) must reproduce ``formation simulate`` to 1e-9, and the recorder on the router's host
alone writes one complete recording with every agent's view (the agents write nothing). A
real-time run then loses the link of ``fmtest-b`` for about a second: agents 1 and 2 miss their
readings of agents 3 and 4, whose commands go stale at the coordinator (they get no truth), but
the run completes (the Zenoh lease is set longer than the outage, as docs/deployment.md advises
for real networks) and the formation recovers.
Skipped, with the reason, where network namespaces cannot be created (not root, no ``ip``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.distributed_support import cmdline, skip_convergence_if_stolen, wait_checkpoint
from tests.netns_support import Host, StarTestbed, ip, net_namespace

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "specs" / "rectangle_2d.toml"
# The test bed is built once per module under fixed names: one xdist worker runs all of this file.
pytestmark = pytest.mark.xdist_group("netns")

PREFIX = "fmtest"
NS_ROUTER, NS_A, NS_B = f"{PREFIX}-r", f"{PREFIX}-a", f"{PREFIX}-b"
ROUTER_IP = "10.231.0.1"
HOSTS = {NS_A: ("10.231.0.11", f"{PREFIX}-va", f"{PREFIX}-a0", (1, 2)),
         NS_B: ("10.231.0.12", f"{PREFIX}-vb", f"{PREFIX}-b0", (3, 4))}
#: Router port inside the namespaces (they have their own port space; still in this file's range).
PORT = 23947
ENDPOINT = f"tcp/{ROUTER_IP}:{PORT}"


TESTBED = StarTestbed(PREFIX, NS_ROUTER, ROUTER_IP, tuple(
    Host(ns, addr, port_side, host_side) for ns, (addr, port_side, host_side, _) in HOSTS.items()))


@pytest.fixture(scope="module")
def testbed() -> Iterator[None]:
    with TESTBED.up():
        yield


@dataclass
class Proc:
    role: str
    ns: str
    proc: subprocess.Popen[bytes]
    log: Path


class Cluster:
    """Processes started in the namespaces; :meth:`close` kills and reaps whatever is left."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: list[Proc] = []

    def start(self, role: str, ns: str, *args: str) -> Proc:
        log = self.logs / f"{role}.log"
        with log.open("wb") as f:
            proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "formation", *args],
                                    cwd=ROOT, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        p = Proc(role, ns, proc, log)
        self.procs.append(p)
        return p

    def tail(self) -> str:
        return "\n".join(f"--- {p.role} ({p.ns}) rc={p.proc.returncode}\n{p.log.read_text(errors='replace')[-1500:]}"
                         for p in self.procs)

    def close(self) -> None:
        for p in self.procs:
            if p.proc.poll() is None:
                os.killpg(p.proc.pid, signal.SIGKILL)
        for p in self.procs:
            p.proc.wait(timeout=10)
            with pytest.raises(ProcessLookupError):
                os.killpg(p.proc.pid, 0)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def write_spec(path: Path, duration: float, extra: str = "") -> Path:
    text = SPEC.read_text().replace("duration = 60.0", f"duration = {duration}")
    assert f"duration = {duration}" in text
    path.write_text(text + extra)
    return path


def start_run(cluster: Cluster, spec: Path, out: Path, run_id: str, mode: str, lease_ms: int,
              record: bool = False) -> Proc:
    """Router and coordinator (and with ``record`` the recorder) in ``fmtest-r``, two agents in each
    of ``fmtest-a`` and ``fmtest-b``."""
    lease = ["--lease-ms", str(lease_ms)]
    cluster.start("router", NS_ROUTER, "router", "--listen", ENDPOINT, *lease)
    common = ["--connect", ENDPOINT, "--run-id", run_id, *lease, *([] if record else ["--no-record"])]
    if record:
        cluster.start("recorder", NS_ROUTER, "recorder", str(spec), "--out", str(out), *common)
    coordinator = cluster.start("coordinator", NS_ROUTER, "coordinator", str(spec), "--out", str(out),
                                "--mode", mode, "--quiet", "--wait-agents", "60", *common,
                                *(["--recorder"] if record else []))
    for ns, (_, _, _, agents) in HOSTS.items():
        for i in agents:
            cluster.start(f"agent-{i}", ns, "agent", str(spec), "--id", str(i), *common)
    return coordinator


def finish_run(cluster: Cluster, coordinator: Proc, timeout_s: float) -> None:
    """The coordinator completes, every agent leaves by itself with 0, the router stops on SIGINT."""
    coordinator.proc.wait(timeout=timeout_s)
    assert coordinator.proc.returncode == 0, cluster.tail()
    for p in cluster.procs:
        if p.role.startswith("agent-") or p.role == "recorder":
            p.proc.wait(timeout=15)
            assert p.proc.returncode == 0, cluster.tail()
    router = next(p for p in cluster.procs if p.role == "router")
    router.proc.send_signal(signal.SIGINT)
    router.proc.wait(timeout=15)
    assert router.proc.returncode == 0, cluster.tail()


def in_namespace(pid: int, timeout: float = 60.0) -> int:
    """``pid`` once ``ip netns exec`` has entered the namespace and exec'd Python (until then the
    process is ``ip`` in this test's namespace). ``timeout`` only bounds a process that never
    starts; the exec takes milliseconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        args = cmdline(pid)
        if args and args[0] != "ip" and "formation" in args:
            return pid
        time.sleep(0.005)
    raise TimeoutError(f"process {pid} did not exec Python within {timeout:g} s: {cmdline(pid)}")


def distance_errors(spec_path: Path, p: np.ndarray) -> np.ndarray:
    """max_k | |p_i - p_j| - d_k | per sample, from the TOML's edges (independent of the project's code)."""
    doc = tomllib.loads(spec_path.read_text())
    row = {a["id"]: k for k, a in enumerate(sorted(doc["agents"], key=lambda a: a["id"]))}
    errs = [np.abs(np.linalg.norm(p[:, row[e["agents"][0]]] - p[:, row[e["agents"][1]]], axis=-1) - e["distance"])
            for e in doc["edges"]]
    worst: np.ndarray = np.max(np.array(errs), axis=0)
    return worst


def longest_constant_velocity(p: np.ndarray, tol: float = 1e-12) -> tuple[int, int]:
    """(first tick, length) of the longest run of ticks with an unchanged step ``p[k+1] - p[k]``, p (T, d).

    The coordinator integrates the latest command it has: while no command of an agent arrives
    the agent moves in a straight line at constant speed, which is what this detects.
    """
    same = np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1) < tol  # (T-2,)
    best, best_start, run = 0, 0, 0
    for k, flag in enumerate(same):
        run = run + 1 if flag else 0
        if run > best:
            best, best_start = run, k - run + 1
    return best_start, best


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_lockstep_across_namespaces_equals_the_reference(testbed: None, cluster: Cluster, tmp_path: Path) -> None:
    spec = write_spec(tmp_path / "spec.toml", 1.5,
                      "\n[noise]\nposition_sigma = 0.01\n\n[delay]\nsteps = 2\n\n[loss]\nprobability = 0.1\n")
    out = tmp_path / "lockstep"
    coordinator = start_run(cluster, spec, out, "fmtest-lockstep", "lockstep", lease_ms=1000, record=True)
    # the processes really live in three different network namespaces
    by_role = {p.role: p for p in cluster.procs}
    spaces = {role: net_namespace(in_namespace(p.proc.pid)) for role, p in by_role.items()}
    assert len(spaces) == 7, cluster.tail()
    assert spaces["router"] == spaces["coordinator"] == spaces["recorder"]
    assert spaces["agent-1"] == spaces["agent-2"] != spaces["agent-3"] == spaces["agent-4"]
    assert len({spaces["router"], spaces["agent-1"], spaces["agent-3"], net_namespace(os.getpid())}) == 4

    finish_run(cluster, coordinator, timeout_s=120)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True
    assert summary["ticks"] == 150
    assert {k: v["pid"] for k, v in summary["processes"].items()} == {
        role: p.proc.pid for role, p in by_role.items() if role not in ("router", "recorder")}
    # one recording, written on the router's host by the recorder alone, with every agent's view
    assert summary["recording"]["status"] == "complete", summary["recording"]
    assert sorted(x.name for x in out.iterdir()) == ["recording.rrd", "spec.toml", "summary.json", "trajectory.npz"]
    from tests.recording_support import read_recording, verify

    rec = read_recording(out / "recording.rrd")
    for i in (1, 2, 3, 4):
        ticks, _ = rec.rows(f"/world/agents/{i}/view", "Points2D:positions")
        np.testing.assert_array_equal(ticks, np.arange(150))
    verify(out / "recording.rrd")

    ref = tmp_path / "reference"
    sim = subprocess.run([sys.executable, "-m", "formation", "simulate", str(spec), "--out", str(ref), "--no-record",
                          "--quiet"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert sim.returncode == 0, sim.stderr
    a, b = np.load(out / "trajectory.npz"), np.load(ref / "trajectory.npz")
    assert a["p"].shape == b["p"].shape == (151, 4, 2)
    np.testing.assert_array_equal(a["p"], b["p"])  # bit for bit, as on one host
    assert summary["lost_readings"] == json.loads((ref / "summary.json").read_text())["lost_readings"]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_realtime_survives_a_link_outage_and_recovers(testbed: None, cluster: Cluster, tmp_path: Path) -> None:
    duration = 10.0
    spec = write_spec(tmp_path / "spec.toml", duration)
    out = tmp_path / "realtime"
    # a lease longer than the outage (plus TCP's retransmission back-off), as on a real network
    coordinator = start_run(cluster, spec, out, "fmtest-realtime", "realtime", lease_ms=10_000)
    # the cut comes once the run is well under way: 100 ticks on disk (trajectory.stream)
    try:
        wait_checkpoint(out, coordinator.proc, ticks=100, timeout=60)  # 100 ticks of 0.01 s: 1 s
    except (RuntimeError, TimeoutError) as failure:
        raise AssertionError(cluster.tail()) from failure
    from formation.trajectory_stream import STREAM, read_stream

    t_cut = float(read_stream(out / STREAM)["t"][-1])
    _, _, cut, _ = HOSTS[NS_B]
    ip("-n", NS_B, "link", "set", cut, "down")
    down_at = time.monotonic()
    time.sleep(1.0)  # the fault itself: the link is down for a second
    ip("-n", NS_B, "link", "set", cut, "up")
    outage = time.monotonic() - down_at

    finish_run(cluster, coordinator, timeout_s=90)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True, summary["error"]
    assert summary["status"] == "completed"
    assert summary["mode"] == "realtime"
    assert summary["lost_agents"] == {}
    agents = summary["agents"]
    missed = {i: agents[str(i)]["stale_readings"] + agents[str(i)]["lost_readings"] for i in (1, 2, 3, 4)}
    stale_commands = {i: agents[str(i)]["stale_commands"] for i in (1, 2, 3, 4)}
    # the agents on the live side kept getting their truth feed on time through the outage (the
    # router's queue towards the dead link did not hold their messages back; measured: 7-16 ms)
    truth_max_ms = {i: agents[str(i)]["truth_latency_ms"]["max"] for i in (1, 2)}
    print(f"truth latency max of agents 1, 2: {truth_max_ms} ms")
    # generous: three quarters of the outage (~750 ms) against 7-16 ms measured idle and up to
    # 290 ms on a loaded machine; a queue held behind the dead link would delay them by the whole
    # outage, and only that fails it
    assert all(v < 0.75 * 1e3 * outage for v in truth_max_ms.values()), (truth_max_ms, outage)
    # ~1 s without the router at 100 Hz: agents 3 and 4 get no truth, so their commands go stale (far
    # more than 50 each), and agents 1 and 2 miss their readings of 3 and 4 (held: far more than 50)
    for i in (3, 4):
        assert stale_commands[i] >= 50, (missed, stale_commands, outage)
    for i in (1, 2):
        assert missed[i] >= 50, (missed, stale_commands, outage)

    data = np.load(out / "trajectory.npz")
    t, err = data["t"], distance_errors(spec, data["p"])
    assert abs(t[-1] - duration) < 1e-9
    dt = float(t[1] - t[0])
    # no command of agents 3 and 4 reached the coordinator during the outage: they coasted in a
    # straight line for at least half the outage, starting around the cut
    coasting = {i: longest_constant_velocity(data["p"][:, i - 1]) for i in (3, 4)}
    for start, length in coasting.values():
        assert length * dt >= 0.5 * outage, coasting
        assert t_cut - 0.5 <= start * dt <= t_cut + outage, (coasting, t_cut)
    skip_convergence_if_stolen(summary)
    after = t >= t_cut + outage
    peak = float(np.max(err[after]))
    final = float(err[-1])
    print(f"outage {outage:.2f} s at sim time {t_cut:.2f} s; missed readings {missed}; stale commands "
          f"{stale_commands}; coasting (first tick, ticks) {coasting}; max |e| after the outage {peak:.3e} m, "
          f"final {final:.3e} m")
    assert final <= 5e-3, (final, peak, t_cut)
    assert final <= 0.5 * peak, (final, peak, t_cut)
    assert summary["max_distance_error"] == pytest.approx(final, rel=1e-9)
