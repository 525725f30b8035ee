"""The rivals' theory (docs/theory.md), in numbers: each law's linearisation against finite
differences of the law as the agents compute it, and the reference simulator against the
closed forms (displacement: aligned, common and unequal compass errors; bearing: invariant
centroid and the discrete scale identity; orientation alignment: anchors, the circular mean).

Expected values come from closed forms or finite differences, never from the code's outputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from formation.analysis import analyse
from formation.frames import rotation_2d
from formation.kinematics import integrate
from formation.laws.bearing import scaled_target, unit_rows
from formation.metrics import measured_rate, target_errors
from formation.model import FormationModel
from formation.plugins import law_of, parse_spec
from formation.reference import simulate
from formation.rigidity import edge_vectors
from formation.sensing import Sensor, SensorStreams
from formation.spec import FormationSpec
from formation.stability import world_field
from formation.theory import graph_laplacian
from protocol.controller import LocalController
from tests.conftest import spec_dict
from tests.test_theory import numeric_jacobian


def spec_under(law: str, base: str = "rectangle_2d", ticks: int | None = None, **control: Any) -> FormationSpec:
    doc = spec_dict(base)
    doc["control"] = {"law": law, **control}
    if ticks is not None:
        doc["run"] = doc.get("run", {}) | {"duration": ticks * doc.get("run", {}).get("dt", 0.01)}
    return parse_spec(doc)


def with_frames(spec: FormationSpec, degrees: dict[int, float]) -> FormationSpec:
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": spec.control.law}
    for a in doc["agents"]:
        if a["id"] in degrees:
            a["frame_deg"] = degrees[a["id"]]
            a["allow_misaligned"] = True
    return parse_spec(doc)


def fd_jacobian(model: FormationModel, p: np.ndarray) -> np.ndarray:
    """Central differences of the spec's law as the agents compute it (world frame)."""
    return numeric_jacobian(model, p, field=world_field)


def late_rate(t: np.ndarray, err: np.ndarray, lo: float, hi: float) -> float:
    """Log-slope of ``err`` where it lies in [lo, hi] (m): the linear regime, above rounding."""
    w = (err >= lo) & (err <= hi)
    assert w.sum() >= 20
    return float(-np.polyfit(t[w], np.log(err[w]), 1)[0])


# --------------------------------------------------------------------------- displacement


@pytest.mark.parametrize("base", ["rectangle_2d", "tetrahedron_3d"])
def test_displacement_linearisation_is_the_graph_laplacian(base: str) -> None:
    spec = spec_under("displacement", base, shape_gain=0.7)
    a = analyse(spec)
    J = fd_jacobian(a.model, a.target)
    L = graph_laplacian(a.model.edges, a.model.n)
    assert np.allclose(J, -0.7 * np.kron(L, np.eye(a.model.d)), atol=1e-7)
    assert a.rates.continuous == pytest.approx(0.7 * np.sort(np.linalg.eigvalsh(L))[1], rel=1e-12)


def test_displacement_with_aligned_frames_reaches_the_target_at_the_predicted_rate() -> None:
    spec = spec_under("displacement", ticks=2000)
    a = analyse(spec)
    traj = simulate(a.model)
    np.testing.assert_allclose(traj.p[-1], a.target, atol=1e-12)  # the target itself (centroid kept, Lemma 1)
    err = target_errors(a.model, a.target, traj.p)
    rate = measured_rate(traj.t, err)
    assert rate is not None
    lam2 = 2.0  # the rectangle graph's Laplacian: eigenvalues 0, 2, 4, 4 (a 4-cycle plus one diagonal)
    assert a.rates.continuous == pytest.approx(lam2, rel=1e-12)
    assert rate == pytest.approx(-np.log(1 - 0.01 * lam2) / 0.01, rel=1e-4)  # sampled: I - dt k L


def test_displacement_with_a_common_compass_error_settles_rotated_by_it() -> None:
    delta = 10.0
    spec = with_frames(spec_under("displacement"), {i: delta for i in (1, 2, 3, 4)})
    a = analyse(spec)
    assert any("compass agent 3 is misaligned by 10 deg" in w for w in a.warnings)
    traj = simulate(a.model, ticks=2000)
    c = a.target.mean(axis=0)
    rotated = c + (a.target - c) @ rotation_2d(delta).T  # R(delta)(p* - c) + c
    np.testing.assert_allclose(traj.p[-1], rotated, atol=1e-12)
    np.testing.assert_allclose(traj.p[-1].mean(axis=0), traj.p[0].mean(axis=0), atol=1e-12)  # no drift


def test_displacement_with_unequal_compass_errors_drifts_as_predicted() -> None:
    """p' = -k (L p + b), b_i = sum_j R_i z*_ij: the centroid moves at -k mean(b) from the first
    tick (exactly, in discrete time too: 1^T L = 0), the shape settles to q = -L^+ (b - 1 mean b)."""
    errors = {1: 3.0, 2: -2.0, 3: 5.0, 4: 0.0}
    spec = with_frames(spec_under("displacement"), errors)
    a = analyse(spec)
    model = a.model
    ticks = 2500
    traj = simulate(model, ticks=ticks)
    b = np.zeros((model.n, 2))
    for i in range(model.n):
        R = rotation_2d(errors[int(model.ids[i])])
        for s in np.flatnonzero(model.slot_valid[i]):
            j = model.slot_index[i, s]
            b[i] += R @ (a.target[j] - a.target[i])
    velocity = -b.mean(axis=0)  # k = 1
    assert np.linalg.norm(velocity) > 0.05  # it does drift (m/s)
    drift = traj.p[-1].mean(axis=0) - traj.p[0].mean(axis=0)
    np.testing.assert_allclose(drift, ticks * 0.01 * velocity, rtol=1e-10)
    L = graph_laplacian(model.edges, model.n)
    q = -np.linalg.pinv(L) @ (b + velocity)
    np.testing.assert_allclose(traj.p[-1] - traj.p[-1].mean(axis=0), q, atol=1e-9)


# --------------------------------------------------------------------------- bearing


@pytest.mark.parametrize("base", ["rectangle_2d", "tetrahedron_3d"])
def test_bearing_linearisation_matches_finite_differences(base: str) -> None:
    spec = spec_under("bearing", base, shape_gain=1.5)
    a = analyse(spec)
    p = scaled_target(a.target, a.model.positions0)
    J = fd_jacobian(a.model, p)
    lin = law_of(spec).linearisation(a.model, a.target)
    assert lin is not None
    assert np.allclose(J, -lin.F, atol=1e-7)
    # the trivial motions: d translations and the scaling about the centroid
    assert a.rates.null_dimension == a.model.d + 1
    assert np.allclose(J @ (p - p.mean(axis=0)).reshape(-1), 0.0, atol=1e-7)


@pytest.mark.parametrize(("base", "gain"), [("rectangle_2d", 5.0), ("tetrahedron_3d", 1.0)])
def test_bearing_reaches_the_bearings_keeps_the_centroid_and_the_scale_identity(base: str, gain: float) -> None:
    """Centroid: invariant. Scale: (p - c)^T v = sum_k e_k^T P(g_k) g*_k = 0 at every tick, so
    |p(k+1) - c|^2 = |p(k) - c|^2 + |p(k+1) - p(k)|^2 exactly; the target's bearings are reached."""
    spec = spec_under("bearing", base, shape_gain=gain)
    a = analyse(spec)
    traj = simulate(a.model)
    p, m = traj.p, a.model
    c0 = p[0].mean(axis=0)
    np.testing.assert_allclose(p[-1].mean(axis=0), c0, atol=1e-12)
    size = np.sum((p - c0) ** 2, axis=(1, 2))
    steps = np.sum(np.diff(p, axis=0) ** 2, axis=(1, 2))
    np.testing.assert_allclose(size[1:] - size[0], np.cumsum(steps), rtol=1e-9, atol=1e-12)
    bearings = unit_rows(edge_vectors(p[-1], m.edges))
    np.testing.assert_allclose(bearings, unit_rows(edge_vectors(a.target, m.edges)), atol=1e-10)
    # where it ends: the target at the initial centroid and the (slightly grown) final scale
    final = scaled_target(a.target, p[-1])
    np.testing.assert_allclose(p[-1], final, atol=1e-9)
    err = np.linalg.norm(p - final, axis=(1, 2))
    rate = late_rate(traj.t, err, 1e-8, 1e-4)
    assert rate == pytest.approx(a.rates.discrete, rel=1e-2)  # predicted at the initial scale


# --------------------------------------------------------------------------- orientation alignment


def test_orientation_alignment_with_anchors_reaches_the_target_at_the_predicted_rate() -> None:
    """Orientation agents 1, 2 anchor the estimates; agents 3, 4 have random frames."""
    spec = spec_under("orientation-alignment")
    a = analyse(spec)
    assert not np.allclose(a.model.frames[2:], np.eye(2))  # random frames on the others
    traj = simulate(a.model)
    np.testing.assert_allclose(traj.p[-1] - traj.p[-1].mean(axis=0), a.target - a.target.mean(axis=0), atol=1e-9)
    # slowest mode: the estimator's, k_o lambda_min(L_theta), L_theta the Laplacian without the anchors
    L = graph_laplacian(a.model.edges, a.model.n)
    slow = float(np.linalg.eigvalsh(L[2:, 2:]).min())
    assert slow < 2.0  # slower than the displacement part (lambda_2(L) = 2)
    assert a.rates.continuous == pytest.approx(slow, rel=1e-12)
    err = target_errors(a.model, a.target, traj.p)
    assert late_rate(traj.t, err, 1e-9, 1e-6) == pytest.approx(-np.log(1 - 0.01 * slow) / 0.01, rel=2e-3)


def test_orientation_alignment_linearisation_blocks() -> None:
    """The position block, by finite differences at exact estimates (aligned frames: w = 1 is
    exact), is -k_s (L x I); the estimator block is k_o times the anchor-free Laplacian."""
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": "orientation-alignment", "shape_gain": 0.8, "orientation_gain": 1.7}
    for a in doc["agents"]:
        a["frame_deg"] = 0.0
    a = analyse(parse_spec(doc))
    L = graph_laplacian(a.model.edges, a.model.n)
    assert np.allclose(fd_jacobian(a.model, a.target), -0.8 * np.kron(L, np.eye(2)), atol=1e-7)
    lin = law_of(a.model.spec).linearisation(a.model, a.target)
    assert lin is not None
    assert np.allclose(lin.F[:8, :8], 0.8 * np.kron(L, np.eye(2)))
    assert np.allclose(lin.F[8:, 8:], 1.7 * L[2:, 2:])  # anchors 1, 2 removed
    assert lin.trivial == 2


def test_orientation_alignment_without_anchors_settles_rotated_by_the_circular_mean() -> None:
    """No orientation agent: y_i = e^{-i theta_i} w_i runs average consensus, so the estimates
    settle at theta_i + arg c, c = mean e^{-i theta_i}, and the formation at the target rotated
    by arg sum e^{i theta_i}."""
    doc = spec_dict("rectangle_2d_shape_only")
    doc["control"] = {"law": "orientation-alignment"}
    a = analyse(parse_spec(doc))
    theta = np.arctan2(a.model.frames[:, 1, 0], a.model.frames[:, 0, 0])
    assert np.ptp(theta) > 1.0  # frames far apart
    phi = float(np.angle(np.exp(1j * theta).sum()))
    final = simulate(a.model).p[-1]
    x, y = final - final.mean(axis=0), a.target - a.target.mean(axis=0)
    angle = np.arctan2(np.sum(y[:, 0] * x[:, 1] - y[:, 1] * x[:, 0]), np.sum(y * x))
    assert angle == pytest.approx(phi, abs=1e-9)
    np.testing.assert_allclose(x, y @ rotation_2d(np.rad2deg(phi)).T, atol=1e-9)


def test_per_agent_controllers_on_the_transport_contract_equal_the_reference_bit_for_bit() -> None:
    """The exchange contract, emulated without a network: each agent publishes (p_i(k), x_i(k));
    at tick k it reads (p_j, x_j) of tick max(k - tau, 0), its Sensor applies noise and loss with
    hold to both, its LocalController returns u_i and x_i(k+1); the coordinator integrates on
    floats. The result must be the reference simulator's trajectory exactly."""
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": "orientation-alignment", "orientation_gain": 2.0}
    doc["run"] = {"duration": 3.0, "seed": 7}
    doc |= {"noise": {"position_sigma": 0.02}, "delay": {"steps": 2}, "loss": {"probability": 0.3}}
    spec = parse_spec(doc)
    model = analyse(spec).model
    ref = simulate(model)
    tau, ids = spec.delay.steps, [int(i) for i in model.ids]
    rows = {a: r for r, a in enumerate(ids)}
    sensors, controllers, neighbours = [], [], []
    for r, agent in enumerate(ids):
        nb = model.neighbourhood(agent)
        sensors.append(Sensor(model.frames[r].copy(), SensorStreams(spec.run.seed, agent, len(nb.ids), 2,
                                                                    spec.noise.position_sigma,
                                                                    spec.loss.probability)))
        controllers.append(LocalController.for_agent(nb))
        neighbours.append([rows[j] for j in nb.ids])
    p = model.positions0.tolist()
    published: list[list[tuple[list[float], tuple[float, ...]]]] = []  # per tick: (p_i, x_i) of every agent
    frames = model.frames.tolist()
    out = [p]
    for k in range(spec.run.ticks):
        published.append([(p[r], controllers[r].exchange) for r in range(model.n)])
        source = published[max(k - tau, 0)]
        commands = []
        for r in range(model.n):
            z = sensors[r].sense(k, p[r], [source[j][0] for j in neighbours[r]])
            held = sensors[r].hold_exchange([source[j][1] for j in neighbours[r]])
            commands.append(controllers[r].command(z, held))
        p = integrate(p, commands, frames, spec.run.dt)
        out.append(p)
    assert sum(s.lost_total for s in sensors) > 0  # loss happened (and was held alike)
    np.testing.assert_array_equal(np.array(out), ref.p)
    assert float(np.max(np.abs(np.array(out)[-1] - np.array(out)[0]))) > 0.1
