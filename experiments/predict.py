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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from experiments.measure import headline_orientation
from formation.metrics import orientation_errors_deg
from formation.model import compile_model
from formation.spec import FormationSpec
from formation.stability import decay_rate, misaligned_equilibrium, model_loop, noise_gain, spectral_radius

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Predicted:
    """The predicted columns of one point (``None`` = empty cell)."""

    rate: float
    rho: float
    stable: bool
    rms_distance_error: float
    orientation_error_deg: float | None
    drift_speed: float | None


def predict(spec: FormationSpec, target: FloatArray) -> Predicted:
    """Predictions for the run ``spec`` (a point applied to the sweep's spec) about ``target`` (n, d)."""
    model = compile_model(spec)
    loop = model_loop(model, target)
    dt, delay, sigma = spec.run.dt, spec.delay.steps, spec.noise.position_sigma
    rho = spectral_radius(loop, dt, delay)
    stable = rho < 1.0
    rms = 0.0 if sigma == 0.0 else (sigma * noise_gain(loop, dt, delay) if stable else math.inf)
    orient: float | None
    drift: float | None
    try:
        eq = misaligned_equilibrium(model, target, delay=delay, dt=dt)
        orient = headline_orientation(orientation_errors_deg(model, eq.positions)[None, :])
        drift = float(np.linalg.norm(eq.velocity))
    except ArithmeticError:
        orient = drift = None
    return Predicted(decay_rate(rho, dt), rho, stable, rms, orient, drift)
