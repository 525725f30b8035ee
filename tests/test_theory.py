"""The theory, checked independently: rigidity matrix, Lemma 3, the linearisation and its rates.

Expected values come from closed forms or finite differences, never from the code's outputs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from formation.analysis import analyse
from formation.control import control_command
from formation.model import FormationModel, compile_model
from formation.plugins import load_spec, parse_spec
from formation.rigidity import (
    edge_vectors,
    infinitesimal_rank,
    realise,
    reflect,
    rigid_rank,
    rigidity_matrix,
    trivial_motions,
)
from formation.theory import compact_vector_field, linearisation, paper_linearisation, rates
from tests.conftest import SPECS, spec_dict

PAPER_SPECS = ["rectangle_2d", "rectangle_2d_shape_only", "tetrahedron_3d"]


def law_world(model: FormationModel, positions: np.ndarray) -> np.ndarray:
    """The world-frame field of eq. (15) as the agents compute it (frames applied both ways)."""
    spec = model.spec
    idx, valid = model.slot_index, model.slot_valid
    rel = positions[idx] - positions[:, None, :]
    z = np.einsum("nba,nkb->nka", model.frames, rel)  # Q_i = R_i^T
    z = np.where(valid[..., None], z, 0.0)
    u = control_command(z, model.slot_distance_sq, model.slot_desired, model.slot_oriented,
                        spec.control.shape_gain, spec.control.orientation_gain)
    out: np.ndarray = np.einsum("nab,nb->na", model.frames, u)
    return out


def numeric_jacobian(model: FormationModel, p: np.ndarray, h: float = 1e-6,
                     field: Callable[[FormationModel, np.ndarray], np.ndarray] = law_world) -> np.ndarray:
    """Central differences of the world-frame ``field`` (default: eq. (15) as the agents compute it)."""
    n, d = p.shape
    J = np.zeros((n * d, n * d))
    for c in range(n * d):
        dp = np.zeros(n * d)
        dp[c] = h
        step = dp.reshape(n, d)
        J[:, c] = (field(model, p + step) - field(model, p - step)).reshape(-1) / (2 * h)
    return J


def test_rigidity_matrix_is_half_the_jacobian_of_squared_distances() -> None:
    rng = np.random.default_rng(1)
    edges = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [1, 3]])
    p = rng.standard_normal((4, 2))
    h = 1e-6

    def r(x: np.ndarray) -> np.ndarray:
        z = edge_vectors(x.reshape(4, 2), edges)
        out: np.ndarray = np.sum(z * z, axis=1)
        return out

    J = np.array([(r(p.reshape(-1) + h * e) - r(p.reshape(-1) - h * e)) / (2 * h) for e in np.eye(8)]).T
    assert np.allclose(rigidity_matrix(p, edges), 0.5 * J, atol=1e-8)


@pytest.mark.parametrize("d", [2, 3])
def test_lemma3_trivial_motions_span_the_null_space(d: int) -> None:
    rng = np.random.default_rng(d)
    n = 6
    # complete graph: infinitesimally rigid at a generic configuration
    edges = np.array([[i, j] for i in range(n) for j in range(i + 1, n)])
    p = rng.standard_normal((n, d))
    R = rigidity_matrix(p, edges)
    basis = trivial_motions(p)
    assert basis.shape == (d * (d + 1) // 2, n * d)
    assert np.allclose(R @ basis.T, 0.0, atol=1e-12)
    assert np.linalg.matrix_rank(basis) == d * (d + 1) // 2
    assert infinitesimal_rank(p, edges) == n * d - d * (d + 1) // 2 == rigid_rank(n, d)


def test_theorem1_counts_a_collinear_triangle_as_not_infinitesimally_rigid() -> None:
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    assert infinitesimal_rank(np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 1.0]]), edges) == 3
    assert infinitesimal_rank(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), edges) == 2


@pytest.mark.parametrize("name", PAPER_SPECS)
def test_compact_form_eq16_equals_the_per_agent_law_eq15(name: str) -> None:
    model = compile_model(load_spec(SPECS / f"{name}.toml"))
    p = model.positions0 + np.random.default_rng(3).standard_normal(model.positions0.shape)
    spec = model.spec
    eq16 = compact_vector_field(p, model.edges, model.distances, model.orient_edges, model.orient_vectors,
                                spec.control.shape_gain, spec.control.orientation_gain)
    assert np.allclose(law_world(model, p), eq16, atol=1e-12)


@pytest.mark.parametrize("name", PAPER_SPECS)
def test_law_is_the_negative_gradient_of_the_potential(name: str) -> None:
    """Theorem 2: eq. (15) is -grad(k_s V1 + k_o V2), checked by central differences of V."""
    model = compile_model(load_spec(SPECS / f"{name}.toml"))
    spec = model.spec
    ks, ko = spec.control.shape_gain, spec.control.orientation_gain
    p = model.positions0.copy()

    def V(x: np.ndarray) -> float:
        z = edge_vectors(x, model.edges)
        e = np.sum(z * z, axis=1) - model.distances**2
        zo = edge_vectors(x, model.orient_edges)
        return float(ks * 0.25 * np.sum(e**2) + ko * 0.5 * np.sum((zo - model.orient_vectors) ** 2))

    h = 1e-6
    grad = np.zeros(p.size)
    for c in range(p.size):
        dp = np.zeros(p.size)
        dp[c] = h
        grad[c] = (V(p + dp.reshape(p.shape)) - V(p - dp.reshape(p.shape))) / (2 * h)
    assert np.allclose(law_world(model, p).reshape(-1), -grad, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", PAPER_SPECS)
@pytest.mark.parametrize("gains", [(1.0, 1.0), (0.5, 2.0)])
def test_linearisation_matches_finite_differences_and_the_paper_does_not(name: str, gains: tuple[float, float]) -> None:
    doc = spec_dict(name)
    doc["control"] = {"shape_gain": gains[0], "orientation_gain": gains[1]}
    spec = parse_spec(doc)
    a = analyse(spec)
    model = a.model
    J_fd = numeric_jacobian(model, a.target)
    F = linearisation(a.target, model.edges, model.orient_edges, *gains)
    assert np.allclose(J_fd, -F, atol=1e-6)
    paper = paper_linearisation(a.target, model.edges, model.orient_edges, *gains)
    assert not np.allclose(J_fd, -paper, atol=1e-2)


def test_two_agent_eigenvalues_in_closed_form() -> None:
    """Two agents, one edge of length L with orientation: F has eigenvalues 0, 0, 2 k_o, 4 k_s L^2 + 2 k_o."""
    L, ks, ko = 3.0, 1.5, 0.5
    target = np.array([[0.0, 0.0], [0.0, L]])
    edges = np.array([[0, 1]])
    F = linearisation(target, edges, edges, ks, ko)
    assert np.allclose(np.linalg.eigvalsh(F), [0.0, 0.0, 2 * ko, 4 * ks * L**2 + 2 * ko], atol=1e-12)
    r = rates(F, trivial=2, dt=0.01)
    assert r.continuous == pytest.approx(2 * ko, rel=1e-12)
    assert r.discrete == pytest.approx(-np.log(1 - 0.01 * 2 * ko) / 0.01, rel=1e-12)
    assert r.dt_max == pytest.approx(2 / (4 * ks * L**2 + 2 * ko), rel=1e-12)


@pytest.mark.parametrize("name", ["rectangle_2d", "tetrahedron_3d"])
def test_lemma5_null_space_of_F_is_translations_only(name: str) -> None:
    a = analyse(load_spec(SPECS / f"{name}.toml"))
    model = a.model
    n, d = model.n, model.d
    F = linearisation(a.target, model.edges, model.orient_edges)
    lam, vec = np.linalg.eigh(F)
    assert np.all(lam > -1e-10)
    assert np.sum(np.abs(lam) < 1e-9) == d
    translations = np.kron(np.ones((n, 1)), np.eye(d))
    null = vec[:, :d]
    # null space equals span(1 kron I_d): projecting the translations onto it loses nothing
    assert np.allclose(null @ (null.T @ translations), translations, atol=1e-10)


def test_shape_only_null_space_is_all_euclidean_motions() -> None:
    a = analyse(load_spec(SPECS / "rectangle_2d_shape_only.toml"))
    F = linearisation(a.target, a.model.edges, a.model.orient_edges)
    assert np.sum(np.abs(np.linalg.eigvalsh(F)) < 1e-9) == 3


def test_3d_orientation_edges_need_not_share_an_agent() -> None:
    """Lemma 5 needs non-parallel vectors only: two disjoint orientation edges also leave null(F) = translations."""
    doc = spec_dict("tetrahedron_3d")
    # target: p1 = 0, p2 = 2x, p3 = 2y, p4 = 2z, so p4 - p3 = (0, -2, 2)
    doc["orientation"] = [{"agents": [1, 2], "vector": [2.0, 0.0, 0.0]},
                          {"agents": [3, 4], "vector": [0.0, -2.0, 2.0]}]
    a = analyse(parse_spec(doc))
    assert not a.orientation_shares_agent
    assert a.rates.null_dimension == 3
    assert any("share no agent" in w for w in a.warnings)


def test_rectangle_target_in_closed_form() -> None:
    """Sec. 4: p2 - p1 = (0, 3), p4 - p1 = (4, 0), centroid (1.75, 1.75) of the initial positions."""
    a = analyse(load_spec(SPECS / "rectangle_2d.toml"))
    c = np.array([1.75, 1.75])
    expected = c + np.array([[0.0, 0.0], [0.0, 3.0], [4.0, 3.0], [4.0, 0.0]]) - np.array([2.0, 1.5])
    assert np.allclose(a.target, expected, atol=1e-10)
    # the mirror image across the orientation edge (1,2): p4 - p1 = (-4, 0)
    assert a.reflected is not None
    mirror = a.reflected - a.reflected[0]
    assert np.allclose(mirror, [[0, 0], [0, 3], [-4, 3], [-4, 0]], atol=1e-10)
    assert a.distance_to_target < a.distance_to_reflected  # type: ignore[operator]


def test_tetrahedron_target_in_closed_form() -> None:
    a = analyse(load_spec(SPECS / "tetrahedron_3d.toml"))
    rel = a.target - a.target[0]
    assert np.allclose(rel, [[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], atol=1e-10)
    assert np.allclose(a.target.mean(axis=0), a.model.positions0.mean(axis=0), atol=1e-12)


def test_reflection_preserves_distances_and_orientation_vectors() -> None:
    rng = np.random.default_rng(5)
    p = rng.standard_normal((5, 3))
    dirs = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.5]])
    q = reflect(p, dirs)
    i, j = np.triu_indices(5, 1)
    assert np.allclose(np.linalg.norm(p[i] - p[j], axis=1), np.linalg.norm(q[i] - q[j], axis=1))
    assert not np.allclose(p, q)
    # a vector in the mirror plane is unchanged
    plane = q - q.mean(axis=0)
    base = p - p.mean(axis=0)
    normal = np.cross(*dirs)
    assert np.allclose(plane - base, -2 * np.outer(base @ normal / (normal @ normal), normal))


def test_realise_finds_a_triangle_with_the_given_sides() -> None:
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    dist = np.array([3.0, 4.0, 5.0])
    r = realise(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), edges, dist, np.zeros((0, 2), int),
                np.zeros((0, 2)), np.random.default_rng(0))
    assert r.residual < 1e-12
    assert np.allclose(np.linalg.norm(edge_vectors(r.positions, edges), axis=1), dist, atol=1e-12)


def _strip(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A triangulated strip (minimally rigid), its distances from a known target, one
    orientation edge, and a perturbed start: (start, edges, distances, orient_edges, vectors)."""
    rng = np.random.default_rng(seed)
    target = np.stack([np.arange(n) * 1.0, (np.arange(n) % 2) * 1.5], axis=1)
    edges = np.array([[i, j] for j in range(1, n) for i in (j - 1, j - 2) if i >= 0])
    dist = np.linalg.norm(edge_vectors(target, edges), axis=1)
    orient = np.array([[0, 1]])
    return target + 0.2 * rng.standard_normal(target.shape), edges, dist, orient, target[1:2] - target[0:1]


@pytest.mark.parametrize("n", [40, 320])  # 80 unknowns (dense normal equations), 640 (sparse, scipy)
def test_realise_solves_dense_and_sparse_alike(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    import formation.rigidity as rigidity

    start, edges, dist, orient, vectors = _strip(n, seed=n)
    found = {}
    for limit in (0, 10**9):  # every problem sparse, every problem dense
        monkeypatch.setattr(rigidity, "DENSE_MAX_UNKNOWNS", limit)
        r = realise(start, edges, dist, orient, vectors, np.random.default_rng(0))
        assert r.residual < 1e-9 * dist.max()
        assert np.allclose(np.linalg.norm(edge_vectors(r.positions, edges), axis=1), dist, atol=1e-9)
        found[limit] = r.positions
    assert np.allclose(found[0], found[10**9], atol=1e-8)  # the same realisation, whichever solver


def test_validating_a_small_spec_does_not_import_scipy() -> None:
    """Every agent process validates its spec; scipy's import (~0.2 s CPU) is kept out of that."""
    import subprocess
    import sys

    code = ("import sys; from formation.analysis import load_checked_spec; "
            f"load_checked_spec({str(SPECS / 'rectangle_2d.toml')!r}); print('scipy' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "False"


def test_paper_rate_is_off_by_a_factor_two_without_orientation() -> None:
    """Shape only, the paper's expression gives exactly half the true rate (de/dp = 2R, not R)."""
    a = analyse(load_spec(SPECS / "rectangle_2d_shape_only.toml"))
    assert a.rates.paper == pytest.approx(a.rates.continuous / 2, rel=1e-9)
