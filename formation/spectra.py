"""Eigenvalues of the large sparse symmetric matrices of a formation (``R^T R``, the loop's ``F``),
and singular values of its large sparse rigidity matrix ``R``.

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

import ctypes
import functools
from collections.abc import Callable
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


@functools.cache
def _dgbbrd() -> Callable[..., None] | None:
    """LAPACK ``dgbbrd`` (general band matrix to bidiagonal form) from scipy's own LAPACK, or None.

    scipy wraps no band bidiagonalisation in ``scipy.linalg.lapack``; ``scipy.linalg.cython_lapack``
    exports the routine as a capsule (a C function of pointers, Fortran's calling convention),
    which ctypes calls.
    """
    try:
        from scipy.linalg import cython_lapack

        capsule = cython_lapack.__pyx_capi__["dgbbrd"]
        name = ctypes.pythonapi.PyCapsule_GetName
        name.restype, name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        pointer = ctypes.pythonapi.PyCapsule_GetPointer
        pointer.restype, pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        address = pointer(capsule, name(capsule))
    except (ImportError, AttributeError, KeyError, ValueError):
        return None
    if not address:
        return None
    function: Callable[..., None] = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 18)(address)
    return function


def gram_order(rows: NDArray[np.int64], cols: NDArray[np.int64], shape: tuple[int, int]) -> NDArray[np.int64]:
    """The columns of a sparse ``J`` (``shape``, entries at ``rows``, ``cols``) in reverse
    Cuthill-McKee order of the pattern of ``J^T J``: the order that makes ``J^T J`` banded."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    pattern = csr_matrix((np.ones(rows.size), (rows, cols)), shape=shape)
    return np.asarray(reverse_cuthill_mckee((pattern.T @ pattern).tocsr(), symmetric_mode=True), dtype=np.int64)


def _band_order(R: Any) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Row and column orders that make the sparse ``R`` (m, n) banded: its columns by
    :func:`gram_order`, its rows by their first column in that order."""
    C = R.tocoo()
    cols = gram_order(C.row, C.col, C.shape)
    where = np.empty(C.shape[1], dtype=np.int64)
    where[cols] = np.arange(C.shape[1])
    first = np.full(C.shape[0], C.shape[1], dtype=np.int64)
    np.minimum.at(first, C.row, where[C.col])
    rows = np.argsort(first, kind="stable").astype(np.int64)
    return rows, cols


def bidiagonal(R: Any) -> tuple[FloatArray, FloatArray] | None:
    """The diagonal (k,) and off-diagonal (k - 1,) of a bidiagonal ``B`` with the singular values of
    the sparse ``R`` (m, n), ``k = min(m, n)``; None when ``R`` stays wide-banded once reordered
    (more than :data:`BANDED_MAX_FRACTION` of ``n``) or scipy's LAPACK lacks ``dgbbrd``.

    ``R`` is renumbered to a band (:func:`_band_order`) and reduced by ``dgbbrd``, by orthogonal
    transformations only: ``B = Q^T R P`` has ``R``'s singular values to rounding times the largest,
    as an SVD. The cost is ``O(k^2 b)`` for bandwidth ``b``.
    """
    gbbrd = _dgbbrd()
    if gbbrd is None:
        return None
    m, n = R.shape
    row_order, col_order = _band_order(R)
    row_at = np.empty(m, dtype=np.int64)
    row_at[row_order] = np.arange(m)
    col_at = np.empty(n, dtype=np.int64)
    col_at[col_order] = np.arange(n)
    C = R.tocoo()
    i, j = row_at[C.row], col_at[C.col]
    kl, ku = int(max((i - j).max(initial=0), 0)), int(max((j - i).max(initial=0), 0))
    if kl + ku > BANDED_MAX_FRACTION * n:
        return None
    ldab = kl + ku + 1
    ab = np.zeros((n, ldab))  # Fortran's AB(ldab, n), column-major: AB(ku + i - j, j) = R(i, j)
    np.add.at(ab, (j, ku + i - j), C.data)
    k = min(m, n)
    d, e = np.zeros(k), np.zeros(max(k - 1, 1))
    work, unused = np.zeros(2 * max(m, n)), np.zeros(1)
    info = ctypes.c_int(0)

    def ref(value: int) -> Any:
        return ctypes.byref(ctypes.c_int(value))

    gbbrd(b"N", ref(m), ref(n), ref(0), ref(kl), ref(ku), ab.ctypes.data, ref(ldab),
          d.ctypes.data, e.ctypes.data, unused.ctypes.data, ref(1), unused.ctypes.data, ref(1),
          unused.ctypes.data, ref(1), work.ctypes.data, ctypes.byref(info))
    if info.value != 0:
        return None
    return d, e[: k - 1]


def bidiagonal_singular_values(d: FloatArray, e: FloatArray, low: int, high: int) -> FloatArray:
    """Singular values of index ``low`` to ``high`` (0-based, inclusive, ascending) of the
    bidiagonal with diagonal ``d`` (k,) and off-diagonal ``e`` (k - 1,): bisection (LAPACK
    ``dstebz``) on its Golub-Kahan form, the (2k, 2k) tridiagonal with a zero diagonal and
    ``d_1, e_1, d_2, ..., d_k`` beside it, whose eigenvalues are ``+-s_i``. Accurate to rounding
    times the largest."""
    from scipy.linalg import eigvalsh_tridiagonal

    k = d.size
    beside = np.empty(2 * k - 1)
    beside[0::2], beside[1::2] = d, e
    low, high = max(low, 0), min(high, k - 1)
    out: FloatArray = np.clip(eigvalsh_tridiagonal(np.zeros(2 * k), beside, select="i",
                                                   select_range=(k + low, k + high)), 0.0, None)
    return out
