"""Helpers of the distributed tests: real processes on loopback (ports 17400-17999), no mocks.

Every test file keeps to its own port range, and every range lies below the kernel's ephemeral
range (``/proc/sys/net/ipv4/ip_local_port_range``, 32768-60999 by default): a port in that range
can be handed to any outgoing connection (a client retrying its router) or port-0 listener
between the moment a test finds it free and the moment its router binds it.

Expected trajectories come from the reference simulator (:func:`formation.reference.simulate`),
an independent, vectorised implementation of the same discrete-time semantics.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import Trajectory, simulate
from recording.viewer import stop as stop_process
from tests.conftest import spec_dict
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.processes import alive as alive  # (re-exported for the tests: one definition, in the project)
from transport.processes import children as children
from transport.processes import descendants as descendants
from transport.processes import free_port
from transport.processes import process_state as process_state
from transport.processes import wait_gone as wait_gone

PORT_RANGE = worker_ports(17400, 17999)


def new_run_id(tag: str) -> str:
    return f"t-{tag}-{uuid.uuid4().hex[:8]}"


def formation(*args: str) -> list[str]:
    """The ``formation`` command line with this interpreter."""
    return [sys.executable, "-m", "formation", *args]


def write_spec(tmp: Path, base: str, ticks: int, name: str = "spec", **sections: Any) -> Path:
    """Copy of ``specs/<base>.toml`` with ``ticks`` periods and some sections replaced or merged."""
    doc = spec_dict(base)
    doc["run"]["duration"] = ticks * doc["run"]["dt"]
    for key, value in sections.items():
        if key == "agents":
            for a in doc["agents"]:
                a.update(value.get(a["id"], {}))
        elif isinstance(doc.get(key), dict):
            doc[key].update(value)
        else:
            doc[key] = value
    path = tmp / f"{name}.toml"
    path.write_text(dumps(doc))
    return path


def reference(spec_path: Path) -> Trajectory:
    """The reference simulator's trajectory of the spec file."""
    return simulate(compile_model(load_spec(spec_path)))


def assert_equals_frozen_reference(spec_path: Path, out: Path, agent: int) -> dict[int, int]:
    """The run in ``out`` lost ``agent`` under ``on_agent_loss = "freeze"`` at tick K
    (``summary.json``'s ``lost_agents``): its whole trajectory must equal, exactly, the reference
    with ``agent`` frozen from tick K and each of its neighbours holding its last reading of it.

    Which reading that is depends on when the process died: a neighbour that got its position of
    tick K before it died holds that one (silent from K + 1), one that did not holds tick K - 1's
    (silent from K). Every combination is a reference run; exactly the one the run took must
    match, lost-reading counts included. Returns it (neighbour id -> first silent tick).
    """
    import itertools

    s = summary(out)
    k = int(s["lost_agents"][str(agent)])
    model = compile_model(load_spec(spec_path))
    neighbours = model.neighbourhood(agent).ids
    _, p, _ = trajectory(out)
    tried = []
    for ticks in itertools.product((k, k + 1), repeat=len(neighbours)):
        cut = dict(zip(neighbours, ticks, strict=True))
        ref = simulate(model, frozen_from={agent: k}, silent_from={(j, agent): t for j, t in cut.items()})
        lost = {str(int(i)): int(c) for i, c in zip(model.ids, ref.lost, strict=True) if int(i) != agent}
        if p.shape == ref.p.shape and np.array_equal(p, ref.p):
            assert {i: c for i, c in s["lost_readings"].items() if i != str(agent)} == lost, (cut, s["lost_readings"])
            return cut
        tried.append((cut, float(np.max(np.abs(p - ref.p))) if p.shape == ref.p.shape else p.shape))
    raise AssertionError(f"agent {agent} lost at tick {k}: no frozen reference matches; (silent from, "
                         f"max difference) tried: {tried}")


def trajectory(out: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    with np.load(out / "trajectory.npz") as f:
        return f["t"], f["p"], f["ids"]


#: Above this share of the CPU time stolen by a hypervisor (``summary.json`` ``cpu_steal_fraction``),
#: a real-time run of the paper's rectangle says nothing about the emulator: seen on a shared VM,
#: 38 % stolen made 69 % of its commands stale, and the rectangle (``dt * lambda_max`` = 1.36: a
#: command one period late makes its loop unstable) swung 1.8 m off its shape 9 s into the run.
#: Calm hours of that VM stole 0-1.4 %.
JUDGE_REALTIME_BELOW_STEAL = 0.10


def skip_convergence_if_stolen(summary: dict[str, Any]) -> None:
    """Skip the rest of a real-time test (its convergence checks) if the hypervisor took the time
    it needed (:data:`JUDGE_REALTIME_BELOW_STEAL`); the checks before it have run."""
    stolen = summary.get("cpu_steal_fraction")
    if stolen is not None and stolen > JUDGE_REALTIME_BELOW_STEAL:
        pytest.skip(f"the hypervisor stole {100 * stolen:.0f} % of this machine's CPU time during the run "
                    f"({100 * summary['timing']['stale_command_fraction']:.0f} % stale commands): its convergence "
                    "cannot be judged here")


def wait_checkpoint(out: Path, proc: subprocess.Popen[Any], ticks: int = 1, timeout: float = 60.0) -> int:
    """Until the coordinator writing ``out`` has put at least ``ticks`` ticks (stride 1) on disk;
    returns how many. During the run that is ``trajectory.stream`` (appended every 0.25 s; tick 0,
    also as ``trajectory.npz``, before the run starts), after it ``trajectory.npz``. Raises if
    ``proc`` (the run) exits first.

    An output file, not a protocol message, is the event: it stays what it is when the protocol
    changes. ``timeout`` only bounds a test whose run never starts.
    """
    from formation.trajectory_stream import STREAM, count_rows

    deadline = time.monotonic() + timeout
    while True:
        have = count_rows(out / STREAM) - 1
        if have < ticks and (out / "trajectory.npz").exists():
            with contextlib.suppress(OSError, ValueError, KeyError), np.load(out / "trajectory.npz") as f:
                have = max(have, int(f["t"].shape[0]) - 1)
        if have >= ticks:
            return have
        if proc.poll() is not None:
            raise RuntimeError(f"the run exited with {proc.returncode} before a checkpoint of {ticks} ticks")
        if time.monotonic() > deadline:
            raise TimeoutError(f"no checkpoint of {ticks} ticks in {out} within {timeout:g} s")
        time.sleep(0.02)


def summary(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return data


def cmdline(pid: int) -> list[str]:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def process_name(pid: int) -> str:
    """``/proc/<pid>/comm`` (what ``ps`` shows as the command), or "" when gone."""
    try:
        return (Path("/proc") / str(pid) / "comm").read_text().strip()
    except OSError:
        return ""


def find_child(parent: int, *needle: str, timeout: float = 30.0) -> int:
    """Pid of the process below ``parent`` whose command line contains ``needle`` (consecutive args),
    or, for ``("--id", "N")``, agent N forked by ``formation agents`` (named ``agent-N``)."""
    deadline = time.monotonic() + timeout
    n = len(needle)
    name = f"agent-{needle[1]}" if n == 2 and needle[0] == "--id" else None
    while time.monotonic() < deadline:
        for pid in descendants(parent):
            if name is not None and process_name(pid) == name:
                return pid
            args = cmdline(pid)
            # (the forking parent's own command line names no single agent)
            if any(tuple(args[i:i + n]) == needle for i in range(len(args))) and "agents" not in args:
                return pid
        time.sleep(0.05)
    raise TimeoutError(f"no process below {parent} with {needle}")


def wait_port(port: int, proc: subprocess.Popen[Any], timeout: float = 20.0) -> None:
    """Until something accepts connections on loopback ``port`` (``proc`` must stay alive)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"port {port} not open")


ROUTER_READY = b"formation router: listening on "


def start_router(endpoint: str, timeout: float = 20.0) -> subprocess.Popen[bytes]:
    """A ``formation router`` on ``endpoint``, returned once *it* listens there.

    Its own "listening" line is the proof (a port that merely accepts connections might be
    someone else's); a router that exits first raises with its last line of stderr.
    """
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(formation("router", "--listen", endpoint), stderr=log)
        deadline = time.monotonic() + timeout
        try:
            while True:
                # pread, not seek + read: the child writes at the file offset it shares with this
                # descriptor, and a print() is two writes (the text, then "\n", when Python is
                # unbuffered). A seek(0) between them put the "\n" over the line's first byte, so
                # the ready line never matched (2 in about 700 starts; CI failed on it).
                said = os.pread(log.fileno(), 1 << 16, 0)
                if ROUTER_READY in said:
                    return proc
                if proc.poll() is not None:
                    last = said.decode(errors="replace").strip().splitlines()[-1:] or ["(nothing)"]
                    raise RuntimeError(f"router on {endpoint} exited with {proc.returncode}: {last[0]}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"router on {endpoint} not listening after {timeout:g} s")
                time.sleep(0.02)
        except BaseException:
            stop(proc)
            raise


@contextlib.contextmanager
def router(ports: tuple[int, int] = PORT_RANGE) -> Iterator[str]:
    """A ``formation router`` process on a free loopback port in ``ports``; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port(within=ports)}"
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        stop(proc)


class RestartableRouter:
    """A ``formation router`` on a fixed endpoint that a test can kill and start again there."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc = start_router(endpoint)

    def kill(self) -> None:
        """SIGKILL, and reaped: the router is gone at once, as in a crash."""
        self.proc.kill()
        self.proc.wait()

    def restart(self) -> None:
        """A new router on the same endpoint (returns once it listens)."""
        self.proc = start_router(self.endpoint)

    def stop(self) -> None:
        stop(self.proc)


@contextlib.contextmanager
def run_on_restartable_router(spec: Path, out: Path, run_id: str, *extra: str,
                              ports: tuple[int, int] = PORT_RANGE
                              ) -> Iterator[tuple[subprocess.Popen[str], RestartableRouter]]:
    """A run (:func:`start_run`) on a :class:`RestartableRouter` of its own (a port in ``ports``);
    on leaving, the run and the router are stopped."""
    rtr = RestartableRouter(f"tcp/127.0.0.1:{free_port(within=ports)}")
    try:
        run = start_run(spec, out, rtr.endpoint, run_id, *extra)
        try:
            yield run, rtr
        finally:
            stop(run)
    finally:
        rtr.stop()


def stop(proc: subprocess.Popen[Any], timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` s; always reaped."""
    stop_process(proc, timeout)


class TruthWatcher:
    """A Zenoh client that follows the truth feed of one agent (how far a run has got)."""

    def __init__(self, endpoint: str, run_id: str, agent_id: int = 1) -> None:
        import struct

        import zenoh

        from transport.keys import KeySpace
        from transport.session import client_options, open_session

        self.tick = -1
        self.session = open_session(client_options([endpoint], None))

        def on_sample(sample: zenoh.Sample) -> None:
            with contextlib.suppress(struct.error):  # (too short: not the coordinator's)
                version, kind, _d, _e, _i, tick = struct.unpack_from("<BBBBII", sample.payload.to_bytes())
                if (version, kind) == (2, 1):  # a truth record (docs/protocol.md)
                    self.tick = max(self.tick, tick)

        self.session.declare_subscriber(KeySpace(run_id).truth(agent_id), on_sample)

    def wait_tick(self, tick: int, timeout: float = 60.0) -> int:
        deadline = time.monotonic() + timeout
        while self.tick < tick:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the run did not reach tick {tick} (at {self.tick})")
            time.sleep(0.01)
        return self.tick

    def close(self) -> None:
        self.session.close()  # type: ignore[no-untyped-call]


def kill_quietly(pid: int, signum: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signum)


def start_run(spec: Path, out: Path, endpoint: str, run_id: str, *extra: str) -> subprocess.Popen[str]:
    """``formation run SPEC --out OUT`` on the router at ``endpoint`` (stdout and stderr piped)."""
    return subprocess.Popen(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--run-id", run_id,
                                      "--quiet", *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextlib.contextmanager
def watched_run(spec: Path, out: Path, run_id: str, *extra: str,
                ports: tuple[int, int] = PORT_RANGE) -> Iterator[tuple[subprocess.Popen[str], TruthWatcher]]:
    """A run (:func:`start_run`) on a router of its own (a port in ``ports``), and a
    :class:`TruthWatcher` on its truth feed; on leaving, the watcher is closed and the run and the
    router are stopped."""
    with router(ports) as endpoint:
        watcher = TruthWatcher(endpoint, run_id)
        run = start_run(spec, out, endpoint, run_id, *extra)
        try:
            yield run, watcher
        finally:
            watcher.close()
            stop(run)
