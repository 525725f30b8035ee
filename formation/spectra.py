"""Eigenvalues of the large sparse symmetric matrices of a formation (``R^T R``, the loop's ``F``).

Both have the sparsity of the graph (a (d, d) block per agent pair joined by an edge), and a
strip, a ring or any formation that is long rather than dense has a small bandwidth once its
agents are renumbered by reverse Cuthill-McKee. LAPACK's banded symmetric eigensolver then gives
every eigenvalue in ``O(N b^2 + N^2)`` for ``N`` unknowns and bandwidth ``b``, instead of the
``O(N^3)`` of a dense one: 2000 unknowns in milliseconds instead of about a second. Small
matrices (at most :data:`DENSE_MAX` unknowns) and matrices whose bandwidth stays large are
solved densely with numpy, so small formations never import scipy and their numbers do not
change.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Up to this many unknowns the dense solver is used.
DENSE_MAX = 600
#: A banded solve is used only if the reordered bandwidth is at most this fraction of N.
BANDED_MAX_FRACTION = 0.125


def _banded(A: Any) -> tuple[FloatArray, NDArray[np.int64]] | None:
    """Lower banded storage (b + 1, N) of symmetric ``A`` in reverse Cuthill-McKee order and the
    order, or None when the bandwidth stays above :data:`BANDED_MAX_FRACTION` of N."""
    from scipy.sparse import csr_matrix, issparse
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    S = csr_matrix(A) if not issparse(A) else A.tocsr()
    N = S.shape[0]
    order = np.asarray(reverse_cuthill_mckee(S, symmetric_mode=True), dtype=np.int64)
    P = S[order][:, order].tocoo()
    lower = P.row >= P.col
    rows, cols, vals = P.row[lower], P.col[lower], P.data[lower]
    b = int((rows - cols).max(initial=0))
    if b > BANDED_MAX_FRACTION * N:
        return None
    ab = np.zeros((b + 1, N))
    np.add.at(ab, (rows - cols, cols), vals)
    return ab, order


def symmetric_eigenvalues(A: Any) -> FloatArray:
    """All eigenvalues, ascending, of the symmetric ``A`` (N, N): a numpy array or a scipy
    sparse matrix. Banded through a reverse Cuthill-McKee order when that pays (see the module
    docstring), else dense (``numpy.linalg.eigvalsh``)."""
    N = A.shape[0]
    if N > DENSE_MAX:
        banded = _banded(A)
        if banded is not None:
            from scipy.linalg import eigvals_banded

            out: FloatArray = np.asarray(eigvals_banded(banded[0], lower=True), dtype=np.float64)
            return out
    dense = A.toarray() if hasattr(A, "toarray") else np.asarray(A)
    lam: FloatArray = np.linalg.eigvalsh(dense).astype(np.float64)
    return lam


def lowest_eigenvector(A: Any, index: int) -> FloatArray:
    """The eigenvector (N,) of the ``index``-th smallest eigenvalue of the symmetric ``A``
    (dense or sparse), unit length; banded like :func:`symmetric_eigenvalues` when that pays."""
    N = A.shape[0]
    if N > DENSE_MAX:
        banded = _banded(A)
        if banded is not None:
            from scipy.linalg import eig_banded

            ab, order = banded
            _, vec = eig_banded(ab, lower=True, select="i", select_range=(index, index))
            out = np.empty(N)
            out[order] = vec[:, 0]
            return out
    dense = A.toarray() if hasattr(A, "toarray") else np.asarray(A)
    vectors = np.linalg.eigh(dense)[1]
    column: FloatArray = vectors[:, index].astype(np.float64)
    return column


def selected_eigenvalues(A: Any, low: int, high: int) -> FloatArray:
    """The eigenvalues of index ``low`` to ``high`` (0-based, inclusive, ascending order) of the
    large sparse symmetric ``A``: banded bisection (LAPACK ``dsbevx``, no eigenvectors) when the
    reordered bandwidth is small, else from :func:`symmetric_eigenvalues`."""
    N = A.shape[0]
    low, high = max(low, 0), min(high, N - 1)
    banded = _banded(A) if N > DENSE_MAX else None
    if banded is None:
        return symmetric_eigenvalues(A)[low: high + 1]
    from scipy.linalg import lapack

    w, _, count, _, info = lapack.dsbevx(banded[0], 0.0, 0.0, low + 1, high + 1, compute_v=0, range=2, lower=1,
                                         mmax=high - low + 1)
    if info != 0:
        return symmetric_eigenvalues(A)[low: high + 1]
    out: FloatArray = np.sort(np.asarray(w[:count], dtype=np.float64))
    return out

