"""Linearisation of the closed loop at the target and its convergence rates (Sec. 3.4).

Derivation (world frame; non-orientation frames drop out by Lemma 2). The vector field is
``f(p) = -k_s R(p)^T e(p) - k_o (L_o kron I_d) p_bar`` with ``e_k = |z_k|^2 - d_k^2``. Since
``R = (1/2) d r / d p`` and ``e = r - d^2``, ``de/dp = 2 R`` (the paper's eq. (compact_e) says so
too). At a target ``e = 0``, so the term ``(dR^T/dp) e`` vanishes and

    J = df/dp = -(2 k_s R^T R + k_o L_o kron I_d) =: -F.

The paper's linearisation (the equation before Theorem 3) drops the factor 2 (it uses
``de/dp = R``), so its rate ``lambda_min+(R^T R + L_o kron I_d)`` is not the rate of eq. (15).
``tests/test_theory.py`` checks ``J`` against a finite-difference Jacobian of the law as the
agents compute it.

Rates: the continuous-time local rate is the smallest eigenvalue of ``F`` beyond its trivial
null space (``d`` translations with orientation control; ``d(d+1)/2`` Euclidean motions without).
Under zero-order hold at period ``dt`` the error evolves by ``I - dt F``; its slowest mode decays
per step by ``rho = max |1 - dt lambda|`` over the non-trivial eigenvalues, i.e. at the rate
``-ln(rho) / dt`` (1/s), and the sampled loop is stable iff ``dt < 2 / lambda_max(F)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.rigidity import incidence_matrix, rigidity_matrix, trivial_motion_count
from formation.spectra import DENSE_MAX, symmetric_eigenvalues

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Above this many degrees of freedom the paper's (incorrect) rate is not computed for comparison.
PAPER_RATE_MAX_DOF = 600


def graph_laplacian(edges: IntArray, n: int) -> FloatArray:
    """``L = H^T H`` (n, n) of the undirected graph ``edges`` (m, 2) of agent indices."""
    H = incidence_matrix(edges, n)
    out: FloatArray = H.T @ H
    return out


def orientation_laplacian(orient_edges: IntArray, n: int) -> FloatArray:
    """``L_o = H_o^T H_o`` (n, n) of the orientation graph."""
    return graph_laplacian(orient_edges, n)


def linearisation(
    target: FloatArray, edges: IntArray, orient_edges: IntArray,
    shape_gain: float = 1.0, orientation_gain: float = 1.0,
) -> FloatArray:
    """``F = 2 k_s R^T R + k_o (L_o kron I_d)`` (dn, dn) at ``target`` (n, d); ``J = -F``.

    Above :data:`formation.spectra.DENSE_MAX` unknowns ``R^T R`` is formed sparsely (the dense
    product of a 1000-agent formation takes a quarter of a second).
    """
    n, d = target.shape
    if n * d > DENSE_MAX and edges.shape[0]:
        from scipy.sparse import csr_matrix, kron
        from scipy.sparse import eye as sparse_eye

        m = edges.shape[0]
        z = target[edges[:, 1]] - target[edges[:, 0]]
        Rs = csr_matrix((np.concatenate([-z, z], axis=1).reshape(-1),
                         (np.repeat(np.arange(m), 2 * d), (edges[:, :, None] * d + np.arange(d)).reshape(-1))),
                        shape=(m, n * d))
        sparse = 2.0 * shape_gain * (Rs.T @ Rs)
        if orient_edges.shape[0]:
            sparse = sparse + orientation_gain * kron(csr_matrix(orientation_laplacian(orient_edges, n)),
                                                      sparse_eye(d))
        dense: FloatArray = np.asarray(sparse.toarray(), dtype=np.float64)
        return dense
    R = rigidity_matrix(target, edges)
    out: FloatArray = 2.0 * shape_gain * (R.T @ R)
    out += orientation_gain * np.kron(orientation_laplacian(orient_edges, n), np.eye(d))
    return out


def paper_linearisation(
    target: FloatArray, edges: IntArray, orient_edges: IntArray,
    shape_gain: float = 1.0, orientation_gain: float = 1.0,
) -> FloatArray:
    """The paper's ``R^T R + L_o kron I_d`` (with the gains: ``k_s R^T R + k_o L_o kron I_d``).

    Kept to show the discrepancy with :func:`linearisation`: the shape block is half the true one.
    """
    n, d = target.shape
    R = rigidity_matrix(target, edges)
    out: FloatArray = shape_gain * (R.T @ R)
    out += orientation_gain * np.kron(orientation_laplacian(orient_edges, n), np.eye(d))
    return out


def compact_vector_field(
    positions: FloatArray, edges: IntArray, distances: FloatArray,
    orient_edges: IntArray, orient_vectors: FloatArray,
    shape_gain: float = 1.0, orientation_gain: float = 1.0,
) -> FloatArray:
    """Eq. (16) in the world frame: ``-k_s R^T e - k_o (L_o kron I) p_bar``, as (n, d).

    ``p_bar`` is built from any ``p^`` consistent with the orientation vectors; only the
    differences ``p^_j - p^_i`` enter, so the orientation term equals
    ``-k_o sum_{(i,j)} (H_o^T)(z_o - v_o)``.
    """
    n, d = positions.shape
    R = rigidity_matrix(positions, edges)
    z = positions[edges[:, 1]] - positions[edges[:, 0]]
    e = np.sum(z * z, axis=1) - distances**2
    shape = -(R.T @ e).reshape(n, d)
    Ho = incidence_matrix(orient_edges, n)
    zo = positions[orient_edges[:, 1]] - positions[orient_edges[:, 0]] if orient_edges.shape[0] else np.zeros((0, d))
    orient = -(Ho.T @ (zo - orient_vectors))
    out: FloatArray = shape_gain * shape + orientation_gain * orient
    return out


@dataclass(frozen=True)
class Rates:
    """Eigen-analysis of ``F`` at the target. Rates in 1/s, ``dt_max`` in s."""

    eigenvalues: FloatArray  # all eigenvalues of F, ascending
    trivial: int  # how many (near-)zero eigenvalues are expected
    null_dimension: int  # how many were found (numerically zero)
    continuous: float  # smallest non-trivial eigenvalue of F: the rate of Theorem 3 (corrected)
    fastest: float  # largest eigenvalue of F
    discrete: float  # -ln(rho)/dt; <= 0 means the sampled loop is not stable
    dt_max: float  # 2 / lambda_max: sampled-loop stability bound
    paper: float | None  # the paper's expression with unit gains, for comparison


def rates(F: FloatArray, trivial: int, dt: float, paper: FloatArray | None = None) -> Rates:
    """Rates from ``F`` with ``trivial`` expected zero eigenvalues (d or d(d+1)/2)."""
    lam = symmetric_eigenvalues(F)  # banded for a large, long formation
    scale = max(float(np.abs(lam).max()), 1.0)
    null_dim = int(np.sum(np.abs(lam) <= 1e-9 * scale))
    nontrivial = lam[trivial:]
    slow = float(nontrivial[0]) if nontrivial.size else float("inf")
    fast = float(lam[-1])
    rho = float(np.max(np.abs(1.0 - dt * nontrivial))) if nontrivial.size else 0.0
    discrete = -float(np.log(rho)) / dt if rho > 0 else float("inf")
    paper_rate = None
    if paper is not None:
        paper_rate = float(np.linalg.eigvalsh(paper)[trivial])
    return Rates(lam, trivial, null_dim, slow, fast, discrete, 2.0 / fast if fast > 0 else float("inf"), paper_rate)


def expected_null_dimension(n: int, d: int, oriented: bool) -> int:
    """``d`` (translations) with orientation control, else all Euclidean motions."""
    return d if oriented else trivial_motion_count(n, d)
