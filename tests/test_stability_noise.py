"""Measurement noise: the linear-response slope of the distance error against simulations."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from experiments.blas import single_threaded_blas
from formation.analysis import analyse
from formation.metrics import distance_errors
from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.spec import DelaySpec, FormationSpec, NoiseSpec
from formation.stability import model_loop, noise_gain

RECTANGLE = Path(__file__).resolve().parent.parent / "specs" / "rectangle_2d.toml"
SEEDS = range(4)


@pytest.fixture(autouse=True, scope="module")
def _blas() -> None:
    single_threaded_blas()


def _at_target(spec: FormationSpec) -> FormationSpec:
    """The spec started at its target, so the whole run is stationary."""
    target = analyse(spec).target
    ids = sorted(a.id for a in spec.agents)
    return replace(spec, agents=tuple(replace(a, position=tuple(target[ids.index(a.id)])) for a in spec.agents))


def _rms(spec: FormationSpec, sigma: float, delay: int) -> float:
    """RMS distance error over seeds, after the first 2 s, of 20 s runs."""
    squares = []
    for seed in SEEDS:
        varied = spec.with_overrides(noise=NoiseSpec(sigma), delay=DelaySpec(delay),
                                     run=replace(spec.run, duration=20.0, seed=seed))
        model = compile_model(varied)
        traj = simulate(model)
        e = distance_errors(model, traj.p[200:])
        squares.append(np.mean(e * e))
    return float(np.sqrt(np.mean(squares)))


@pytest.mark.parametrize("delay", [0, 5])
def test_stationary_distance_error_matches_the_linear_response(delay: int) -> None:
    spec = _at_target(load_spec(RECTANGLE))
    a = analyse(spec)
    gain = noise_gain(model_loop(a.model, a.target), spec.run.dt, delay)
    sigma = 0.004
    measured = _rms(spec, sigma, delay)
    assert measured / sigma == pytest.approx(gain, rel=0.06)
    # proportional at small noise: twice the noise, twice the error (same random numbers)
    assert _rms(spec, 2 * sigma, delay) / measured == pytest.approx(2.0, rel=0.01)


def test_delay_amplifies_the_noise_response() -> None:
    a = analyse(load_spec(RECTANGLE))
    loop = model_loop(a.model, a.target)
    gains = [noise_gain(loop, 0.01, d) for d in (0, 2, 5, 10)]
    assert all(x < y for x, y in itertools.pairwise(gains))
    # an unstable loop has no stationary response
    assert noise_gain(loop.scaled(1.6), 0.01, 0) == float("inf")
