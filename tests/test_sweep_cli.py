"""``formation sweep`` end to end: bad input, determinism, resume, Ctrl-C, the report, the Zenoh backend."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formation.cli import main
from tests.distributed_support import alive, children, wait_gone

ROOT = Path(__file__).resolve().parent.parent
RECTANGLE = str(ROOT / "specs" / "rectangle_2d.toml")
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
PNG = b"\x89PNG\r\n\x1a\n"


def sweep(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation", "sweep", RECTANGLE, *args], capture_output=True,
                          text=True, timeout=timeout, env=ENV, cwd=ROOT)


def mentioning(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text``."""
    out = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if text in cmdline.read_bytes().decode(errors="replace") and alive(int(cmdline.parent.name)):
                out.append(int(cmdline.parent.name))
        except OSError:
            continue
    return out


@pytest.mark.parametrize(("args", "message"), [
    (["--noise=-1"], "--noise: expected noise std-devs >= 0 (m), got -1"),
    (["--seeds", "0"], "--seeds: expected an integer >= 1, got 0"),
    (["--jobs", "0"], "--jobs: expected an integer >= 1, got 0"),
    (["--duration", "10", "--dt", "0.01,20"], "--dt: dt = 20 s is longer than the run (10 s)"),
    (["--port-base", "21400"], "--port-base: only for --backend zenoh"),
    (["--misalign-pattern", "zigzag"], "--misalign-pattern: expected one of alternating, uniform, got 'zigzag'"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         args: list[str], message: str) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", RECTANGLE, "--out", str(out), *args]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"formation: error: {message}\n"
    assert captured.out == ""
    assert not out.exists()


@pytest.mark.parametrize(("args", "env", "message"), [
    (["--scheduler", "tcp://10.0.0.1:8786", "--jobs", "2"], None,
     "--jobs: not with a Dask scheduler (--scheduler tcp://10.0.0.1:8786): the cluster's workers run the runs"),
    (["--jobs", "2"], "tcp://10.0.0.1:8786",
     "--jobs: not with a Dask scheduler ($DASK_SCHEDULER_ADDRESS tcp://10.0.0.1:8786): the cluster's workers run "
     "the runs"),
    (["--scheduler", "tcp://10.0.0.1:8786", "--backend", "zenoh", "--port-base", "21440"], None,
     "--port-base: not with a Dask scheduler (--scheduler tcp://10.0.0.1:8786): each run picks a port that is free "
     "on its worker"),
    (["--scheduler", "http://10.0.0.1:8786"], None,
     "--scheduler: expected a Dask scheduler address like tcp://HOST:8786, got 'http://10.0.0.1:8786' (unknown "
     "address scheme 'http'"),
])
def test_bad_scheduler_usage_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch, args: list[str], env: str | None,
                                                message: str) -> None:
    monkeypatch.setenv("DASK_LOGGING__DISTRIBUTED", "critical")  # what the sweep sets; undone after the test
    if env is None:
        monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    else:
        monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", env)
    out = tmp_path / "sweep"
    assert main(["sweep", RECTANGLE, "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"formation: error: {message}")
    assert err.count("\n") == 1
    assert not out.exists()


def test_a_missing_spec_is_a_spec_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"formation: error: {tmp_path / 'nope.toml'}: no such file\n"


GRID = ["--noise", "0,0.02", "--loss", "0,0.2", "--delay", "0,3", "--seeds", "2", "--duration", "3", "--no-report"]


def test_same_command_gives_the_same_results_file_and_resumes(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    first = sweep(*GRID, "--out", str(a), "--jobs", "2")
    assert first.returncode == 0, first.stderr
    assert "16 runs (0 already done, 16 run now)" in first.stdout
    second = sweep(*GRID, "--out", str(b), "--jobs", "1")
    assert second.returncode == 0, second.stderr
    reference = (a / "results.csv").read_bytes()
    assert (b / "results.csv").read_bytes() == reference  # parallel or not, byte for byte
    lines = reference.decode().splitlines()
    assert len(lines) == 17
    header = lines[0].split(",")
    key = slice(header.index("noise"), header.index("seed") + 1)  # the key columns, point to seed
    assert len({ln.split(",")[key].__repr__() for ln in lines[1:]}) == 16
    timings = (a / "timings.csv").read_text().splitlines()
    assert len(timings) == 17
    assert timings[0].endswith(",wall_time_s,worker")
    # a sweep this small goes to the local process pool: its processes ran the rows; --jobs 1: this process
    assert {ln.rsplit(",", 1)[1].split("-")[0] for ln in timings[1:]} == {"pool"}
    assert {ln.rsplit(",", 1)[1].split("@")[0] for ln in (b / "timings.csv").read_text().splitlines()[1:]} == {
        "in-process"}
    # an interrupted sweep: five complete rows and a torn one; the re-run does only what is missing
    (a / "results.csv").write_text("\n".join(lines[:6]) + "\n" + lines[6][:25])
    again = sweep(*GRID, "--out", str(a), "--jobs", "2")
    assert again.returncode == 0, again.stderr
    assert "16 runs (5 already done, 11 run now)" in again.stdout
    assert (a / "results.csv").read_bytes() == reference
    done = sweep(*GRID, "--out", str(a))
    assert "16 runs (16 already done, 0 run now)" in done.stdout
    assert (a / "results.csv").read_bytes() == reference


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
@pytest.mark.parametrize(("seeds", "duration", "engine", "backend"), [
    ("10", "30", "pool", "reference"),  # 120 runs of 3000 ticks, one by one: a small sweep, the local process pool
    ("40", "60", "local", "reference"),  # 480 runs of 6000 ticks (interrupted long before): the local Dask cluster
    ("400", "60", "local", "batched"),  # 4800 runs in chunks of ~350 (interrupted after the first): the cluster
])
def test_ctrl_c_keeps_finished_runs_and_leaves_no_process(tmp_path: Path, seeds: str, duration: str,
                                                          engine: str, backend: str, sig: signal.Signals) -> None:
    """Ctrl-C: exit 130, the finished runs kept, sorted. Killed outright: the workers go with it."""
    out = tmp_path / "s"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation", "sweep", RECTANGLE, "--noise", "0,0.01,0.02,0.05", "--delay", "0,2,5",
         "--seeds", seeds, "--duration", duration, "--jobs", "2", "--out", str(out), "--no-report",
         "--backend", backend],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT, start_new_session=True)
    try:
        results = out / "results.csv"
        # generous: a run (or a batched chunk of ~350 runs) takes seconds, even on a loaded machine
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if results.exists() and results.read_text().count("\n") >= 4:
                break
            time.sleep(0.1)
        else:
            pytest.fail("no run finished within 120 s")
        workers = children(proc.pid)
        assert workers  # the pool or the cluster's workers (and a resource tracker) are running
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert {ln.rsplit(",", 1)[1].split("-")[0] for ln in (out / "timings.csv").read_text().splitlines()[1:]} == {
        engine}
    assert wait_gone(workers, timeout=10) == []
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        return
    assert proc.returncode == 130
    assert err.strip().splitlines()[-1] == "formation: interrupted"
    assert err.count("\n") == 1, err  # and nothing else: no worker's traceback, no Dask log line
    lines = results.read_text().splitlines()
    total = 4 * 3 * int(seeds)
    assert 4 <= len(lines) < total + 1
    rows = [ln.split(",") for ln in lines[1:]]
    assert all(len(r) == len(lines[0].split(",")) for r in rows)
    noise, delay, seed = (lines[0].split(",").index(c) for c in ("noise", "delay", "seed"))
    keys = [(float(r[noise]), int(r[delay]), int(r[seed])) for r in rows]
    assert keys == sorted(keys)  # rewritten sorted on the way out


def test_report_for_the_rectangle_agrees_with_the_theory(tmp_path: Path) -> None:
    out = str(tmp_path / "r")
    for args in (["--noise", "0,0.005,0.01", "--delay", "0,1", "--seeds", "2", "--duration", "20", "--no-report"],
                 ["--delay", "0,1", "--gain", "1,1.6", "--duration", "20", "--no-report"],
                 ["--misalign-deg", "0,5", "--misalign-pattern", "alternating,uniform"]):
        done = sweep(*args, "--out", out)
        assert done.returncode == 0, done.stderr
    report = (tmp_path / "r" / "report.md").read_text()
    for figure in ("noise.png", "stability_map.png", "rate_vs_delay.png", "compass.png"):
        assert f"]({figure})" in report
        assert (tmp_path / "r" / figure).read_bytes().startswith(PNG)
    assert "**no critical delay**" in report
    assert "Boundary agreement: all delays agree; 4 of 4 points classified as predicted." in report
    assert "Compass agreement: all points agree." in report
    # the noise table: fitted slope within 15 % of the theory at both delays (2 seeds, 16 s each)
    rows = [ln for ln in report.splitlines() if ln.startswith("| 0 | 2 |") or ln.startswith("| 1 | 2 |")]
    assert len(rows) == 2
    assert all(0.85 < float(r.split("|")[5]) < 1.15 for r in rows)


def _zenoh_ok() -> bool:
    """Whether ``formation run`` is registered (the coordinator adapter is installed)."""
    import importlib.util

    return importlib.util.find_spec("coordinator.commands") is not None


@pytest.mark.slow
@pytest.mark.skipif(not _zenoh_ok(), reason="`formation run` (coordinator.commands) is not installed")
def test_zenoh_backend_gives_the_reference_rows(tmp_path: Path) -> None:
    out = tmp_path / "z"
    grid = ["--noise", "0,0.01", "--delay", "0,2", "--duration", "0.5", "--out", str(out)]
    z = sweep(*grid, "--backend", "zenoh", "--jobs", "2", "--port-base", "21420", "--no-report", timeout=240)
    assert z.returncode == 0, z.stderr
    r = sweep(*grid)
    assert r.returncode == 0, r.stderr
    lines = (out / "results.csv").read_text().splitlines()
    header = lines[0].split(",")
    rows = {tuple(c[2:11]): dict(zip(header, c, strict=True)) for c in (ln.split(",") for ln in lines[1:])
            if c[1] == "zenoh"}
    ref = {tuple(c[2:11]): dict(zip(header, c, strict=True)) for c in (ln.split(",") for ln in lines[1:])
           if c[1] == "reference"}
    assert len(rows) == len(ref) == 4
    assert rows.keys() == ref.keys()
    for key, row in rows.items():
        for column in ("rms_distance_error", "max_distance_error", "orientation_error_deg", "drift_speed"):
            assert row[column] == ref[key][column], (key, column)  # the same trajectory: the same floats
        assert row["converged"] == ref[key]["converged"]
    assert not (out / "zenoh-runs").exists()  # finished runs are cleaned up
    assert mentioning(str(out)) == []
    assert "## Backends" in (out / "report.md").read_text()


@pytest.mark.slow
@pytest.mark.skipif(not _zenoh_ok(), reason="`formation run` (coordinator.commands) is not installed")
@pytest.mark.parametrize(("sig", "code"),
                         [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGKILL, -signal.SIGKILL)])
def test_ctrl_c_stops_zenoh_runs_and_every_process(tmp_path: Path, sig: signal.Signals, code: int) -> None:
    """Ctrl-C (or a SIGTERM, exit 143) is forwarded to the runs; a sweep killed outright takes them
    along all the same."""
    out = tmp_path / "zi"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation", "sweep", RECTANGLE, "--backend", "zenoh", "--jobs", "2", "--seeds", "2",
         "--port-base", "21430", "--out", str(out), "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(mentioning(str(out))) < 4:  # the runs and their agents are up
            time.sleep(0.2)
        assert len(mentioning(str(out))) >= 4
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    deadline = time.monotonic() + 10
    while mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert mentioning(str(out)) == []
    assert (out / "results.csv").read_text().count("\n") == 1  # interrupted Zenoh runs are not results
