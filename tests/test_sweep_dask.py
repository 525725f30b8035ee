"""``formation sweep`` on Dask: real ``dask scheduler`` and ``dask worker`` processes on 127.0.0.1 and
in other network namespaces, a worker SIGKILLed in the middle of a run, a scheduler that dies, one
that is not there; and every local engine giving the same bytes.

The expected ``results.csv`` is always the one the sweep writes on this machine without Dask
(``--jobs 1``, the runs one after the other in the test's own child process).
"""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.dask_support import PORT_RANGE, DaskProcesses, in_netns, wait_for_workers
from tests.distributed_support import alive, children, wait_gone
from tests.netns_support import Host, StarTestbed, net_namespace
from tests.test_sweep_cli import mentioning
from transport.processes import free_port

ROOT = Path(__file__).resolve().parent.parent
RECTANGLE = str(ROOT / "specs" / "rectangle_2d.toml")
ENV = {k: v for k, v in os.environ.items() if k != "DASK_SCHEDULER_ADDRESS"} | {"OPENBLAS_NUM_THREADS": "1"}
#: 8 points x 2 seeds of 3 s (300 ticks): a few seconds of work in all.
GRID = ["--noise", "0,0.02", "--loss", "0,0.2", "--delay", "0,3", "--seeds", "2", "--duration", "3"]


def sweep(*args: str, netns: str | None = None, env: dict[str, str] | None = None,
          timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    cmd = in_netns(netns, [sys.executable, "-m", "formation", "sweep", RECTANGLE, *args])
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env or ENV, cwd=ROOT,
                          stdin=subprocess.DEVNULL)


def workers_of(out: Path) -> dict[str, int]:
    """Runs per worker (the worker column of ``timings.csv``, host part dropped)."""
    counts: dict[str, int] = {}
    for row in csv.DictReader(io.StringIO((out / "timings.csv").read_text())):
        name = row["worker"].rsplit("@", 1)[0]
        counts[name] = counts.get(name, 0) + 1
    return counts


@pytest.fixture(scope="module")
def expected(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """``results.csv`` of :data:`GRID` run in one process."""
    out = tmp_path_factory.mktemp("expected") / "s"
    done = sweep(*GRID, "--jobs", "1", "--no-report", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return (out / "results.csv").read_bytes()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, DaskProcesses]]:
    """A scheduler and two single-threaded workers (``w1``, ``w2``, with nannies) on 127.0.0.1."""
    procs = DaskProcesses(tmp_path_factory.mktemp("dask"))
    try:
        address = procs.scheduler("127.0.0.1", free_port(within=PORT_RANGE))
        procs.worker(address, "w1")
        procs.worker(address, "w2")
        wait_for_workers(address, 2)
        yield address, procs
    finally:
        procs.close()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_cluster_on_loopback_gives_the_local_bytes_and_resumes_a_local_sweep(
        cluster: tuple[str, DaskProcesses], expected: bytes, tmp_path: Path) -> None:
    address, procs = cluster
    out = tmp_path / "c"
    # half the sweep (seed 0) here, the rest on the cluster: one results file, resumed across engines
    first = sweep(*GRID[:-4], "--seeds", "1", "--duration", "3", "--jobs", "1", "--no-report", "--out", str(out))
    assert first.returncode == 0, first.stderr
    done = sweep(*GRID, "--scheduler", address, "--out", str(out))
    assert done.returncode == 0, done.stderr + procs.tail()
    assert "16 runs (8 already done, 8 run now)" in done.stdout
    assert f"on the Dask cluster at {address}" in done.stdout
    assert (out / "results.csv").read_bytes() == expected
    ran = workers_of(out)
    assert ran.pop("in-process") == 8
    assert set(ran) == {"w1", "w2"}, ran  # both workers took part
    assert sum(ran.values()) == 8
    report = (out / "report.md").read_text()
    assert "- workers that took part: 3: " in report
    for name in ("w1", "w2", "in-process"):
        assert f"`{name}@" in report


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_batched_chunks_on_a_cluster_give_the_bytes_of_runs_one_by_one(
        cluster: tuple[str, DaskProcesses], tmp_path: Path) -> None:
    """``--backend batched`` on real ``dask scheduler`` / ``dask worker`` processes: one task per
    chunk of runs; ``results.csv`` is byte for byte that of ``--backend reference`` run by run."""
    address, procs = cluster
    by_run = sweep(*GRID, "--backend", "reference", "--jobs", "1", "--no-report", "--out", str(tmp_path / "r"))
    assert by_run.returncode == 0, by_run.stderr
    done = sweep(*GRID, "--backend", "batched", "--scheduler", address, "--no-report", "--out", str(tmp_path / "b"))
    assert done.returncode == 0, done.stderr + procs.tail()
    assert "16 runs (0 already done, 16 run now)" in done.stdout
    assert (tmp_path / "b" / "results.csv").read_bytes() == (tmp_path / "r" / "results.csv").read_bytes()
    ran = workers_of(tmp_path / "b")
    assert set(ran) <= {"w1", "w2"}, ran
    assert sum(ran.values()) == 16


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_worker_killed_in_the_middle_of_a_zenoh_run_changes_nothing(
        cluster: tuple[str, DaskProcesses], tmp_path: Path) -> None:
    """The killed worker's run goes to another worker; its ``formation run`` dies with it."""
    address, procs = cluster
    victim = procs.worker(address, "w3", nanny=False)  # the worker process itself: SIGKILL kills it
    wait_for_workers(address, 3)
    out = tmp_path / "z"
    grid = ["--noise", "0,0.01", "--delay", "0,2", "--duration", "1", "--no-report"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation", "sweep", RECTANGLE, *grid, "--backend", "zenoh", "--scheduler", address,
         "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT,
        start_new_session=True)
    try:
        # the event: a `formation run` of this sweep started by w3 (its router, coordinator and agents start next)
        deadline = time.monotonic() + 120
        runs: list[int] = []
        while not runs:
            runs = [p for p in children(victim.pid) if p in mentioning(str(out))]
            assert proc.poll() is None, procs.tail()
            assert time.monotonic() < deadline, procs.tail()
            time.sleep(0.05)
        mine = mentioning(str(out))  # w3's run and every process of the other workers' runs so far
        os.kill(victim.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr + procs.tail()
    assert "4 runs (0 already done, 4 run now)" in stdout
    ran = workers_of(out)
    assert sum(ran.values()) == 4
    assert "w3" not in ran, ran  # w3 died in its first run: that run went elsewhere
    assert wait_gone(mine, timeout=30) == []  # w3's run stopped with all its processes (parent-death signal)
    assert mentioning(str(out)) == []
    # w3's run was stopped, not left to finish: its directory (nobody was left to remove it) has no outputs
    left = list((out / "zenoh-runs").iterdir())
    assert len(left) == 1, left
    assert not (left[0] / "out" / "summary.json").exists()
    # the zenoh rows equal the reference's, cell for cell but the backend (lockstep runs are bit-exact)
    ref = sweep(*grid, "--jobs", "1", "--out", str(tmp_path / "r"))
    assert ref.returncode == 0, ref.stderr
    zenoh = (out / "results.csv").read_text().replace(",zenoh,", ",reference,")
    assert zenoh == (tmp_path / "r" / "results.csv").read_text()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_ctrl_c_stops_the_zenoh_runs_on_the_cluster_before_the_sweep_exits(
        cluster: tuple[str, DaskProcesses], tmp_path: Path) -> None:
    address, procs = cluster
    running = [p for p in procs.procs if p.proc.poll() is None]  # the scheduler, w1, w2
    out = tmp_path / "i"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation", "sweep", RECTANGLE, "--backend", "zenoh", "--seeds", "4", "--duration",
         "30", "--no-report", "--scheduler", address, "--out", str(out)], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(mentioning(str(out))) < 8:  # two runs' routers, coordinators and agents are up
            assert proc.poll() is None, procs.tail()
            assert time.monotonic() < deadline, procs.tail()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert err == "formation: interrupted\n"
    assert mentioning(str(out)) == []  # the workers' runs had stopped, every process, before the sweep exited
    assert not (out / "zenoh-runs").exists()  # and were discarded
    assert (out / "results.csv").read_text().count("\n") == 1
    assert all(p.proc.poll() is None for p in running)  # the cluster lives on


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_scheduler_that_dies_mid_sweep_is_exit_4_and_keeps_the_finished_runs(tmp_path: Path) -> None:
    """The sweep starts before any worker joins (it says so and waits); its scheduler is then killed."""
    procs = DaskProcesses(tmp_path)
    errors = tmp_path / "stderr.txt"
    try:
        address = procs.scheduler("127.0.0.1", free_port(within=PORT_RANGE))
        wait_for_workers(address, 0)  # the scheduler answers
        out = tmp_path / "s"
        grid = ["--noise", "0,0.02", "--delay", "0,3", "--seeds", "8", "--duration", "10", "--no-report"]
        with errors.open("w") as err_file:
            proc = subprocess.Popen(
                [sys.executable, "-m", "formation", "sweep", RECTANGLE, *grid, "--scheduler", address, "--out",
                 str(out)], stdout=subprocess.DEVNULL, stderr=err_file, env=ENV, cwd=ROOT, start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            while "has no workers yet" not in errors.read_text():
                assert proc.poll() is None, errors.read_text()
                assert time.monotonic() < deadline, errors.read_text()
                time.sleep(0.02)
            procs.worker(address, "late", nanny=False)
            results = out / "results.csv"
            while not (results.exists() and results.read_text().count("\n") >= 3):  # two runs recorded
                assert proc.poll() is None, procs.tail() + errors.read_text()
                assert time.monotonic() < deadline, procs.tail()
                time.sleep(0.02)
            os.kill(procs.procs[0].pid, signal.SIGKILL)
            killed = time.monotonic()
            proc.wait(timeout=60)
            took = time.monotonic() - killed
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    finally:
        procs.close()
    err = errors.read_text()
    assert proc.returncode == 4, err
    lines = err.splitlines()
    assert len(lines) == 2, err
    waited, lost = lines
    assert waited == f"formation sweep: the Dask scheduler at {address} has no workers yet; the runs wait for them"
    # The cause in the parentheses is Dask's own text, which varies with where the loss was seen (it may hold
    # parentheses of its own, "<TCP (closed) ConnectionPool.gather ...>"); the line around it is ours.
    assert re.fullmatch(rf"formation: error: lost the connection to the Dask scheduler at {re.escape(address)} "
                        r"\(.+\); the runs that finished are kept", lost), err
    assert took < 20, took  # seen at once (the connection closes); the bound is for a loaded machine
    kept = results.read_text().splitlines()
    assert 3 <= len(kept) < 33
    # every kept row is the row a local run gives, in the same (sorted) order
    ref = sweep(*grid, "--jobs", "1", "--out", str(tmp_path / "r"))
    assert ref.returncode == 0, ref.stderr
    assert kept == [ln for ln in (tmp_path / "r" / "results.csv").read_text().splitlines() if ln in set(kept)]


def test_an_unreachable_scheduler_is_one_line_exit_4_within_seconds(tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{free_port(within=PORT_RANGE)}"  # nothing listens there
    out = tmp_path / "u"
    start = time.monotonic()
    done = sweep(*GRID, "--scheduler", address, "--out", str(out))
    took = time.monotonic() - start
    assert done.returncode == 4, done.stderr
    assert done.stderr == (f"formation: error: --scheduler: cannot reach the Dask scheduler at {address} within 5 s "
                           f"(Timed out trying to connect to {address} after 5 s)\n")
    assert took < 15, took  # 5 s of connection attempts + the interpreter's start on a loaded machine
    assert not out.exists()  # nothing written


# --------------------------------------------------------------------------- network namespaces

PREFIX = "fmdask"
NS_SCHEDULER, NS_A, NS_B = f"{PREFIX}-s", f"{PREFIX}-a", f"{PREFIX}-b"
#: ``fmdask-s`` (scheduler and sweep, bridge 10.232.0.1/24), workers in ``fmdask-a`` and ``fmdask-b``.
TESTBED = StarTestbed(PREFIX, NS_SCHEDULER, "10.232.0.1", (Host(NS_A, "10.232.0.11", f"{PREFIX}-va", f"{PREFIX}-a0"),
                                                           Host(NS_B, "10.232.0.12", f"{PREFIX}-vb", f"{PREFIX}-b0")))
#: The scheduler's port inside its namespace (its own port space; in this file's range all the same).
NETNS_PORT = 25599


@pytest.fixture
def testbed() -> Iterator[None]:
    with TESTBED.up():
        yield


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_workers_in_other_network_namespaces_give_the_local_bytes(testbed: None, expected: bytes,
                                                                   tmp_path: Path) -> None:
    procs = DaskProcesses(tmp_path)
    try:
        address = procs.scheduler(TESTBED.hub_address, NETNS_PORT, netns=NS_SCHEDULER)
        workers = {h.netns: procs.worker(address, h.netns, netns=h.netns, nanny=False, host=h.address)
                   for h in TESTBED.hosts}
        wait_for_workers(address, 2, netns=NS_SCHEDULER)
        spaces = {ns: net_namespace(w.pid) for ns, w in workers.items()}
        assert len({*spaces.values(), net_namespace(os.getpid())}) == 3  # really elsewhere, and apart
        out = tmp_path / "n"
        # the address from Dask's own variable this time
        done = sweep(*GRID, "--no-report", "--out", str(out), netns=NS_SCHEDULER,
                     env={**ENV, "DASK_SCHEDULER_ADDRESS": address})
        assert done.returncode == 0, done.stderr + procs.tail()
        assert all(alive(w.pid) for w in workers.values())
    finally:
        procs.close()
    assert (out / "results.csv").read_bytes() == expected
    ran = workers_of(out)
    assert set(ran) == {NS_A, NS_B}, ran
    assert sum(ran.values()) == 16


# --------------------------------------------------------------------------- the local cluster


def test_a_local_cluster_gives_the_same_bytes(tmp_path: Path, expected: bytes,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The local Dask cluster, forced (``formation sweep`` gives a sweep this small to the pool;
    the pool's bytes are checked in ``test_sweep_cli``)."""
    from experiments.engines import DaskEngine
    from experiments.grid import parse_axes
    from experiments.sweep import SweepConfig, run_sweep
    from formation.analysis import load_checked_spec

    monkeypatch.setenv("DASK_LOGGING__DISTRIBUTED", "critical")  # what the sweep sets; undone after the test
    spec, analysis = load_checked_spec(RECTANGLE)
    axes = parse_axes(spec, noise="0,0.02", loss="0,0.2", delay="0,3", misalign_deg=None, misalign_pattern=None,
                      gain=None, dt=None)
    config = SweepConfig(spec=spec, target=analysis.target, axes=axes, seeds=(0, 1), duration=3.0,
                         backend="reference", jobs=2, out=tmp_path)
    with DaskEngine(None, 2) as engine:
        result = run_sweep(config, engine)
        assert engine.describe() == "on a local Dask cluster of 2 workers"
    assert (result.total, result.ran) == (16, 16)
    assert (tmp_path / "results.csv").read_bytes() == expected
    assert set(workers_of(tmp_path)) == {"local-0", "local-1"}
