"""Error measures of a trajectory, the measured convergence rate and the output summary.

All functions take world-frame positions; ``(T, n, d)`` arrays are trajectories.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formation.model import FormationModel
from formation.rigidity import edge_vectors, procrustes_align
from formation.summary import Backend, Summary

FloatArray = NDArray[np.float64]


def distance_errors(model: FormationModel, positions: FloatArray) -> FloatArray:
    """``|z_k| - d_k`` per edge (m): positions (..., n, d) -> (..., m)."""
    out: FloatArray = np.linalg.norm(edge_vectors(positions, model.edges), axis=-1) - model.distances
    return out


def orientation_errors_deg(model: FormationModel, positions: FloatArray) -> FloatArray:
    """Angle between ``p_j - p_i`` and the desired vector per orientation edge (degrees).

    2-D: signed, in (-180, 180] (the paper's Fig. 5 ``phi_12`` with atan2, which is well
    defined at the target where the paper's arctan of a ratio divides by zero); 3-D: unsigned.
    Shape (..., mo).
    """
    z = edge_vectors(positions, model.orient_edges)
    v = np.broadcast_to(model.orient_vectors, z.shape)
    dot = np.sum(z * v, axis=-1)
    cross = (v[..., 0] * z[..., 1] - v[..., 1] * z[..., 0]) if model.d == 2 else np.linalg.norm(np.cross(v, z), axis=-1)
    out: FloatArray = np.rad2deg(np.arctan2(cross, dot))
    return out


def potential(model: FormationModel, positions: FloatArray) -> FloatArray:
    """``V = 1/4 sum e_k^2 + 1/2 sum |z_o - v_o|^2`` with unit gains (m^4 + m^2), shape (...,)."""
    z = edge_vectors(positions, model.edges)
    e = np.sum(z * z, axis=-1) - model.distances**2
    v1 = 0.25 * np.sum(e * e, axis=-1)
    zo = edge_vectors(positions, model.orient_edges)
    v2 = 0.5 * np.sum((zo - model.orient_vectors) ** 2, axis=(-1, -2))
    out: FloatArray = v1 + v2
    return out


def nearest_target(model: FormationModel, target: FloatArray, positions: FloatArray) -> FloatArray:
    """The point of the target set nearest ``positions`` (n, d).

    With orientation control the set is the target translated anywhere, so the nearest point
    shares the centroid of ``positions``. Without it, any rigid motion (mirror images included)
    of the target is a target: orthogonal Procrustes.
    """
    if model.orient_edges.shape[0]:
        out: FloatArray = target - target.mean(axis=0) + positions.mean(axis=0)
        return out
    return procrustes_align(target, positions, allow_reflection=True)


def target_errors(model: FormationModel, target: FloatArray, trajectory: FloatArray) -> FloatArray:
    """``|p(t) - p*(t)|`` (m) for each sample, p* the nearest target point, shape (T,).

    With orientation control (the nearest point is the target moved to the sample's centroid)
    all samples at once; without, one Procrustes alignment per sample.
    """
    if model.orient_edges.shape[0] and trajectory.ndim == 3:
        shape = target - target.mean(axis=0)
        out: FloatArray = np.empty(trajectory.shape[0])
        for k in range(0, trajectory.shape[0], 256):  # in blocks of samples: no (T, n, d) temporaries
            part = trajectory[k: k + 256]
            diff = part - part.mean(axis=1, keepdims=True) - shape
            out[k: k + 256] = np.sqrt(np.sum(diff * diff, axis=(1, 2)))
        return out
    return np.array([np.linalg.norm(p - nearest_target(model, target, p)) for p in trajectory])


def measured_rate(t: FloatArray, err: FloatArray, floor: float = 1e-11) -> float | None:
    """Exponential rate (1/s) from the log-slope of ``err`` over the tail, or ``None``.

    The window is the linear regime: samples after the error first drops below 1e-2 of its
    initial value and above ``floor`` x scale (below it rounding dominates). ``None`` if the
    error never gets 100x smaller or fewer than 5 samples qualify.
    """
    if err.size < 5 or not np.all(np.isfinite(err)):
        return None
    e0 = float(err[0])
    if e0 <= 0:
        return None
    scale = max(e0, 1.0)
    below = np.flatnonzero(err < 1e-2 * e0)
    if below.size == 0:
        return None
    start = int(below[0])
    window = np.arange(start, err.size)
    window = window[err[window] > floor * scale]
    if window.size < 5:
        return None
    slope = np.polyfit(t[window], np.log(err[window]), 1)[0]
    return float(-slope)


def summarise(
    model: FormationModel, target: FloatArray, t: FloatArray, trajectory: FloatArray, *,
    backend: Backend, predicted_rate: float, predicted_rate_discrete: float,
    reflected: FloatArray | None, wall_time_s: float, ticks: int,
) -> Summary:
    """The ``summary.json`` contract (:class:`formation.summary.Summary`): world-frame results
    ordered as ``ids``."""
    spec = model.spec
    final = trajectory[-1]
    err = target_errors(model, target, trajectory)
    dist_err = distance_errors(model, final)
    max_dist = float(np.max(np.abs(dist_err)))
    orient_deg = orientation_errors_deg(model, final)
    near = nearest_target(model, target, final)
    tol = spec.run.tolerance
    orient_ok = bool(np.all(np.abs(orient_deg) <= np.rad2deg(tol / model.distances.min())))
    converged = bool(np.all(np.isfinite(final)) and max_dist <= tol and orient_ok and err[-1] <= tol * np.sqrt(model.n))
    to_reflection = False
    if reflected is not None:
        mirror_err = float(np.linalg.norm(final - (reflected - reflected.mean(axis=0) + final.mean(axis=0))))
        to_reflection = bool(mirror_err <= tol * np.sqrt(model.n))
    rate = measured_rate(t, err) if converged else None
    return {
        "spec": spec.name,
        "backend": backend,
        "law": spec.control.law,
        "dynamics": spec.dynamics.model,
        "dimension": model.d,
        "ids": [int(i) for i in model.ids],
        "dt": spec.run.dt,
        "ticks": ticks,
        "initial_positions": trajectory[0].tolist(),
        "final_positions": final.tolist(),
        "target_positions": near.tolist(),
        "centroid_initial": trajectory[0].mean(axis=0).tolist(),
        "centroid_final": final.mean(axis=0).tolist(),
        "max_distance_error": max_dist,
        "distance_errors": dist_err.tolist(),
        "orientation_error_deg": orient_deg.tolist(),
        "final_target_error": float(err[-1]),
        "predicted_rate": predicted_rate,
        "predicted_rate_discrete": predicted_rate_discrete,
        "measured_rate": rate,
        "converged": converged,
        "converged_to_reflection": to_reflection,
        "wall_time_s": wall_time_s,
        "ticks_per_s": ticks / wall_time_s if wall_time_s > 0 else None,
    }
