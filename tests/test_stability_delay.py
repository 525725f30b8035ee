"""The delayed sampled loop (formation.stability) against independent computations and simulations."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from experiments.blas import single_threaded_blas
from experiments.measure import measure
from formation.analysis import analyse
from formation.control import control_command
from formation.kinematics import local_to_world
from formation.metrics import measured_rate, target_errors
from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.sensing import measure as sense
from formation.spec import ControlSpec, DelaySpec, FormationSpec
from formation.stability import (
    companion,
    critical_delay,
    critical_scale,
    decay_rate,
    delayed_eigenvalues,
    delayed_loop,
    model_loop,
    spectral_radius,
)
from formation.theory import linearisation

FloatArray = NDArray[np.float64]
SPECS = Path(__file__).resolve().parent.parent / "specs"
RECTANGLE = SPECS / "rectangle_2d.toml"


@pytest.fixture(autouse=True, scope="module")
def _blas() -> None:
    single_threaded_blas()  # eigenvalues of ~100x100 matrices: BLAS threads only compete


def _field(spec: FormationSpec, own: FloatArray, neighbours: FloatArray) -> FloatArray:
    """World velocities when agent i's own position is ``own[i]`` and neighbour j reads ``neighbours[j]``."""
    m = compile_model(spec)
    noise = np.zeros(m.slot_desired.shape)
    z = np.where(m.slot_valid[..., None], sense(m.frames, own, neighbours[m.slot_index], noise), 0.0)
    c = spec.control
    u = control_command(z, m.slot_distance_sq, m.slot_desired, m.slot_oriented, c.shape_gain, c.orientation_gain)
    return local_to_world(m.frames, u)


@pytest.mark.parametrize("name", ["rectangle_2d.toml", "rectangle_2d_shape_only.toml", "tetrahedron_3d.toml"])
def test_self_and_neighbour_blocks_are_the_jacobians_of_the_law(name: str) -> None:
    spec = load_spec(SPECS / name)
    spec = spec.with_overrides(control=ControlSpec(1.3, 0.7), run=replace(spec.run, seed=5))  # random frames
    a = analyse(spec)
    loop = model_loop(a.model, a.target)
    p = a.target
    n, d = p.shape
    h = 1e-6
    J_own = np.zeros((n * d, n * d))
    J_nb = np.zeros((n * d, n * d))
    for k in range(n * d):
        e = np.zeros(n * d)
        e[k] = h
        de = e.reshape(n, d)
        J_own[:, k] = ((_field(spec, p + de, p) - _field(spec, p - de, p)) / (2 * h)).reshape(-1)
        J_nb[:, k] = ((_field(spec, p, p + de) - _field(spec, p, p - de)) / (2 * h)).reshape(-1)
    scale = np.abs(loop.A).max()
    assert np.abs(-J_own - loop.A).max() <= 1e-7 * scale
    assert np.abs(-J_nb - loop.B).max() <= 1e-7 * scale
    F = linearisation(p, a.model.edges, a.model.orient_edges, 1.3, 0.7)
    assert np.abs(loop.F - F).max() <= 1e-12 * scale


@pytest.mark.parametrize("delay", [0, 1, 3, 6])
def test_two_agent_spectrum_is_the_roots_of_the_characteristic_polynomials(delay: int) -> None:
    # Two agents, one edge of length L along x, shape only. Along the edge, with a = 2 dt k L^2:
    # relative r = x2 - x1:  r(k+1) = (1 - a) r(k) - a r(k - tau)   -> l^(tau+1) - (1-a) l^tau + a
    # sum     s = x1 + x2:  s(k+1) = (1 - a) s(k) + a s(k - tau)   -> (l^(tau+1) - (1-a) l^tau - a) / (l - 1)
    # across the edge nothing moves: 2 tau eigenvalues 0 (delay line) besides the trivial modes.
    L, k, dt = 1.5, 0.4, 0.05
    target = np.array([[0.0, 0.0], [L, 0.0]])
    loop = delayed_loop(target, np.array([[0, 1]]), np.zeros((0, 2), dtype=np.int64), shape_gain=k)
    a = 2 * dt * k * L * L

    def poly(sign: float) -> FloatArray:  # l^(tau+1) - (1 - a) l^tau + sign * a
        c = np.zeros(delay + 2)
        c[0] += 1.0
        c[1] -= 1.0 - a
        c[-1] += sign * a
        return c

    quotient, remainder = np.polydiv(poly(-1.0), np.array([1.0, -1.0]))
    assert abs(remainder[-1]) < 1e-12  # l = 1 (translation along the edge) is a root
    expected = np.concatenate([np.roots(poly(1.0)), np.roots(quotient) if quotient.size > 1 else []])
    got = delayed_eigenvalues(loop, dt, delay)
    assert got.size == expected.size + 2 * delay == 4 * (delay + 1) - 3
    unmatched = list(got)
    for root in expected:
        j = int(np.argmin([abs(root - g) for g in unmatched]))
        assert abs(root - unmatched[j]) < 1e-8, (root, unmatched)
        unmatched.pop(j)
    # the rest is the delay line across the edge: a Jordan block at 0, computed only to ~eps^(1/tau)
    assert all(abs(g) < 1e-2 for g in unmatched)
    assert spectral_radius(loop, dt, delay) == pytest.approx(float(np.max(np.abs(expected))), abs=1e-9)


def test_trivial_modes_are_exactly_one_and_are_removed() -> None:
    a = analyse(load_spec(RECTANGLE))
    loop = model_loop(a.model, a.target)
    full = np.linalg.eigvals(companion(loop, 0.01, 4))
    reduced = delayed_eigenvalues(loop, 0.01, 4)
    assert full.size - reduced.size == 2  # the two translations in 2-D with orientation control
    ones = np.sort(np.abs(full - 1.0))[:2]
    assert np.all(ones < 1e-10)
    assert np.min(np.abs(reduced - 1.0)) > 1e-3  # the slowest non-trivial mode (1 - dt*0.35-ish) survives


def test_undelayed_loop_matches_the_sampled_rates_of_formation_check() -> None:
    a = analyse(load_spec(RECTANGLE))
    loop = model_loop(a.model, a.target)
    dt = a.model.spec.run.dt
    assert decay_rate(spectral_radius(loop, dt, 0), dt) == pytest.approx(a.rates.discrete, rel=1e-9)
    assert critical_scale(loop, dt, 0, rel_tol=1e-10) == pytest.approx(a.rates.dt_max / dt, rel=1e-8)


def test_flip_boundaries_have_closed_forms() -> None:
    # At the eigenvalue -1 the characteristic equation l^tau (l I - I + hA) + hB = 0 becomes
    # h (A + B) = 2 I for even tau and h (A - B) = 2 I for odd tau: the critical dt*gain of a
    # period-2 oscillation is 2 / lambda_max(F) or 2 / lambda_max(A - B).
    a = analyse(load_spec(RECTANGLE))
    loop = model_loop(a.model, a.target)
    dt = 0.01
    even = 2.0 / (dt * np.linalg.eigvalsh(loop.A + loop.B).max())
    odd = 2.0 / (dt * np.linalg.eigvalsh(loop.A - loop.B).max())
    assert odd < even
    for tau in (1, 3, 5):
        assert critical_scale(loop, dt, tau, rel_tol=1e-9) == pytest.approx(odd, rel=1e-7)
    for tau in (2, 4):
        assert critical_scale(loop, dt, tau, rel_tol=1e-9) == pytest.approx(even, rel=1e-7)
    # the spec's own gain is below both: no delay up to 16 ticks destabilises the rectangle
    assert critical_delay(loop, dt, 16) is None
    # between the two bounds, odd delays are unstable and even ones are not
    between = loop.scaled(0.5 * (odd + even))
    assert critical_delay(between, dt, 6) == 1
    assert spectral_radius(between, dt, 2) < 1.0


def _run(spec: FormationSpec) -> tuple[bool | None, float | None]:
    """(stable, measured rate) of a reference run, measured as the sweep measures it."""
    a = analyse(spec)
    model = compile_model(spec)
    with np.errstate(all="ignore"):
        traj = simulate(model)
        m = measure(model, a.target, traj.t, traj.p, noisy=False, misaligned=False)
    return m.stable, m.measured_rate


@pytest.mark.parametrize("delay", [0, 1])
def test_simulations_just_below_and_above_the_predicted_gain_boundary(delay: int) -> None:
    spec = load_spec(RECTANGLE)
    a = analyse(spec)
    critical = critical_scale(model_loop(a.model, a.target), spec.run.dt, delay)
    run = replace(spec.run, duration=30.0)
    for factor, expected in ((0.98, True), (1.02, False)):
        g = factor * critical
        varied = spec.with_overrides(control=ControlSpec(g, g), delay=DelaySpec(delay), run=run)
        stable, _ = _run(varied)
        assert stable is expected, (delay, factor)


def test_simulations_on_both_sides_of_the_predicted_critical_delay() -> None:
    # gain 1.472 (between 2/(dt lambda_max(A-B)) and 2/(dt lambda_max(F))): the theory predicts the
    # critical delay 1, and stability again at delay 2 (a period-2 mode sees an even delay as none).
    spec = load_spec(RECTANGLE)
    a = analyse(spec)
    g = 1.472
    loop = model_loop(a.model, a.target).scaled(g)
    assert critical_delay(loop, spec.run.dt, 5) == 1
    for delay, expected in ((0, True), (1, False), (2, True)):
        varied = spec.with_overrides(control=ControlSpec(g, g), delay=DelaySpec(delay))
        stable, _ = _run(varied)
        assert stable is expected, delay
        assert (spectral_radius(loop, spec.run.dt, delay) < 1.0) is expected


@pytest.mark.parametrize("delay", [5, 20])
def test_predicted_rate_of_the_delayed_loop_matches_the_simulation(delay: int) -> None:
    spec = load_spec(RECTANGLE).with_overrides(delay=DelaySpec(delay))
    a = analyse(spec)
    predicted = decay_rate(spectral_radius(model_loop(a.model, a.target), spec.run.dt, delay), spec.run.dt)
    traj = simulate(compile_model(spec), stride=10)
    measured = measured_rate(traj.t, target_errors(a.model, a.target, traj.p))
    assert measured is not None
    assert measured == pytest.approx(predicted, rel=1e-3)
    # and the delay really slows the loop down (rate without delay 0.346 1/s)
    assert predicted < 0.9 * a.rates.discrete
