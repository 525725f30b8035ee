"""Rigidity theory of frameworks (Sec. 2.2 of the paper) and numerical realisation of a target.

Conventions follow the paper: edge ``k = (i, j)`` has tail ``i`` and head ``j``; the incidence
matrix ``H`` (m, n) has ``-1`` at the tail and ``+1`` at the head, so ``z = (H kron I_d) p`` stacks
``z_k = p_j - p_i``. The rigidity matrix ``R(p) = Z(z)^T (H kron I_d)`` (m, dn) is half the
Jacobian of the squared-distance map.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Up to this many unknowns (n d) the realisation solves its normal equations densely with numpy;
#: above, sparsely with scipy (imported only then). A dense step on 600 unknowns takes a few
#: milliseconds, and not importing scipy saves every agent process about 0.2 s of start-up CPU
#: (the realisation runs in each process that validates a spec: 100 agents, 20 s of CPU).
DENSE_MAX_UNKNOWNS = 600
#: Levenberg-Marquardt stops when ``STALL_WINDOW`` accepted steps lowered the cost by less than
#: a factor ``STALL_RATIO`` (a soft formation's valley, or a local minimum).
STALL_WINDOW = 10
STALL_RATIO = 0.95
#: A first attempt whose residual is within this fraction of the scale is *close*: random
#: restarts, hopeless beside it, are then limited to :data:`CLOSE_RESTARTS`.
CLOSE_FRACTION = 1e-2
CLOSE_RESTARTS = 0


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


def matrix_rank(matrix: FloatArray, scale: float = 1.0, rel_tol: float | None = None, abs_tol: float = 0.0) -> int:
    """Numerical rank: singular values above ``max(rel_tol * max(s_max, scale), abs_tol)`` count.

    The default ``rel_tol`` is rounding level (``1e3 * eps * max(shape)``).
    """
    if matrix.size == 0:
        return 0
    s = np.linalg.svd(matrix, compute_uv=False)
    if s.size == 0:
        return 0
    if rel_tol is None:
        rel_tol = max(matrix.shape) * np.finfo(float).eps * 1e3
    return int(np.sum(s > max(rel_tol * max(float(s[0]), scale), abs_tol)))


def infinitesimal_rank(positions: FloatArray, edges: IntArray, abs_tol: float = 0.0) -> int:
    """``rank R(p)`` at the given positions (see :func:`matrix_rank` for ``abs_tol``, metres)."""
    scale = float(np.max(np.abs(positions))) if positions.size else 1.0
    return matrix_rank(rigidity_matrix(positions, edges), scale, abs_tol=abs_tol)


def degeneracy_tolerance(residual: float, scale: float) -> float:
    """Singular value (m) of ``R`` below which a *realised* target counts as degenerate.

    A realisation that meets the distances to ``residual`` metres can sit within ``h`` of a
    degenerate (e.g. collinear) configuration with ``h^2 ~ residual * scale``, and there ``R`` has a
    singular value ~ ``h``: only a configuration this close to degenerate is rejected. A genuine
    but soft framework (a long strip: ``s_min / s_max ~ 1/n^2``) converges quadratically, so its
    residual is at rounding level and its ``s_min`` is far above this bound.
    """
    floor = 1e-15 * scale
    return float(np.sqrt(1e2 * max(residual, floor) * scale))


def pebble_game(edges: IntArray, n: int) -> BoolArray:
    """The (2, 3) pebble game of Jacobs and Hendrickson: which of ``edges`` (m, 2) are kept in a
    maximal independent set of the 2-D generic rigidity matroid, shape (m,), in the given order.

    Laman's theorem makes it exact: the number kept is the rank of ``R`` at a generic 2-D
    configuration, with no floating point (the test of a 1000-agent strip takes milliseconds
    where a dense SVD takes seconds). Each agent holds 2 pebbles; an edge is kept when 4 pebbles
    can be gathered on its two ends (searching along the directed kept edges), and then covered
    by one of them.
    """
    pebbles = [2] * n
    out_edges: list[set[int]] = [set() for _ in range(n)]
    kept = np.zeros(edges.shape[0], dtype=bool)

    def fetch(root: int, other: int) -> bool:
        """Move one free pebble to ``root`` along a directed path avoiding ``other``."""
        parent = {root: -1, other: -1}
        stack = [root]
        while stack:
            w = stack.pop()
            for x in out_edges[w]:
                if x in parent:
                    continue
                parent[x] = w
                if pebbles[x] > 0:
                    pebbles[x] -= 1
                    while x != root:  # reverse the path: each edge is now covered by its head
                        w = parent[x]
                        out_edges[w].discard(x)
                        out_edges[x].add(w)
                        x = w
                    pebbles[root] += 1
                    return True
                stack.append(x)
        return False

    for k, (a, b) in enumerate(edges.tolist()):
        if a == b or b in out_edges[a] or a in out_edges[b]:
            continue
        while pebbles[a] + pebbles[b] < 4:
            if not ((pebbles[a] < 2 and fetch(a, b)) or (pebbles[b] < 2 and fetch(b, a))):
                break
        if pebbles[a] + pebbles[b] < 4:
            continue
        if pebbles[a] > 0:
            pebbles[a] -= 1
            out_edges[a].add(b)
        else:
            pebbles[b] -= 1
            out_edges[b].add(a)
        kept[k] = True
    return kept


def independent_edges(edges: IntArray, n: int, d: int, rng: np.random.Generator) -> IntArray:
    """Indices of a maximal set of generically independent edges (a minimally rigid spanning
    subgraph when the graph is rigid), ascending: the pebble game in 2-D, else the pivoted QR
    of ``R^T`` at a random configuration."""
    if d == 2:
        return np.flatnonzero(pebble_game(edges, n)).astype(np.int64)
    from scipy.linalg import qr

    R = rigidity_matrix(rng.standard_normal((n, d)), edges)
    _, r, piv = qr(R.T, mode="economic", pivoting=True)
    diag = np.abs(np.diagonal(r))
    rank = int(np.sum(diag > max(R.shape) * np.finfo(float).eps * 1e3 * max(float(diag[0]), 1.0))) if diag.size else 0
    return np.sort(piv[:rank]).astype(np.int64)


@dataclass(frozen=True)
class SingularExtremes:
    """The largest singular value ``largest`` of ``R(p)`` and its ``smallest`` few, ascending
    (m), out of ``count = min(m, d n)``."""

    largest: float
    smallest: FloatArray
    count: int

    def rank(self, scale: float, abs_tol: float = 0.0, rows: int = 1) -> int:
        """:func:`matrix_rank` of ``R`` (a deficiency beyond ``len(smallest)`` is not seen)."""
        rel_tol = rows * np.finfo(float).eps * 1e3
        threshold = max(rel_tol * max(self.largest, scale), abs_tol)
        return self.count - int(np.sum(self.smallest <= threshold)) if self.largest > threshold else 0


def singular_extremes(positions: FloatArray, edges: IntArray, few: int) -> SingularExtremes:
    """The largest and the ``few`` smallest singular values of ``R(positions)`` (m).

    Dense SVD up to :data:`DENSE_MAX_UNKNOWNS` unknowns. Above, ``R`` is reordered to a band and
    reduced to a bidiagonal by orthogonal transformations, whose singular values are picked by
    bisection (:func:`formation.spectra.bidiagonal`): accurate to rounding times the largest, as
    an SVD (the eigenvalues of ``R^T R`` resolve only ``sqrt(eps)`` of it, too coarse for a
    1000-agent ring whose softest mode is ``4e-8`` of the largest). Where that reduction is not
    to be had, eigenvalues of the sparse symmetric ``[[0, R], [R^T, 0]]`` (its spectrum is
    ``+-s_i`` and zeros) by banded bisection (:func:`formation.spectra.selected_eigenvalues`),
    as accurate and about five times slower.
    """
    n, d = positions.shape
    m = edges.shape[0]
    count = min(m, n * d)
    if n * d <= DENSE_MAX_UNKNOWNS or m == 0:
        s = np.linalg.svd(rigidity_matrix(positions, edges), compute_uv=False)
        return SingularExtremes(float(s[0]) if s.size else 0.0, np.asarray(s[::-1][:few], dtype=np.float64), count)
    from scipy.sparse import bmat, csr_matrix

    from formation.spectra import bidiagonal, bidiagonal_singular_values, selected_eigenvalues

    z = edge_vectors(positions, edges)
    rows = np.repeat(np.arange(m), 2 * d)
    cols = (edges[:, :, None] * d + np.arange(d)).reshape(-1)
    R = csr_matrix((np.concatenate([-z, z], axis=1).reshape(-1), (rows, cols)), shape=(m, n * d))
    reduced = bidiagonal(R)
    if reduced is not None:
        small = bidiagonal_singular_values(*reduced, 0, few - 1)
        top = bidiagonal_singular_values(*reduced, count - 1, count - 1)
        return SingularExtremes(float(top[-1]), small, count)
    A = bmat([[None, R], [R.T, None]], format="csr")
    K = m + n * d
    first = K - count  # the non-negative half: s_count, ..., s_1
    small = np.clip(selected_eigenvalues(A, first, first + few - 1), 0.0, None)
    top = selected_eigenvalues(A, K - 1, K - 1)
    return SingularExtremes(float(top[-1]), small, count)


def generic_rank(edges: IntArray, n: int, d: int, rng: np.random.Generator, trials: int = 3) -> int:
    """Rank of ``R`` at a random configuration (generic rigidity).

    A random configuration is generic with probability 1; a deficient rank is confirmed at up
    to ``trials`` configurations before it is believed (the max is returned). In 2-D above
    :data:`DENSE_MAX_UNKNOWNS` unknowns the rank is counted exactly by :func:`pebble_game`.
    """
    if d == 2 and n * d > DENSE_MAX_UNKNOWNS:
        return int(np.count_nonzero(pebble_game(edges, n)))
    best = 0
    for _ in range(trials):
        best = max(best, infinitesimal_rank(rng.standard_normal((n, d)), edges))
        if best == rigid_rank(n, d):
            break
    return best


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


class _NormalEquations:
    """``J`` from its entries (``rows``, ``cols``; ``shape``), and the damped normal-equation
    solve of a Levenberg-Marquardt step: dense (numpy) up to :data:`DENSE_MAX_UNKNOWNS`
    unknowns; above, ``J^T J`` accumulated straight into banded storage (the unknowns in a
    reverse Cuthill-McKee order) and solved by banded Cholesky (LAPACK ``pbsv``), ``O(N b^2)`` a
    step for bandwidth ``b``; scipy's SuperLU where the band stays wide or Cholesky fails.

    ``jacobian`` returns an opaque ``J``; ``normal`` gives ``(J^T J, J^T r)`` in the solver's own
    form and order, which only ``solve`` reads; ``solve`` returns the step in the unknowns' order.
    """

    def __init__(self, rows: IntArray, cols: IntArray, shape: tuple[int, int]) -> None:
        self.rows, self.cols, self.shape = rows, cols, shape
        self.dense = shape[1] <= DENSE_MAX_UNKNOWNS
        self.band = None if self.dense else _GramBand.of(rows, cols, shape)

    def jacobian(self, values: FloatArray) -> Any:
        """``J`` (shape) with ``values`` at (rows, cols): an array, the values (banded), or a CSR matrix."""
        if self.dense:
            J = np.zeros(self.shape)
            J[self.rows, self.cols] = values  # (each entry is set once: no duplicates)
            return J
        if self.band is not None:
            return values
        from scipy.sparse import csr_matrix

        return csr_matrix((values, (self.rows, self.cols)), shape=self.shape)

    def normal(self, J: Any, r: FloatArray) -> tuple[Any, FloatArray]:
        """``(J^T J, J^T r)``."""
        if self.dense:
            return J.T @ J, J.T @ r
        if self.band is not None:
            return self.band.gram(J), self.band.transpose_times(J, r)
        return (J.T @ J).tocsc(), J.T @ r

    def solve(self, A: Any, mu: float, rhs: FloatArray) -> FloatArray:
        """``(A + mu diag(A) + mu I)^-1 rhs``."""
        if self.dense:
            M = A + mu * np.diag(np.diagonal(A) + 1.0)
            step: FloatArray = np.linalg.solve(M, rhs)
            return step
        if self.band is not None:
            banded = self.band.solve(A, mu, rhs)
            if banded is not None:
                return banded
            A = self.band.sparse(A)
            rhs = self.band.unpermuted(rhs)
        from scipy.sparse import diags, identity
        from scipy.sparse.linalg import spsolve

        out: FloatArray = spsolve(A + mu * diags(A.diagonal(), format="csc") + mu * identity(A.shape[0],
                                                                                             format="csc"), rhs)
        return out


@dataclass(frozen=True)
class _GramBand:
    """``J^T J`` of a ``J`` (m, N) of fixed sparsity in lower banded storage (b + 1, N), the
    unknowns renumbered by reverse Cuthill-McKee: every pair of entries in one row of ``J``
    adds its product at one place of the band (``flat``), so forming it is one ``bincount``."""

    at: IntArray  # (N,) the band position of each unknown
    first: IntArray  # (P,) the entries of J whose products make the band ...
    second: IntArray  # (P,) ... (pairs in one row, the first's unknown not before the second's)
    flat: IntArray  # (P,) where each product is added, in the band flattened (b + 1, N)
    cols: IntArray  # (nnz,) the band position of each entry's unknown
    rows: IntArray  # (nnz,) each entry's row of J
    width: int  # b + 1

    @staticmethod
    def of(rows: IntArray, cols: IntArray, shape: tuple[int, int]) -> _GramBand | None:
        """The band of ``J^T J`` for entries at (rows, cols), or None if it is wider than
        :data:`formation.spectra.BANDED_MAX_FRACTION` of N."""
        from formation.spectra import BANDED_MAX_FRACTION, gram_order

        N = shape[1]
        order = gram_order(rows, cols, shape)
        at = np.empty(N, dtype=np.int64)
        at[order] = np.arange(N)
        by_row = np.argsort(rows, kind="stable")
        counts = np.bincount(rows, minlength=shape[0])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        per = counts[rows[by_row]]  # for each entry (in row order), its row's number of entries
        first = np.repeat(by_row, per)
        offset = np.arange(first.size) - np.repeat(np.cumsum(per) - per, per)
        second = by_row[np.repeat(starts[rows[by_row]], per) + offset]
        i, j = at[cols[first]], at[cols[second]]
        keep = i >= j
        first, second, i, j = first[keep], second[keep], i[keep], j[keep]
        b = int((i - j).max(initial=0))
        if b > BANDED_MAX_FRACTION * N:
            return None
        return _GramBand(at, first.astype(np.int64), second.astype(np.int64), (i - j) * N + j,
                         at[cols], rows.astype(np.int64), b + 1)

    def gram(self, values: FloatArray) -> FloatArray:
        """``J^T J`` (lower banded, (b + 1, N)) for J's entry ``values``."""
        N = self.at.size
        band = np.bincount(self.flat, weights=values[self.first] * values[self.second], minlength=self.width * N)
        return np.asarray(band, dtype=np.float64).reshape(self.width, N)

    def transpose_times(self, values: FloatArray, r: FloatArray) -> FloatArray:
        """``J^T r`` (N,), in band order."""
        out = np.bincount(self.cols, weights=values * r[self.rows], minlength=self.at.size)
        return np.asarray(out, dtype=np.float64)

    def solve(self, band: FloatArray, mu: float, rhs: FloatArray) -> FloatArray | None:
        """``(A + mu diag(A) + mu I)^-1 rhs`` for ``A`` = ``band`` and ``rhs`` in band order, the
        result in the unknowns' order; None if Cholesky finds the matrix not positive definite."""
        from scipy.linalg import LinAlgError, solveh_banded

        damped = band.copy()
        damped[0] += mu * (band[0] + 1.0)
        try:
            x = solveh_banded(damped, rhs, lower=True, check_finite=False)
        except LinAlgError:
            return None
        return self.unpermuted(x)

    def sparse(self, band: FloatArray) -> Any:
        """``band`` as a symmetric CSC matrix in the unknowns' order."""
        from scipy.sparse import diags

        N = self.at.size
        lower = diags([band[k, : N - k] for k in range(self.width)], [-k for k in range(self.width)], shape=(N, N))
        full = (lower + lower.T - diags(band[0])).tocsc()
        return full[self.at][:, self.at].tocsc()

    def unpermuted(self, vector: FloatArray) -> FloatArray:
        """A vector in band order, in the unknowns' order."""
        out: FloatArray = vector[self.at]
        return out


def _levenberg_marquardt(
    residuals: Callable[[FloatArray], FloatArray], jacobian: Callable[[FloatArray], Any],
    equations: _NormalEquations, x0: FloatArray, iterations: int = 200, tol: float = 1e-13,
) -> FloatArray:
    """Minimise ``|residuals(x)|^2`` by Levenberg-Marquardt on the normal equations.

    Each step solves ``(J^T J + mu diag(J^T J) + mu I) dx = -J^T r`` (``equations``: dense or
    sparse); the damping ``mu`` shrinks after a successful step and grows after a rejected one.
    Near a solution of full rank the convergence is quadratic (Gauss-Newton).
    """
    x = x0.copy()
    r = residuals(x)
    cost = float(r @ r)
    mu = 1e-3
    costs = [cost]
    for _ in range(iterations):
        if np.max(np.abs(r), initial=0.0) <= tol:
            break
        if len(costs) > STALL_WINDOW and cost > STALL_RATIO * costs[-STALL_WINDOW - 1]:
            break  # stalled in a valley of soft modes (or at a local minimum): more steps buy nothing
        A, g = equations.normal(jacobian(x), r)
        while True:
            step = equations.solve(A, mu, -g)
            x_new = x + step
            r_new = residuals(x_new)
            cost_new = float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new < cost:
                x, r, cost = x_new, r_new, cost_new
                mu = max(mu / 5.0, 1e-10)
                break
            mu *= 8.0
            if mu > 1e12:
                return x
        costs.append(cost)
        if float(np.max(np.abs(step))) <= 1e-15 * max(1.0, float(np.max(np.abs(x)))):
            break
    return x


def lifted_realisation(start: FloatArray, edges: IntArray, distances: FloatArray, rng: np.random.Generator,
                       iterations: int = 40) -> FloatArray:
    """Positions (n, d) near a realisation of ``distances``, found through one more dimension.

    A soft formation (a long ring whose triangles are nearly flat) started from perturbed
    positions has many local minima in ``d`` dimensions: a triangle whose orientation is wrong
    can only be turned over through a degenerate (collinear) configuration, which every
    distance resists. In ``d + 1`` dimensions it turns over through the extra axis. So: the
    distances are met in ``d + 1`` dimensions from ``start`` lifted by a seeded random offset
    along the new axis, then the new coordinate is pressed to zero (a penalty ``sqrt(mu) x_{d+1}``
    on it), and the result is projected back. The caller finishes with a descent in ``d``.
    """
    n, d = start.shape
    D = d + 1
    m = edges.shape[0]
    scale = max(float(distances.max()), 1.0)
    rows = np.concatenate([np.repeat(np.arange(m), 2 * D), m + np.arange(n)])
    cols = np.concatenate([(edges[:, :, None] * D + np.arange(D)).reshape(-1), np.arange(n) * D + d])
    equations = _NormalEquations(rows, cols, (m + n, n * D))
    x = np.concatenate([start, 0.1 * scale * rng.standard_normal((n, 1))], axis=1).reshape(-1)
    for mu, its in ((0.0, iterations // 2), (1e-4, iterations)):
        weight = float(np.sqrt(mu))

        def residuals(x: FloatArray, weight: float = weight) -> FloatArray:
            p = x.reshape(n, D)
            z = edge_vectors(p, edges)
            return np.concatenate([(np.sum(z * z, axis=1) - distances**2) / (2.0 * distances), weight * p[:, d]])

        def jacobian(x: FloatArray, weight: float = weight) -> Any:
            z = edge_vectors(x.reshape(n, D), edges) / distances[:, None]
            return equations.jacobian(np.concatenate([np.concatenate([-z, z], axis=1).reshape(-1),
                                                      np.full(n, weight)]))

        x = _levenberg_marquardt(residuals, jacobian, equations, x, iterations=its, tol=1e-14 * scale)
    out: FloatArray = x.reshape(n, D)[:, :d].copy()
    return out


def align_orientation(positions: FloatArray, orient_edges: IntArray, orient_vectors: FloatArray) -> FloatArray:
    """``positions`` (n, d) rotated about their centroid by the rotation that best turns the
    orientation edges' vectors onto ``orient_vectors`` (Kabsch, no reflection)."""
    z = edge_vectors(positions, orient_edges)
    u, _, vt = np.linalg.svd(z.T @ orient_vectors)
    sign = np.ones(positions.shape[1])
    sign[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = (u * sign) @ vt  # maps row vectors: z @ rot ~ v
    c = positions.mean(axis=0)
    out: FloatArray = c + (positions - c) @ rot
    return out


def realise(
    start: FloatArray, edges: IntArray, distances: FloatArray,
    orient_edges: IntArray, orient_vectors: FloatArray,
    rng: np.random.Generator, attempts: int = 40, tol: float = 1e-9,
) -> Realisation:
    """Find positions meeting every distance and orientation constraint (Definition 2).

    Levenberg-Marquardt (:func:`_levenberg_marquardt`, sparse for large formations) on the residuals
    ``(|z_k|^2 - d_k^2) / (2 d_k)`` (~ ``|z_k| - d_k`` near a solution) and ``z_o - v_o`` (only
    edge terms, so ``J^T J`` stays as sparse as the graph; the free translations are handled by
    the damping and the centroid is then moved to that of ``start``).

    Attempts, in order, until one meets the constraints: (1) from ``start`` (so the realisation
    found is the one the initial formation is near); (2) when that stalls, from ``start``
    relaxed through one more dimension (:func:`lifted_realisation`: a soft formation, e.g. a long
    ring, whose descent stalls with some nearly flat triangles turned over), rotated onto the
    orientation vectors (up to :data:`DENSE_MAX_UNKNOWNS` unknowns, and ``attempts > 1``); (3) from
    random starts: ``attempts`` in all, but at most
    :data:`CLOSE_RESTARTS` when the first attempt came close (within :data:`CLOSE_FRACTION` of
    the scale) or the formation is large (a random start of hundreds of agents is hopeless).
    Returns the best configuration found; ``residual <= tol * scale`` means the constraints are
    realisable.
    """
    n, d = start.shape
    centroid = start.mean(axis=0)
    scale = max(float(distances.max()), 1.0)
    m, mo = edges.shape[0], orient_edges.shape[0]
    rows_e = np.repeat(np.arange(m), 2 * d)
    cols_e = (edges[:, :, None] * d + np.arange(d)).reshape(-1)
    rows_o = m + np.repeat(np.arange(mo * d), 2)
    cols_o = np.stack([orient_edges[:, None, 0] * d + np.arange(d), orient_edges[:, None, 1] * d + np.arange(d)],
                      axis=-1).reshape(-1)
    rows = np.concatenate([rows_e, rows_o])
    cols = np.concatenate([cols_e, cols_o])
    vals_o = np.tile([-1.0, 1.0], mo * d)
    equations = _NormalEquations(rows, cols, (m + mo * d, n * d))

    def residuals(x: FloatArray) -> FloatArray:
        p = x.reshape(n, d)
        z = edge_vectors(p, edges)
        parts = [(np.sum(z * z, axis=1) - distances**2) / (2.0 * distances)]
        if mo:
            parts.append((edge_vectors(p, orient_edges) - orient_vectors).reshape(-1))
        return np.concatenate(parts)

    def jacobian(x: FloatArray) -> Any:
        """Jacobian of ``residuals``: each edge row holds -z/d at the tail and +z/d at the head."""
        z = edge_vectors(x.reshape(n, d), edges) / distances[:, None]
        vals_e = np.concatenate([-z, z], axis=1).reshape(-1)
        return equations.jacobian(np.concatenate([vals_e, vals_o]))

    best: Realisation | None = None
    tried = 0

    def attempt(x0: FloatArray) -> bool:
        nonlocal best, tried
        tried += 1
        p = _levenberg_marquardt(residuals, jacobian, equations, x0.reshape(-1).astype(float),
                                 tol=1e-14 * scale).reshape(n, d)
        p = p - p.mean(axis=0) + centroid  # translations are free: pin the centroid afterwards
        res = constraint_residual(p, edges, distances, orient_edges, orient_vectors)
        if best is None or res < best.residual:
            best = Realisation(p, res, tried)
        return res <= tol * scale

    spread = bool(np.ptp(start, axis=0).max() >= 1e-12)  # all at one point: the gradient vanishes
    if spread:
        if attempt(start):
            assert best is not None
            return best
        if n * d <= DENSE_MAX_UNKNOWNS and attempts > 1:  # (a lifted descent of more agents stalls alike)
            lifted = lifted_realisation(start, edges, distances, rng)
            if mo:
                lifted = align_orientation(lifted, orient_edges, orient_vectors)
            if attempt(lifted):
                assert best is not None
                return best
    close = best is not None and best.residual <= CLOSE_FRACTION * scale
    restarts = attempts - tried
    if close or n * d > DENSE_MAX_UNKNOWNS:
        restarts = min(restarts, CLOSE_RESTARTS)
    for _ in range(max(restarts, 0 if best is not None else 1)):
        if attempt(centroid + scale * rng.standard_normal((n, d))):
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
