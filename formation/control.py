"""The control law of the paper (eq. 15), in the measuring agent's local frame.

This is the only implementation of the law: the reference simulator calls it for all agents at
once, each agent process for itself. It sees local-frame relative vectors and the agent's own
constraint data, never world-frame positions.

With ``z_ij`` the measured ``p_j - p_i`` (local frame) and ``e_ij = |z_ij|^2 - d_ij^2``::

    u_i = shape_gain * sum_j e_ij z_ij + orientation_gain * sum_{j in N_i^o} (z_ij - (p^_j - p^_i))

The paper writes the same law as ``p' = -R(p)^T e - (L_o kron I_d) p_bar`` (eq. 16); both agree
(checked in ``tests/test_theory.py``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def control_command(
    z: FloatArray,
    distance_sq: FloatArray,
    desired: FloatArray,
    oriented: BoolArray,
    shape_gain: float,
    orientation_gain: float,
) -> FloatArray:
    """Velocity command ``u_i`` in the agent's local frame (m/s).

    Shapes (``...`` is any batch of agents, k neighbour slots, d dims):
    ``z`` (..., k, d) measured relative vectors (m); ``distance_sq`` (..., k) desired squared
    distances (m^2); ``desired`` (..., k, d) desired relative vectors (m, only read where
    ``oriented``); ``oriented`` (..., k). Returns (..., d). A slot with ``z = 0`` and
    ``distance_sq = 0`` and not oriented contributes exactly zero (padding).
    """
    e = np.sum(z * z, axis=-1) - distance_sq
    shape_term = np.sum(e[..., None] * z, axis=-2)
    orient_term = np.sum(np.where(oriented[..., None], z - desired, 0.0), axis=-2)
    out: FloatArray = shape_gain * shape_term + orientation_gain * orient_term
    return out
