"""What a sweep measures on one run's trajectory (the ``results.csv`` measured columns).

All from world-frame positions with the functions of :mod:`formation.metrics`. The *steady state*
is the last 20 % of the run (:data:`TAIL`). Definitions:

- ``converged``: the criterion of ``summary.json`` (:func:`formation.metrics.summarise`: final
  distance, orientation and target errors within the spec's tolerance).
- ``stable`` (noise-free runs only, else empty): the motion settles. With ``w(k)`` the RMS over
  agents of each agent's velocity minus the mean velocity (zero at an equilibrium and at a
  relative equilibrium that drifts as a whole), the run is stable if it converged, or if
  ``max w`` over the last 5 % of the run is at most :data:`SETTLE_RATIO` times ``max w`` over
  the 5 % that start the steady state (80-85 %), or below :data:`SETTLED_SPEED`. A sustained
  oscillation (limit cycle) or growth is not stable.
- ``diverged``: the positions blew up (non-finite, or the formation grew past
  :data:`BLOWUP_FACTOR` times its size; the run is then stopped early).
- ``rms_distance_error``, ``max_distance_error`` (m): RMS and max of ``|z_k| - d_k`` over edges
  and steady-state samples.
- ``orientation_error_deg``: per orientation edge, the mean over the steady state of the signed
  (2-D; unsigned in 3-D) orientation error; the edge with the largest magnitude is reported.
- ``drift_speed`` (m/s): speed of the centroid over the steady state.
- ``time_to_1pct`` (s): first time the distance to the nearest target point is at most 1 % of the
  initial one (empty if never).
- ``measured_rate`` (1/s): :func:`formation.metrics.measured_rate` of that distance, for stable
  runs without noise or compass error (whose error has a floor); empty otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.metrics import distance_errors, measured_rate, orientation_errors_deg, summarise, target_errors
from formation.model import FormationModel

FloatArray = NDArray[np.float64]

#: Fraction of the run that is the steady state.
TAIL = 0.2
#: Stable when the late relative-velocity envelope is at most this fraction of the early one.
SETTLE_RATIO = 0.9
#: Relative velocities (m/s) below this times the largest edge length count as settled.
SETTLED_SPEED = 1e-9
#: A formation this many times larger than its initial size (or its largest edge) has blown up.
BLOWUP_FACTOR = 1e3
#: Target errors are evaluated on at most about this many samples (the time resolution of
#: ``time_to_1pct`` is the run's duration over this).
TARGET_SAMPLES = 2000


@dataclass(frozen=True)
class Measured:
    """The measured columns of one run (see the module docstring; ``None`` = empty cell)."""

    converged: bool
    stable: bool | None
    diverged: bool
    rms_distance_error: float
    max_distance_error: float
    orientation_error_deg: float | None
    drift_speed: float | None
    time_to_1pct: float | None
    measured_rate: float | None


def size_of(model: FormationModel) -> float:
    """The formation's scale (m): the larger of its largest edge and its initial spread."""
    p0 = model.positions0
    spread = float(np.max(np.linalg.norm(p0 - p0.mean(axis=0), axis=1)))
    return max(float(model.distances.max()), spread)


def blown_up(model: FormationModel, positions: FloatArray) -> bool:
    """Whether ``positions`` (n, d) are non-finite or :data:`BLOWUP_FACTOR` times too spread out."""
    if not np.all(np.isfinite(positions)):
        return True
    spread = float(np.max(np.abs(positions - positions.mean(axis=0))))
    return spread > BLOWUP_FACTOR * size_of(model)


def headline_orientation(errors_deg: FloatArray) -> float | None:
    """Per-edge means of ``errors_deg`` (T, mo); the one with the largest magnitude (signed)."""
    if errors_deg.shape[-1] == 0:
        return None
    means = errors_deg.reshape(-1, errors_deg.shape[-1]).mean(axis=0)
    return float(means[int(np.argmax(np.abs(means)))])


#: The measurement of a run that blew up.
DIVERGED = Measured(False, False, True, math.inf, math.inf, None, None, None, None)


def _relative_speed(p: FloatArray, t: FloatArray) -> FloatArray:
    """RMS over agents of ``v_i - mean(v)`` between consecutive samples, shape (T-1,), m/s."""
    v = np.diff(p, axis=0) / np.diff(t)[:, None, None]
    rel = v - v.mean(axis=1, keepdims=True)
    out: FloatArray = np.sqrt(np.mean(np.sum(rel * rel, axis=-1), axis=-1))
    return out


def settles(model: FormationModel, t: FloatArray, p: FloatArray) -> bool:
    """The ``stable`` criterion on the steady-state part ``t`` (W,), ``p`` (W, n, d) of a run."""
    w = _relative_speed(p, t)
    if w.size < 4:
        return bool(np.all(np.isfinite(w)))
    tw = t[1:]
    span = tw[-1] - t[0]
    early = w[tw <= t[0] + 0.25 * span]
    late = w[tw >= tw[-1] - 0.25 * span]
    e_early = float(early.max()) if early.size else float(w[0])
    e_late = float(late.max())
    return e_late <= SETTLED_SPEED * size_of(model) or e_late <= SETTLE_RATIO * e_early


def measure(
    model: FormationModel, target: FloatArray, t: FloatArray, p: FloatArray, *,
    noisy: bool, misaligned: bool, aborted: bool = False,
) -> Measured:
    """Measure a run: ``t`` (T,) s and ``p`` (T, n, d) world positions, ``p[0]`` the initial state.

    ``target`` (n, d) is the aligned target of the spec (``formation check``'s); ``noisy``: the run
    had measurement noise; ``misaligned``: compass error; ``aborted``: the run was stopped because
    it blew up (``p`` ends there).
    """
    if aborted or blown_up(model, p[-1]):
        return DIVERGED
    t_end = float(t[-1])
    tail = np.flatnonzero(t >= t_end - TAIL * (t_end - float(t[0])))
    pt, tt = p[tail], t[tail]
    de = distance_errors(model, pt)
    rms = float(np.sqrt(np.mean(de * de)))
    worst = float(np.max(np.abs(de)))
    orient = headline_orientation(orientation_errors_deg(model, pt))
    span = float(tt[-1] - tt[0])
    drift = float(np.linalg.norm(pt[-1].mean(axis=0) - pt[0].mean(axis=0)) / span) if span > 0 else None

    summary = summarise(
        model, target, t[[0, -1]], p[[0, -1]], backend="reference", predicted_rate=0.0, predicted_rate_discrete=0.0,
        reflected=None, wall_time_s=0.0, ticks=0,  # (only `converged` is read)
    )
    converged = bool(summary["converged"])

    step = max(1, (len(t) - 1) // TARGET_SAMPLES)
    sub = np.unique(np.concatenate([np.arange(0, len(t), step), [len(t) - 1]]))
    err = target_errors(model, target, p[sub])
    reached = np.flatnonzero(err <= 0.01 * err[0]) if err[0] > 0 else np.array([0])
    time_1pct = float(t[sub][reached[0]]) if reached.size else None

    stable: bool | None = None
    if not noisy:
        stable = converged or settles(model, tt, pt)
    rate = None
    if stable and not misaligned:
        rate = measured_rate(t[sub], err)
    return Measured(converged, stable, False, rms, worst, orient, drift, time_1pct, rate)
