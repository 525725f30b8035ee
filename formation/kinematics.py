"""Ground-truth kinematics: single integrators under zero-order hold.

``p_i(k+1) = p_i(k) + dt * sat(R_i u_i(k))`` where ``R_i`` (d, d) rotates agent ``i``'s local
command into the world frame and ``sat`` optionally limits the speed to ``max_speed`` (m/s,
norm saturation, the same in any frame). Exact for a single integrator with piecewise-constant
input. The coordinator and the reference simulator both call :func:`integrate`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def local_to_world(frames: FloatArray, vectors: FloatArray) -> FloatArray:
    """``R_i v_i`` for every agent: ``frames`` (n, d, d), ``vectors`` (n, d) -> (n, d).

    Written as ``sum_b v[:, b] R[:, :, b]`` with ``b`` in order, so the rounding is the same
    whatever the batch shape (the agent and the reference agree to the last bit).
    """
    out: FloatArray = vectors[..., 0, None] * frames[..., :, 0]
    for b in range(1, vectors.shape[-1]):
        out = out + vectors[..., b, None] * frames[..., :, b]
    return out


def world_to_local(frames: FloatArray, vectors: FloatArray) -> FloatArray:
    """``Q_i v = R_i^T v`` for each agent and slot: ``frames`` (..., d, d), ``vectors`` (..., k, d).

    ``(R^T v)_a = sum_b R[b, a] v[b]``, accumulated over ``b`` in order (see :func:`local_to_world`).
    """
    rows = frames[..., None, :, :]  # (..., 1, d, d)
    out: FloatArray = vectors[..., 0, None] * rows[..., 0, :]
    for b in range(1, vectors.shape[-1]):
        out = out + vectors[..., b, None] * rows[..., b, :]
    return out


def saturate(velocity: FloatArray, max_speed: float | None) -> FloatArray:
    """Scale each row of ``velocity`` (n, d) down to norm ``max_speed`` where it is faster."""
    if max_speed is None:
        return velocity
    speed = np.linalg.norm(velocity, axis=-1, keepdims=True)
    scale = np.minimum(1.0, max_speed / np.maximum(speed, np.finfo(float).tiny))
    out: FloatArray = velocity * scale
    return out


def integrate(
    positions: FloatArray, commands_local: FloatArray, frames: FloatArray, dt: float,
    max_speed: float | None = None, frozen: NDArray[np.bool_] | None = None,
) -> FloatArray:
    """One period of the true kinematics. ``positions`` (n, d) m, ``commands_local`` (n, d) m/s.

    ``frozen`` (n,) marks agents that do not move (a lost agent under ``on_agent_loss = "freeze"``).
    """
    velocity = saturate(local_to_world(frames, commands_local), max_speed)
    if frozen is not None:
        velocity = np.where(frozen[:, None], 0.0, velocity)
    out: FloatArray = positions + dt * velocity
    return out
