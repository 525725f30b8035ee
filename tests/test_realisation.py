"""Realisation of soft formations, and the rank and spectrum tools large formations use.

Expected values are independent: the generic rank from a dense SVD at a random configuration,
eigenvalues and singular values from numpy's dense solvers, a ring's distances from the exact
positions on its circle.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation import rigidity, spectra
from formation.rigidity import (
    edge_vectors,
    infinitesimal_rank,
    pebble_game,
    realise,
    rigidity_matrix,
    singular_extremes,
)
from formation.spectra import bidiagonal, bidiagonal_singular_values, selected_eigenvalues, symmetric_eigenvalues
from tests.tomlwriter import dumps


def ring(n: int, side: float = 2.0, jitter: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ring of n agents, agent i joined to i+1 and i+2 (mod n): the exact n-gon (n, 2), its
    edges (2n, 2) and a start perturbed by a seeded Gaussian of ``jitter`` m."""
    radius = side / (2.0 * np.sin(np.pi / n))
    angle = 2.0 * np.pi * np.arange(n) / n
    exact = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    edges = np.array([[i, (i + s) % n] for i in range(n) for s in (1, 2)])
    start = exact + jitter * np.random.default_rng(seed).standard_normal(exact.shape)
    return exact, edges, start


def ring_spec(n: int, distances: np.ndarray, edges: np.ndarray, start: np.ndarray, exact: np.ndarray) -> str:
    doc = {
        "name": f"ring-{n}", "dimension": 2,
        "agents": [{"id": i + 1, "position": [float(x), float(y)]} for i, (x, y) in enumerate(start)],
        "edges": [{"agents": [int(a) + 1, int(b) + 1], "distance": float(dist)}
                  for (a, b), dist in zip(edges, distances, strict=True)],
        "orientation": [{"agents": [1, 2], "vector": [float(v) for v in exact[1] - exact[0]]}],
        "run": {"dt": 0.01, "duration": 1.0, "seed": 0},
    }
    return dumps(doc)


def check_json(path: Path) -> subprocess.CompletedProcess[str]:
    # generous bound: a 100-agent check takes well under a second; the machine may be loaded
    return subprocess.run([sys.executable, "-m", "formation", "check", str(path), "--json"],
                          capture_output=True, text=True, timeout=300)


def test_pebble_game_counts_the_generic_rank_of_random_graphs() -> None:
    rng = np.random.default_rng(7)
    for trial in range(40):
        n = int(rng.integers(3, 14))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        m = int(rng.integers(1, len(pairs) + 1))
        edges = np.array([pairs[k] for k in rng.choice(len(pairs), size=m, replace=False)])
        kept = pebble_game(edges, n)
        svd_rank = infinitesimal_rank(rng.standard_normal((n, 2)), edges)
        assert int(kept.sum()) == svd_rank, (trial, n, edges.tolist())
        # the kept edges are independent: their rank is their number
        assert infinitesimal_rank(rng.standard_normal((n, 2)), edges[kept]) == int(kept.sum())


def test_banded_eigenvalues_equal_the_dense_ones() -> None:
    rng = np.random.default_rng(3)
    N = 900  # above the dense limit: the banded path
    band = np.zeros((N, N))
    for k in range(6):
        v = rng.standard_normal(N - k)
        band += np.diag(v, k) + (np.diag(v, -k) if k else 0.0)
    order = rng.permutation(N)  # hide the band: reverse Cuthill-McKee must find it again
    A = band[order][:, order]
    dense = np.linalg.eigvalsh(A)
    assert np.allclose(symmetric_eigenvalues(A), dense, atol=1e-10)
    assert np.allclose(selected_eigenvalues(A, 5, 9), dense[5:10], atol=1e-10)


def test_singular_extremes_of_a_large_ring_equal_the_svd() -> None:
    exact, edges, _ = ring(320)  # 640 unknowns: the sparse, banded path
    ext = singular_extremes(exact, edges, 6)
    s = np.linalg.svd(rigidity_matrix(exact, edges), compute_uv=False)
    assert ext.largest == pytest.approx(s[0], rel=1e-12)
    # rounding times the largest, as an SVD: the softest modes are resolved to ~1e-14
    assert np.allclose(ext.smallest, s[::-1][:6], atol=1e-12)
    assert ext.smallest[3] > 1e-6  # rigid: three trivial zeros, then the soft mode


@pytest.mark.parametrize(("m", "n"), [(700, 640), (640, 700), (650, 650)])
def test_the_band_bidiagonal_has_the_singular_values_of_the_svd(m: int, n: int) -> None:
    from scipy.sparse import csr_matrix

    rng = np.random.default_rng(m + n)
    dense = np.zeros((m, n))
    for k in range(-3, 5):  # a band of 8 diagonals, hidden by permuting rows and columns
        i = np.arange(max(0, -k), min(m, n - k))
        dense[i, i + k] = rng.standard_normal(i.size)
    dense = dense[rng.permutation(m)][:, rng.permutation(n)]
    reduced = bidiagonal(csr_matrix(dense))
    assert reduced is not None
    k = min(m, n)
    assert reduced[0].shape == (k,)
    assert reduced[1].shape == (k - 1,)
    s = np.linalg.svd(dense, compute_uv=False)[::-1]
    assert np.allclose(bidiagonal_singular_values(*reduced, 0, k - 1), s, rtol=0.0, atol=1e-12 * s[-1])
    assert np.allclose(bidiagonal_singular_values(*reduced, 2, 4), s[2:5], rtol=0.0, atol=1e-12 * s[-1])


def test_without_the_band_reduction_the_augmented_path_gives_the_same_extremes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    exact, edges, _ = ring(320)
    banded = singular_extremes(exact, edges, 6)
    monkeypatch.setattr(spectra, "_dgbbrd", lambda: None)  # as where scipy does not export dgbbrd
    augmented = singular_extremes(exact, edges, 6)
    assert augmented.largest == pytest.approx(banded.largest, rel=1e-12)
    assert np.allclose(augmented.smallest, banded.smallest, rtol=0.0, atol=1e-12 * banded.largest)


def banded_step() -> tuple[Any, Any, np.ndarray, np.ndarray, np.ndarray]:
    """The banded normal equations of a 400-agent ring's distance residuals (800 unknowns) at its
    perturbed start: the equations, ``(A, g)`` from them, and ``J`` and ``r`` dense."""
    exact, edges, start = ring(400)
    m, n = edges.shape[0], exact.shape[0]
    rows = np.repeat(np.arange(m), 4)
    cols = (edges[:, :, None] * 2 + np.arange(2)).reshape(-1)
    eq = rigidity._NormalEquations(rows, cols, (m, 2 * n))
    assert eq.band is not None
    z = edge_vectors(start, edges)
    values = np.concatenate([-z, z], axis=1).reshape(-1)
    J = np.zeros((m, 2 * n))
    J[rows, cols] = values
    r = np.random.default_rng(1).standard_normal((m,))
    A, g = eq.normal(eq.jacobian(values), r)
    return eq, A, g, J, r


def damped_step(J: np.ndarray, r: np.ndarray, mu: float) -> np.ndarray:
    """``-(J^T J + mu diag(J^T J) + mu I)^-1 J^T r``, densely (numpy)."""
    return np.linalg.solve(J.T @ J + mu * np.diag(np.diagonal(J.T @ J) + 1.0), -(J.T @ r))


def test_the_banded_normal_equations_equal_the_dense_ones() -> None:
    eq, A, g, J, r = banded_step()
    assert np.allclose(eq.band.sparse(A).toarray(), J.T @ J, rtol=0.0, atol=1e-12)
    assert np.allclose(eq.band.unpermuted(g), J.T @ r, rtol=0.0, atol=1e-12)
    assert np.allclose(eq.solve(A, 1e-3, -g), damped_step(J, r, 1e-3), rtol=1e-9, atol=1e-12)


def test_where_banded_cholesky_fails_the_step_is_solved_by_superlu(monkeypatch: pytest.MonkeyPatch) -> None:
    import scipy.linalg

    eq, A, g, J, r = banded_step()

    def not_positive_definite(*_: object, **__: object) -> None:
        raise scipy.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(scipy.linalg, "solveh_banded", not_positive_definite)
    assert eq.band.solve(A, 1e-3, -g) is None
    assert np.allclose(eq.solve(A, 1e-3, -g), damped_step(J, r, 1e-3), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("jitter", [0.001, 0.02])  # realised; stalled on its soft modes (the 1000-ring's case)
def test_a_large_ring_is_realised_alike_with_banded_and_sparse_steps(monkeypatch: pytest.MonkeyPatch,
                                                                    jitter: float) -> None:
    exact, edges, start = ring(400, jitter=jitter)
    dist = np.linalg.norm(edge_vectors(exact, edges), axis=1)
    none_e, none_v = np.zeros((0, 2), int), np.zeros((0, 2))
    banded = realise(start, edges, dist, none_e, none_v, np.random.default_rng(0))
    monkeypatch.setattr(rigidity._GramBand, "of", staticmethod(lambda *_: None))  # SuperLU steps
    sparse = realise(start, edges, dist, none_e, none_v, np.random.default_rng(0))
    if jitter < 0.01:
        assert banded.residual < 1e-9 * dist.max()
    assert banded.residual == pytest.approx(sparse.residual, rel=1e-6, abs=1e-11)
    assert np.allclose(banded.positions, sparse.positions, rtol=0.0, atol=1e-7)


def test_a_soft_ring_is_realised_from_its_perturbed_positions_without_forty_restarts() -> None:
    exact, edges, start = ring(100)
    dist = np.linalg.norm(edge_vectors(exact, edges), axis=1)
    r = realise(start, edges, dist, np.zeros((0, 2), int), np.zeros((0, 2)), np.random.default_rng(0))
    assert r.residual < 1e-9 * dist.max()
    assert np.allclose(np.linalg.norm(edge_vectors(r.positions, edges), axis=1), dist, atol=1e-9)
    assert r.attempts <= 2  # the start, then the lifted descent: no random restarts


def test_check_accepts_a_100_agent_ring_and_reports_it_soft(tmp_path: Path) -> None:
    exact, edges, start = ring(100)
    dist = np.linalg.norm(edge_vectors(exact, edges), axis=1)
    path = tmp_path / "ring.toml"
    path.write_text(ring_spec(100, dist, edges, start, exact))
    done = check_json(path)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["generic_rank"] == out["required_rank"] == 197
    assert out["infinitesimally_rigid"]
    target = np.array(out["target_positions"])
    assert np.allclose(np.linalg.norm(edge_vectors(target, edges), axis=1), dist, atol=1e-8)
    s = np.linalg.svd(rigidity_matrix(target, edges), compute_uv=False)
    assert out["smallest_singular_value"] == pytest.approx(s[-4], rel=1e-6)  # beyond the 3 trivial zeros
    assert out["soft"]
    assert not out["realisation_stalled"]
    assert out["predicted_rate"] > 0.0


def test_check_still_refuses_a_ring_with_an_inconsistent_distance(tmp_path: Path) -> None:
    exact, edges, start = ring(100)
    dist = np.linalg.norm(edge_vectors(exact, edges), axis=1)
    # Half one edge: the triangle it closes becomes flat-impossible and the ring misses by ~0.4 m.
    # (A soft ring absorbs smaller inconsistencies in its bending modes to within 1e-4 m, which a
    # stalled realisation of a realisable ring cannot be told from: those are accepted with a warning.)
    dist[50] *= 0.5
    path = tmp_path / "ring.toml"
    path.write_text(ring_spec(100, dist, edges, start, exact))
    done = check_json(path)
    assert done.returncode == 2, done.stdout
    assert "edges: the distances cannot be realised in 2-D" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
