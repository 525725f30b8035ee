"""The robot models' theory (docs/theory.md, "Robot dynamics"), in numbers.

Every model brings the paper's rectangle and a hexagon (and the double integrator the
tetrahedron) to the target ``formation check`` realises, at the rate it predicts for that model;
the double integrator's closed forms (its modes, its sampled-stability limit, its delayed loop)
against independent computations and the reference simulator; the unicycle's centres, limits and
first-order single-integrator behaviour. Expected values come from closed forms or from the
analysis of the spec, never from the simulator's output. Reference runs only (no processes).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

import formation
from formation.analysis import analyse
from formation.metrics import distance_errors
from formation.plugins import load_spec, robot_of, with_dynamics
from formation.robots.double_integrator import continuous_rate, sampled_mode
from formation.spec import DelaySpec, FormationSpec
from formation.stability import decay_rate, model_loop, spectral_radius
from tests.conftest import SPECS


def under(base: str, model: str, **values: Any) -> FormationSpec:
    return with_dynamics(load_spec(SPECS / f"{base}.toml"), model, **values)


@pytest.mark.parametrize(("base", "model"), [
    ("rectangle_2d", "unicycle"), ("rectangle_2d", "double-integrator"),
    ("hexagon_2d", "unicycle"), ("hexagon_2d", "double-integrator"),
    ("tetrahedron_3d", "double-integrator"),
])
def test_every_model_reaches_the_single_integrators_target_at_the_predicted_rate(base: str, model: str) -> None:
    spec = under(base, model)
    checked = analyse(spec)  # what `formation check` prints for this model
    result = formation.simulate(spec, analysis=checked)
    summary, final = result.summary, result.trajectory.p[-1]
    tol = spec.run.tolerance
    assert summary["converged"] is True
    assert summary["dynamics"] == model
    # the single integrator's target: the one formation check realises from the same initial positions
    single = analyse(load_spec(SPECS / f"{base}.toml"))
    np.testing.assert_array_equal(checked.target, single.target)
    target = single.target
    np.testing.assert_allclose(final - final.mean(axis=0), target - target.mean(axis=0), rtol=0, atol=tol)
    if model == "double-integrator":  # no limits: the commands still sum to zero, so the centroid stays (Lemma 1)
        np.testing.assert_allclose(final, target, rtol=0, atol=tol)
    assert summary["measured_rate"] == pytest.approx(checked.rates.discrete, rel=0.05)
    lam = single.rates.eigenvalues[single.rates.trivial:]
    # the predicted sampled rate, independently: -ln(rho)/dt with rho the spectral radius of one
    # period's map per non-trivial mode, built here from the discrete-time semantics
    rate = -math.log(sampled_radius(spec, model, lam)) / spec.run.dt
    assert summary["predicted_rate_discrete"] == pytest.approx(rate, rel=1e-9)
    if model == "unicycle":  # the projected points are single integrators to first order
        assert checked.rates.discrete == single.rates.discrete
    else:
        k = robot_of(spec).values["tracking_gain"]
        assert checked.rates.continuous == pytest.approx(min(continuous_rate(float(x), float(k)) for x in lam),
                                                         rel=1e-12)
        assert checked.rates.continuous != pytest.approx(single.rates.continuous, rel=1e-3)


def sampled_radius(spec: FormationSpec, model: str, lam: np.ndarray[Any, Any]) -> float:
    """Spectral radius of one period of the linearised loop on the non-trivial modes ``lam`` of F:
    the single integrator (and the unicycle's projected points, to first order) ``x' = x - dt lam x``;
    the double integrator ``a = k_v (w - v)``, ``w = -lam x``, ``x' = x + dt v + dt^2/2 a``,
    ``v' = v + dt a`` (its map's columns are the images of (1, 0) and (0, 1)), plus the velocity
    loop's own mode ``1 - dt k_v`` of the trivial motions."""
    dt = spec.run.dt
    if model != "double-integrator":
        return max(abs(1.0 - dt * float(x)) for x in lam)
    k = float(robot_of(spec).values["tracking_gain"])

    def step(x: float, v: float, mode: float) -> tuple[float, float]:
        a = k * (-mode * x - v)
        return x + dt * v + 0.5 * dt * dt * a, v + dt * a

    radii = [float(np.max(np.abs(np.linalg.eigvals(np.array([step(1.0, 0.0, float(x)), step(0.0, 1.0, float(x))]).T))))
             for x in lam]
    return max(abs(1.0 - dt * k), *radii)


def test_the_double_integrators_modes_are_the_roots_of_its_characteristic_polynomial() -> None:
    """Independent: the slower root of s^2 + k s + k lambda by numpy's polynomial roots."""
    rng = np.random.default_rng(4)
    for lam, k in zip(rng.uniform(0.01, 50.0, 200), rng.uniform(0.1, 100.0, 200), strict=True):
        roots = np.roots([1.0, k, k * lam])
        assert continuous_rate(float(lam), float(k)) == pytest.approx(-float(np.max(roots.real)), rel=1e-9)
    assert continuous_rate(1.0, 1e9) == pytest.approx(1.0, rel=1e-6)  # k_v -> inf: the single integrator's rate


@pytest.mark.parametrize("gain", [3.0, 10.0, 100.0])
def test_the_sampled_rate_per_mode_equals_the_delayed_loops_companion(gain: float) -> None:
    """Two computations of the double integrator's sampled rate: per eigenvalue of F (2 x 2 maps,
    formation check) and the whole sampled plant in the delayed loop's companion form at delay 0
    (formation.stability, the sweeps' predictions), on the quotient by the trivial motions."""
    spec = under("rectangle_2d", "double-integrator", tracking_gain=gain)
    a = analyse(spec)
    loop = model_loop(a.model, a.target)
    rho = spectral_radius(loop, spec.run.dt, 0, robot_of(spec).sampled_plant(spec.run.dt))
    assert a.rates.discrete == pytest.approx(decay_rate(rho, spec.run.dt), rel=1e-9)


@pytest.mark.parametrize("gain", [50.0, 300.0])
def test_the_sampled_stability_limit_is_the_smaller_of_2_over_k_v_and_2_over_lambda_max(gain: float) -> None:
    spec = under("rectangle_2d", "double-integrator", tracking_gain=gain)
    a = analyse(spec)
    lam = a.rates.eigenvalues[a.rates.trivial:]
    limit = min(2.0 / gain, 2.0 / float(lam.max()))
    assert a.rates.dt_max == pytest.approx(limit, rel=1e-12)

    def radius(dt: float) -> float:
        modes = [float(np.max(np.abs(np.linalg.eigvals(sampled_mode(float(x), gain, dt))))) for x in lam]
        return max(abs(1.0 - dt * gain), *modes)

    assert radius(0.99 * limit) < 1.0 < radius(1.01 * limit)


def test_the_reference_is_stable_below_dt_max_and_diverges_above() -> None:
    """k_v = 150 makes 2 / k_v = 0.0133 s the binding limit (2 / lambda_max = 0.0147 s)."""
    spec = under("rectangle_2d", "double-integrator", tracking_gain=150.0)
    dt_max = analyse(spec).rates.dt_max
    assert dt_max == pytest.approx(2.0 / 150.0, rel=1e-12)
    ends = []
    for dt in (0.975 * dt_max, 1.03 * dt_max):
        run = spec.with_overrides(run=replace(spec.run, dt=dt, duration=1500 * dt))
        with np.errstate(all="ignore"):
            p = formation.simulate(run).trajectory.p[-1]
        ends.append(float(np.max(np.abs(distance_errors(analyse(run).model, p)))) if np.all(np.isfinite(p))
                    else math.inf)
    assert ends[0] < 1e-3
    assert not ends[1] < 1.0


def test_a_delay_of_one_tick_destabilises_the_double_integrator_at_k_v_10_as_its_delayed_loop_predicts() -> None:
    """The lightly damped fast modes (zeta = k_v / (2 sqrt(k_v lambda_max)) = 0.14) have no phase
    margin for 10 ms; at k_v = 100 they are damped and two ticks of delay only slow the loop."""
    for gain, delay, stable in ((10.0, 0, True), (10.0, 1, False), (100.0, 2, True)):
        spec = under("rectangle_2d", "double-integrator", tracking_gain=gain).with_overrides(delay=DelaySpec(delay))
        a = analyse(spec)
        loop = model_loop(a.model, a.target)
        rho = spectral_radius(loop, spec.run.dt, delay, robot_of(spec).sampled_plant(spec.run.dt))
        assert (rho < 1.0) is stable, (gain, delay, rho)
        result = formation.simulate(spec, analysis=a, stride=100)
        errors = [float(np.max(np.abs(distance_errors(a.model, p)))) for p in result.trajectory.p]
        if stable:
            assert result.summary["converged"] is True
            assert result.summary["measured_rate"] == pytest.approx(decay_rate(rho, spec.run.dt), rel=0.05)
        else:
            assert min(errors[len(errors) // 2:]) > 0.01  # no settling: it keeps oscillating to the end


def test_the_unicycles_centres_settle_behind_the_reported_points_and_its_limits_hold() -> None:
    """Near the target u -> 0, so v, omega -> 0: the headings freeze, the centres c = q - l (cos,
    sin) stop l behind the reported points (their formation is off by at most 2 l per edge), and
    with limits each period turns at most dt omega_max and moves the centre at most dt v_max."""
    ell, v_max, omega_max = 0.3, 0.8, 2.0
    spec = under("rectangle_2d", "unicycle", projection_distance=ell, max_forward_speed=v_max,
                 max_turn_rate=omega_max)
    a = analyse(spec)
    traj = formation.simulate(spec, analysis=a).trajectory
    assert traj.s is not None
    theta = traj.s[..., 0]
    centres = robot_of(spec).body_points(traj.p, traj.s)
    dt = spec.run.dt
    assert np.max(np.abs(np.diff(theta, axis=0))) <= dt * omega_max * (1 + 1e-12)
    assert np.max(np.linalg.norm(np.diff(centres, axis=0), axis=2)) <= dt * v_max * (1 + 1e-12)
    late = int(5.0 / dt)  # the last 5 s
    assert np.max(np.abs(theta[-1] - theta[-late])) < 1e-6
    assert np.max(np.linalg.norm(centres[-1] - centres[-late], axis=1)) < 1e-6
    np.testing.assert_allclose(np.linalg.norm(traj.p[-1] - centres[-1], axis=1), ell, rtol=1e-12)
    centre_errors = np.abs(np.linalg.norm(centres[-1][a.model.edges[:, 1]] - centres[-1][a.model.edges[:, 0]], axis=1)
                           - a.model.distances)
    assert 1e-6 < float(centre_errors.max()) <= 2 * ell
    assert float(np.max(np.abs(distance_errors(a.model, traj.p[-1])))) < spec.run.tolerance
