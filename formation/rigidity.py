"""Rigidity theory of frameworks (Sec. 2.2 of the paper) and numerical realisation of a target.

Conventions follow the paper: edge ``k = (i, j)`` has tail ``i`` and head ``j``; the incidence
matrix ``H`` (m, n) has ``-1`` at the tail and ``+1`` at the head, so ``z = (H kron I_d) p`` stacks
``z_k = p_j - p_i``. The rigidity matrix ``R(p) = Z(z)^T (H kron I_d)`` (m, dn) is half the
Jacobian of the squared-distance map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def incidence_matrix(edges: IntArray, n: int) -> FloatArray:
    """``H`` (m, n) for ``edges`` (m, 2) of agent indices: -1 at the tail, +1 at the head."""
    m = edges.shape[0]
    H = np.zeros((m, n))
    H[np.arange(m), edges[:, 0]] = -1.0
    H[np.arange(m), edges[:, 1]] = 1.0
    return H


def edge_vectors(positions: FloatArray, edges: IntArray) -> FloatArray:
    """``z_k = p_j - p_i`` for every edge: positions (..., n, d) -> (..., m, d)."""
    out: FloatArray = positions[..., edges[:, 1], :] - positions[..., edges[:, 0], :]
    return out


def rigidity_matrix(positions: FloatArray, edges: IntArray) -> FloatArray:
    """``R(p)`` (m, d n) at ``positions`` (n, d), blocks ordered agent-major (``p_1^T, p_2^T, ...``)."""
    n, d = positions.shape
    m = edges.shape[0]
    z = edge_vectors(positions, edges)
    R = np.zeros((m, n, d))
    R[np.arange(m), edges[:, 0]] = -z
    R[np.arange(m), edges[:, 1]] = z
    return R.reshape(m, n * d)


def trivial_motion_count(n: int, d: int) -> int:
    """Dimension of the Euclidean motions of n points in general position: ``d(d+1)/2`` if n >= d."""
    if n >= d:
        return d * (d + 1) // 2
    return n * d - n * (n - 1) // 2


def rigid_rank(n: int, d: int) -> int:
    """The rank of ``R`` for an infinitesimally rigid framework (Theorem 1): ``dn - d(d+1)/2``."""
    return n * d - trivial_motion_count(n, d)


def matrix_rank(matrix: FloatArray, scale: float = 1.0) -> int:
    """Numerical rank with a tolerance relative to the largest singular value and ``scale``."""
    if matrix.size == 0:
        return 0
    s = np.linalg.svd(matrix, compute_uv=False)
    if s.size == 0:
        return 0
    tol = max(matrix.shape) * np.finfo(float).eps * max(float(s[0]), scale) * 1e3
    return int(np.sum(s > tol))


def infinitesimal_rank(positions: FloatArray, edges: IntArray) -> int:
    """``rank R(p)`` at the given positions."""
    scale = float(np.max(np.abs(positions))) if positions.size else 1.0
    return matrix_rank(rigidity_matrix(positions, edges), scale)


def generic_rank(edges: IntArray, n: int, d: int, rng: np.random.Generator, trials: int = 3) -> int:
    """Rank of ``R`` at random configurations (generic rigidity; the max over ``trials``)."""
    return max(infinitesimal_rank(rng.standard_normal((n, d)), edges) for _ in range(trials))


def trivial_motions(positions: FloatArray) -> FloatArray:
    """The Lemma 3 basis of ``null R(p)``: translations then rotations, shape (d(d+1)/2, d n).

    2-D: ``1 kron e_x``, ``1 kron e_y``, ``(I_n kron K_3) p``; 3-D: three translations and
    ``(I_n kron K_j) p`` for the paper's K_4, K_5, K_6 (rotations about x, y, z).
    """
    n, d = positions.shape
    basis = [np.tile(np.eye(d)[a], n) for a in range(d)]
    if d == 2:
        gens = [np.array([[0.0, 1.0], [-1.0, 0.0]])]
    else:
        gens = [
            np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
            np.array([[0.0, 0, 1], [0, 0, 0], [-1, 0, 0]]),
            np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 0]]),
        ]
    basis += [(positions @ K.T).reshape(-1) for K in gens]
    return np.array(basis)


@dataclass(frozen=True)
class Realisation:
    """A numerically found configuration ``positions`` (n, d) and its worst residual.

    ``residual`` is ``max(max_k | |z_k| - d_k |, max_o |z_o - v_o|)`` in metres.
    """

    positions: FloatArray
    residual: float
    attempts: int


def constraint_residual(
    positions: FloatArray, edges: IntArray, distances: FloatArray,
    orient_edges: IntArray, orient_vectors: FloatArray,
) -> float:
    """Worst violation (m) of the distance and orientation constraints at ``positions``."""
    dist = np.abs(np.linalg.norm(edge_vectors(positions, edges), axis=1) - distances)
    worst = float(dist.max()) if dist.size else 0.0
    if orient_edges.shape[0]:
        worst = max(worst, float(np.abs(edge_vectors(positions, orient_edges) - orient_vectors).max()))
    return worst


def realise(
    start: FloatArray, edges: IntArray, distances: FloatArray,
    orient_edges: IntArray, orient_vectors: FloatArray,
    rng: np.random.Generator, attempts: int = 40, tol: float = 1e-9,
) -> Realisation:
    """Find positions meeting every distance and orientation constraint (Definition 2).

    Levenberg-Marquardt-type least squares (scipy's trust-region reflective solver) on the
    residuals ``(|z_k|^2 - d_k^2) / (2 d_k)`` and ``z_o - v_o``, with the centroid pinned to that of
    ``start``; first from ``start`` (so the realisation found is the one near the initial
    formation), then from random starts. Returns the best configuration found; its
    ``residual <= tol * scale`` means the constraints are realisable.
    """
    n, d = start.shape
    centroid = start.mean(axis=0)
    scale = max(float(distances.max()), 1.0)

    def residuals(x: FloatArray) -> FloatArray:
        p = x.reshape(n, d)
        z = edge_vectors(p, edges)
        parts = [(np.sum(z * z, axis=1) - distances**2) / (2.0 * distances)]
        if orient_edges.shape[0]:
            parts.append((edge_vectors(p, orient_edges) - orient_vectors).reshape(-1))
        parts.append(p.mean(axis=0) - centroid)
        return np.concatenate(parts)

    best: Realisation | None = None
    for attempt in range(attempts):
        if attempt == 0:
            x0 = start.reshape(-1).astype(float)
            if np.ptp(start, axis=0).max() < 1e-12:  # all at one point: the gradient vanishes
                continue
        else:
            x0 = (centroid + scale * rng.standard_normal((n, d))).reshape(-1)
        sol = least_squares(residuals, x0, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
        p = sol.x.reshape(n, d)
        res = constraint_residual(p, edges, distances, orient_edges, orient_vectors)
        if best is None or res < best.residual:
            best = Realisation(p, res, attempt + 1)
        if res <= tol * scale:
            break
    assert best is not None
    return best


def reflect(positions: FloatArray, directions: FloatArray) -> FloatArray:
    """Mirror ``positions`` (n, d) through their centroid across the span of ``directions``.

    2-D: across the line along ``directions[0]``; 3-D: across the plane spanned by the two
    independent rows of ``directions``. Vectors in that span (the orientation vectors of a
    minimal orientation set) and all distances are preserved (Sec. 3.2).
    """
    d = positions.shape[1]
    _, _, vt = np.linalg.svd(directions)
    normal = vt[d - 1]
    mirror = np.eye(d) - 2.0 * np.outer(normal, normal)
    c = positions.mean(axis=0)
    out: FloatArray = c + (positions - c) @ mirror.T
    return out


def procrustes_align(reference: FloatArray, target: FloatArray, allow_reflection: bool) -> FloatArray:
    """``reference`` (n, d) moved by the rigid motion that brings it closest to ``target``.

    Kabsch/orthogonal Procrustes on centred points; with ``allow_reflection`` the best orthogonal
    map is used (det = -1 allowed).
    """
    a = reference - reference.mean(axis=0)
    b = target - target.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    rot = u @ vt
    if not allow_reflection and np.linalg.det(rot) < 0:
        u[:, -1] *= -1
        rot = u @ vt
    out: FloatArray = a @ rot + target.mean(axis=0)
    return out
