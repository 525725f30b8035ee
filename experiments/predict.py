"""The predicted columns of ``results.csv``: theory (:mod:`formation.stability`) for one point.

- ``predicted_rho``: spectral radius of the delayed loop's non-trivial modes (companion form).
- ``predicted_stable``: ``rho < 1``.
- ``predicted_rate`` (1/s): ``-ln(rho) / dt``, the slowest mode's rate (``<= 0``: unstable).
- ``predicted_rms_distance_error`` (m): ``sigma`` times the linear-response noise gain (``inf``
  when unstable; ignores loss and the second-order bias of the noise).
- ``predicted_orientation_error_deg``, ``predicted_drift_speed`` (m/s): the relative equilibrium
  of the loop with the point's compass error and delay (Newton), reduced like the measurement
  (:func:`experiments.measure.headline_orientation`); empty if Newton fails.

Predictions do not depend on the seed (random frames of non-orientation agents cancel, Lemma 2).

Robot models (``--dynamics``): the unicycle's projected points are single integrators to first
order, so its predictions are the single integrator's; the double integrator's delayed loop and
noise response go through its sampled plant (:meth:`formation.dynamics.Dynamics.sampled_plant`);
the relative equilibrium of a compass error is the same for every model (it moves at the
commanded velocity).

This theory is the paper's law's (its delayed loop's Jacobian, :mod:`formation.stability`). Under
another law (``--law``) only what the law's own linearisation gives is predicted: the sampled rate
and stability of the undelayed loop (``predicted_rate``, ``predicted_rho``, ``predicted_stable``
at ``delay = 0``); every other predicted cell is left empty rather than filled with the paper's
numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from experiments.measure import headline_orientation
from formation.metrics import orientation_errors_deg
from formation.model import FormationModel, compile_model
from formation.plugins import law_of, robot_of
from formation.spec import DEFAULT_LAW, FormationSpec
from formation.stability import decay_rate, misaligned_equilibrium, model_loop, noise_gain, spectral_radius

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Predicted:
    """The predicted columns of one point (``None`` = empty cell)."""

    rate: float | None
    rho: float | None
    stable: bool | None
    rms_distance_error: float | None
    orientation_error_deg: float | None
    drift_speed: float | None


def predict(spec: FormationSpec, target: FloatArray) -> Predicted:
    """Predictions for the run ``spec`` (a point applied to the sweep's spec) about ``target`` (n, d)."""
    model = compile_model(spec)
    if spec.control.law != DEFAULT_LAW:
        return _law_only(spec, model, target)
    loop = model_loop(model, target)
    dt, delay, sigma = spec.run.dt, spec.delay.steps, spec.noise.position_sigma
    plant = robot_of(spec).sampled_plant(dt)  # None: the single integrator's loop (the unicycle's, linearised)
    rho = spectral_radius(loop, dt, delay, plant)
    stable = rho < 1.0
    rms = 0.0 if sigma == 0.0 else (sigma * noise_gain(loop, dt, delay, plant) if stable else math.inf)
    orient: float | None
    drift: float | None
    try:
        eq = misaligned_equilibrium(model, target, delay=delay, dt=dt)
        orient = headline_orientation(orientation_errors_deg(model, eq.positions)[None, :])
        drift = float(np.linalg.norm(eq.velocity))
    except ArithmeticError:
        orient = drift = None
    return Predicted(decay_rate(rho, dt), rho, stable, rms, orient, drift)


def _law_only(spec: FormationSpec, model: FormationModel, target: FloatArray) -> Predicted:
    """What the law's own linearisation predicts (the undelayed sampled loop only)."""
    lin = law_of(spec).linearisation(model, target)
    if lin is None or spec.delay.steps != 0:
        return Predicted(None, None, None, None, None, None)
    r = robot_of(spec).rates(lin.F, lin.trivial, spec.run.dt)
    rho = float(np.exp(-r.discrete * spec.run.dt)) if np.isfinite(r.discrete) else 0.0
    return Predicted(r.discrete, rho, rho < 1.0, None, None, None)


def noise_band(spec: FormationSpec, target: FloatArray, samples: int, z: float = 1.6449) -> tuple[float, float] | None:
    """The predicted 5-95 % band (m) of a run's measured RMS distance error at the point ``spec``
    (its noise, delay, dt, gains), from :func:`formation.stability.noise_spread` over ``samples``
    steady-state ticks (Gaussian approximation of the mean square, ``z`` = its 95 % quantile);
    None where there is no prediction (another law, no noise, an unstable loop)."""
    from formation.stability import noise_spread

    sigma = spec.noise.position_sigma
    if spec.control.law != DEFAULT_LAW or sigma == 0.0:
        return None
    model = compile_model(spec)
    loop = model_loop(model, target)
    gain, rel = noise_spread(loop, spec.run.dt, spec.delay.steps, samples, robot_of(spec).sampled_plant(spec.run.dt))
    if not (math.isfinite(gain) and math.isfinite(rel)):
        return None
    mean_sq = (sigma * gain) ** 2
    return float(np.sqrt(max(mean_sq * (1.0 - z * rel), 0.0))), float(np.sqrt(mean_sq * (1.0 + z * rel)))

