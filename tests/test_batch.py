"""The batched reference (:mod:`formation.batch`, ``formation sweep --backend batched``,
``formation.simulate_batch``): the numbers of the per-run reference, bit for bit.

The expected values are the per-run reference's own (:func:`formation.reference.simulate`, or
``--backend reference``): the batched path is a second evaluation of the same semantics.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.grid import Point, apply_point
from formation.batch import batch_key, simulate_models
from formation.frames import STREAM_LOSS, STREAM_NOISE, agent_rng
from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.sensing import DRAW_BLOCK, SensorStreams
from tests.conftest import SPECS

ROOT = Path(__file__).resolve().parent.parent
RECTANGLE = SPECS / "rectangle_2d.toml"
#: Every axis with two values (noise, delay, loss, compass error, gain, law, robot model), 3 seeds.
GRID = ["--noise", "0,0.02", "--delay", "0,3", "--loss", "0,0.2", "--misalign-deg", "0,4", "--gain", "1,1.4",
        "--law", "sun2017,displacement", "--dynamics", "single-integrator,unicycle", "--seeds", "3",
        "--duration", "1.5"]


def sweep(out: Path, *args: str, spec: Path = RECTANGLE) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation", "sweep", str(spec), "--out", str(out), "--no-report",
                           "--quiet", *args], capture_output=True, text=True, timeout=600, cwd=ROOT,
                          stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("ticks", [1, 7, DRAW_BLOCK, 3 * DRAW_BLOCK + 5])
def test_a_stream_drawn_at_once_equals_the_stream_drawn_tick_by_tick(ticks: int) -> None:
    """The two generator methods the sensors use, ``standard_normal`` and ``random``: one call for
    the whole run gives the numbers of one call per tick (what makes whole-run draws legal)."""
    k, d = 3, 2
    whole = SensorStreams(11, 4, k, d, 0.05, 0.2).draw(ticks)
    stepwise = SensorStreams(11, 4, k, d, 0.05, 0.2)
    steps = [stepwise.draw(1) for _ in range(ticks)]
    assert np.array_equal(whole[0], np.concatenate([s[0] for s in steps]))
    assert np.array_equal(whole[1], np.concatenate([s[1] for s in steps]))
    # and the raw generator methods themselves, against numpy's own generator of the same seed
    a, b = agent_rng(11, 4, STREAM_NOISE), agent_rng(11, 4, STREAM_NOISE)
    assert np.array_equal(a.standard_normal((ticks, k, d)),
                          np.stack([b.standard_normal((k, d)) for _ in range(ticks)]))
    a, b = agent_rng(11, 4, STREAM_LOSS), agent_rng(11, 4, STREAM_LOSS)
    assert np.array_equal(a.random((ticks, k)), np.stack([b.random(k) for _ in range(ticks)]))


@pytest.mark.parametrize("draw_bytes", [1, 64 * 2**20])  # blocks of 256 ticks; the whole run at once
def test_every_law_and_robot_model_batched_equal_the_reference_bit_for_bit(draw_bytes: int,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import formation.batch

    monkeypatch.setattr(formation.batch, "DRAW_BYTES", draw_bytes)
    spec = load_spec(RECTANGLE)
    groups: dict[tuple[object, ...], list[object]] = {}
    for law in ("sun2017", "displacement", "bearing", "orientation-alignment"):
        for dynamics in ("single-integrator", "unicycle", "double-integrator"):
            for seed in range(3):
                for noise, delay, loss, deg, gain in ((0.0, 0, 0.0, 0.0, 1.0), (0.02, 3, 0.1, 5.0, 1.0),
                                                      (0.01, 0, 0.3, 0.0, 1.5), (0.0, 6, 0.0, 2.0, 1.0)):
                    point = Point(noise, delay, loss, deg, "alternating" if deg else "none", gain, 0.01, law,
                                  dynamics)
                    run = apply_point(spec, point, seed, 3.0)  # 300 ticks: two blocks of 256
                    groups.setdefault(batch_key(run), []).append(run)
    assert len(groups) == 24  # 4 laws x 3 models x 2 gains: what cannot share a batch
    for runs in groups.values():
        models = [compile_model(r) for r in runs]  # type: ignore[arg-type]
        with np.errstate(all="ignore"):
            batch = simulate_models(models, stride=3)
            for b, model in enumerate(models):
                ref = simulate(model, stride=3)
                t, p = batch.run(b)
                assert t.tobytes() == ref.t.tobytes()
                assert p.tobytes() == ref.p.tobytes(), (model.spec.control.law, model.spec.dynamics.model, b)
                assert np.array_equal(batch.lost[b], ref.lost)
                if ref.s is not None:
                    assert batch.s is not None
                    assert np.ascontiguousarray(batch.s[b]).tobytes() == ref.s.tobytes()


def test_sweep_results_are_byte_identical_batched_and_run_by_run(tmp_path: Path) -> None:
    batched = sweep(tmp_path / "b", *GRID, "--backend", "batched", "--jobs", "2")
    assert batched.returncode == 0, batched.stderr
    assert batched.stderr == ""
    reference = sweep(tmp_path / "r", *GRID, "--backend", "reference", "--jobs", "2")
    assert reference.returncode == 0, reference.stderr
    got, want = (tmp_path / "b" / "results.csv").read_bytes(), (tmp_path / "r" / "results.csv").read_bytes()
    assert len(want.splitlines()) == 1 + 2**5 * 2 * 2 * 3
    assert got == want
    # a batched sweep resumes a per-run one (the same rows): nothing left to do
    again = sweep(tmp_path / "r", *GRID, "--backend", "batched", "--jobs", "1")
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "r" / "results.csv").read_bytes() == want


def test_a_law_that_cannot_batch_runs_run_by_run_and_says_so_once(tmp_path: Path) -> None:
    text = RECTANGLE.read_text().replace("orientation_gain = 1.0\n", "").replace(
        "[control]", '[control]\nlaw = "tests.laws_for_tests:UnbatchedDisplacement"')
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    grid = ["--noise", "0,0.02", "--law", "sun2017,tests.laws_for_tests:UnbatchedDisplacement", "--seeds", "2",
            "--duration", "1"]
    batched = subprocess.run([sys.executable, "-m", "formation", "sweep", str(spec), "--out", str(tmp_path / "b"),
                              "--no-report", *grid, "--jobs", "1"], capture_output=True, text=True, timeout=300,
                             cwd=ROOT, stdin=subprocess.DEVNULL)
    assert batched.returncode == 0, batched.stderr
    lines = [ln for ln in batched.stderr.splitlines() if ln.strip()]
    assert lines == ["formation sweep: runs that cannot batch (law 'tests.laws_for_tests:UnbatchedDisplacement' "
                     "declares batchable = False) run one by one"]
    reference = subprocess.run([sys.executable, "-m", "formation", "sweep", str(spec), "--out",
                                str(tmp_path / "r"), "--no-report", "--quiet", *grid, "--jobs", "1", "--backend",
                                "reference"], capture_output=True, text=True, timeout=300, cwd=ROOT,
                               stdin=subprocess.DEVNULL)
    assert reference.returncode == 0, reference.stderr
    assert (tmp_path / "b" / "results.csv").read_bytes() == (tmp_path / "r" / "results.csv").read_bytes()


def test_simulate_batch_gives_stacked_trajectories_and_metrics() -> None:
    import formation

    spec = formation.load_spec(RECTANGLE)
    out = formation.simulate_batch(spec, seeds=[0, 1, 2], overrides={"noise": [0.0, 0.01], "delay": [0, 2]},
                                   duration=2.0)
    assert out.p.shape == (12, 201, 4, 2)
    assert len(out.runs) == 12
    assert set(out.metrics) >= {"rms_distance_error", "converged", "time_to_1pct"}
    assert all(v.shape == (12,) for v in out.metrics.values())
    assert [(r["noise"], r["delay"], r["seed"]) for r in out.runs[:4]] == [(0.0, 0, 0), (0.0, 0, 1), (0.0, 0, 2),
                                                                          (0.0, 2, 0)]
    # each run is the per-run reference's, on the spec it says it ran
    for b in (0, 7, 11):
        run = out.specs[b]
        assert (run.noise.position_sigma, run.delay.steps, run.run.seed) == (out.runs[b]["noise"],
                                                                              out.runs[b]["delay"], out.runs[b]["seed"])
        ref = simulate(compile_model(run))
        assert out.p[b].tobytes() == ref.p.tobytes()
    noisy = np.array([r["noise"] > 0 for r in out.runs])
    assert np.all(out.metrics["rms_distance_error"][noisy] > out.metrics["rms_distance_error"][~noisy])


def test_many_seeds_give_percentile_bands_beside_the_theorys_spread(tmp_path: Path) -> None:
    out = tmp_path / "bands"
    done = subprocess.run([sys.executable, "-m", "formation", "sweep", str(RECTANGLE), "--out", str(out), "--quiet",
                           "--noise", "0,0.02", "--seeds", "20", "--duration", "20"], capture_output=True, text=True,
                          timeout=600, cwd=ROOT, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr
    report = (out / "report.md").read_text()
    assert "band: 5-95 % of the seeds" in report or "5-95 % range of the seeds around their median" in report
    rows = [ln.split("|")[1:-1] for ln in report.splitlines() if ln.startswith("| 0 | 0.02 | 20 |")]
    assert len(rows) == 1, report
    median = float(rows[0][3])
    lo, hi = (float(x) for x in rows[0][4].split(".."))
    p_lo, p_hi = (float(x) for x in rows[0][6].split(".."))
    # the theory's 5-95 % range of a run's RMS (linear response, Gaussian errors) holds the seeds'
    # median, and the seeds' range overlaps it (20 seeds: their percentiles are themselves noisy)
    assert p_lo < median < p_hi
    assert lo < p_hi
    assert p_lo < hi


def test_a_law_with_only_its_per_agent_form_runs_run_by_run_and_equals_the_reference(tmp_path: Path) -> None:
    law = "tests.laws_for_tests:AgentOnlyDisplacement"
    spec = tmp_path / "spec.toml"
    spec.write_text(RECTANGLE.read_text().replace("orientation_gain = 1.0\n", "").replace(
        "[control]", f'[control]\nlaw = "{law}"'))
    grid = ["--noise", "0,0.02", "--seeds", "2", "--duration", "1", "--no-report", "--jobs", "1"]
    runs = {backend: subprocess.run([sys.executable, "-m", "formation", "sweep", str(spec), "--out",
                                     str(tmp_path / backend), *grid, "--backend", backend], capture_output=True,
                                    text=True, timeout=300, cwd=ROOT, stdin=subprocess.DEVNULL)
            for backend in ("batched", "reference")}
    assert all(r.returncode == 0 for r in runs.values()), [r.stderr for r in runs.values()]
    lines = [ln for ln in runs["batched"].stderr.splitlines() if ln.strip()]
    assert lines == [f"formation sweep: runs that cannot batch (law {law!r} has only its per-agent form (the "
                     "reference loops over its agents)) run one by one"]
    assert (tmp_path / "batched" / "results.csv").read_bytes() == (tmp_path / "reference" / "results.csv").read_bytes()
