"""The reference simulator against the paper's results, Lemmas 1-2, the predicted rates and an
independent per-agent implementation of the discrete-time semantics (README)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis import analyse
from formation.frames import STREAM_LOSS, STREAM_NOISE, agent_rng, rotation_2d
from formation.metrics import target_errors
from formation.model import compile_model
from formation.plugins import load_spec, parse_spec
from formation.reference import simulate
from formation.sensing import SensorStreams
from formation.spec import FormationSpec
from tests.conftest import SPECS, spec_dict

RECT = SPECS / "rectangle_2d.toml"


def run(spec: FormationSpec, ticks: int | None = None) -> np.ndarray:
    return simulate(compile_model(spec), ticks=ticks).p


def test_rectangle_reaches_the_prescribed_target_with_the_centroid_preserved() -> None:
    p = run(load_spec(RECT))
    final = p[-1]
    assert np.allclose(final[1] - final[0], [0.0, 3.0], atol=1e-8)
    assert np.allclose(final[3] - final[0], [4.0, 0.0], atol=1e-8)
    assert np.allclose(final[2] - final[0], [4.0, 3.0], atol=1e-8)
    # Lemma 1, in discrete time as well: sum of world commands is zero at every tick
    assert np.allclose(p.mean(axis=1), [1.75, 1.75], atol=1e-12)


def test_shape_only_reaches_the_shape_but_not_a_prescribed_orientation() -> None:
    spec = load_spec(SPECS / "rectangle_2d_shape_only.toml")
    p = run(spec)
    final = p[-1]
    pairs = {(0, 1): 3.0, (2, 3): 3.0, (1, 2): 4.0, (0, 3): 4.0, (0, 2): 5.0, (1, 3): 5.0}  # (2,4) is no edge
    for (i, j), dist in pairs.items():
        assert np.linalg.norm(final[i] - final[j]) == pytest.approx(dist, abs=1e-9)
    assert np.allclose(p.mean(axis=1), [1.75, 1.75], atol=1e-12)
    angle = np.degrees(np.arctan2(*(final[1] - final[0])[::-1]))
    assert abs(angle - 90.0) > 1.0  # the edge (1,2) ends up rotated away from the y-axis


def test_tetrahedron_reaches_its_prescribed_edge_directions() -> None:
    p = run(load_spec(SPECS / "tetrahedron_3d.toml"))
    rel = p[-1] - p[-1][0]
    assert np.allclose(rel, [[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], atol=1e-8)
    assert np.allclose(p.mean(axis=1), p[0].mean(axis=0), atol=1e-12)


@pytest.mark.parametrize("name", ["rectangle_2d", "rectangle_2d_shape_only", "tetrahedron_3d"])
def test_measured_rate_matches_the_linearisation(name: str) -> None:
    spec = load_spec(SPECS / f"{name}.toml")
    a = analyse(spec)
    traj = simulate(a.model)
    err = target_errors(a.model, a.target, traj.p)
    window = (err < 1e-3 * err[0]) & (err > 1e-10)
    slope = -np.polyfit(traj.t[window], np.log(err[window]), 1)[0]
    assert slope == pytest.approx(a.rates.discrete, rel=0.02)
    # the paper's expression, sampled the same way, is not what the system does (without
    # orientation control it is wrong by a factor of about two)
    assert a.rates.paper is not None
    paper_discrete = -np.log(abs(1 - spec.run.dt * a.rates.paper)) / spec.run.dt
    if name == "rectangle_2d_shape_only":
        assert abs(slope - paper_discrete) / slope > 0.4


def with_frames(doc: dict[str, Any], frames: dict[int, float]) -> FormationSpec:
    for agent in doc["agents"]:
        if agent["id"] in frames:
            agent["frame_deg"] = frames[agent["id"]]
    return parse_spec(doc)


def test_lemma2_frames_of_non_orientation_agents_do_not_matter() -> None:
    base = with_frames(spec_dict("rectangle_2d"), {3: 0.0, 4: 0.0})
    rotated = with_frames(spec_dict("rectangle_2d"), {3: 137.0, 4: -71.5})
    random_a = parse_spec(spec_dict("rectangle_2d") | {"run": {"seed": 11, "duration": 10.0}})
    random_b = parse_spec(spec_dict("rectangle_2d") | {"run": {"seed": 12, "duration": 10.0}})
    assert not np.allclose(compile_model(random_a).frames, compile_model(random_b).frames)
    p0 = run(base, ticks=1000)
    assert np.max(np.abs(run(rotated, ticks=1000) - p0)) < 1e-12
    assert np.max(np.abs(run(random_a) - p0)) < 1e-12
    assert np.max(np.abs(run(random_b) - p0)) < 1e-12


def test_lemma2_holds_with_delay_and_loss() -> None:
    changes = {"delay": {"steps": 3}, "loss": {"probability": 0.3}, "run": {"duration": 10.0, "seed": 5}}
    a = with_frames(spec_dict("rectangle_2d") | changes, {3: 0.0, 4: 0.0})
    b = with_frames(spec_dict("rectangle_2d") | changes, {3: -120.0, 4: 33.0})
    assert np.max(np.abs(run(a) - run(b))) < 1e-12


def test_a_common_compass_error_rotates_the_whole_formation_by_that_angle() -> None:
    delta = 7.0
    doc = spec_dict("rectangle_2d")
    for agent in doc["agents"][:2]:
        agent.update(frame_deg=delta, allow_misaligned=True)
    final = run(parse_spec(doc))[-1]
    expected = rotation_2d(delta) @ np.array([0.0, 3.0])
    assert np.allclose(final[1] - final[0], expected, atol=1e-8)


def independent_simulation(spec: FormationSpec, frozen: dict[int, int] | None = None,
                           silent: dict[tuple[int, int], int] | None = None) -> np.ndarray:
    """The README's discrete-time semantics, written out per agent with plain loops.

    Shares nothing with the simulator but the random streams and the frames. ``frozen`` (agent
    id -> tick) stops an agent from that tick on; ``silent`` ((reader, source) ids -> tick) makes
    ``reader`` hold its last reading of ``source`` from that tick on.
    """
    frozen, silent = frozen or {}, silent or {}
    model = compile_model(spec)
    ids = [int(i) for i in model.ids]
    n, d = model.n, model.d
    tau, sigma, ploss = spec.delay.steps, spec.noise.position_sigma, spec.loss.probability
    ks, ko, dt, vmax = spec.control.shape_gain, spec.control.orientation_gain, spec.run.dt, spec.control.max_speed
    nbrs: dict[int, list[int]] = {i: [] for i in range(n)}
    dist = {}
    for e in spec.edges:
        a, b = ids.index(e.agents[0]), ids.index(e.agents[1])
        nbrs[a].append(b)
        nbrs[b].append(a)
        dist[(a, b)] = dist[(b, a)] = e.distance
    want = {}
    for o in spec.orientation:
        a, b = ids.index(o.agents[0]), ids.index(o.agents[1])
        want[(a, b)] = np.array(o.vector)
        want[(b, a)] = -np.array(o.vector)
    noise_rng = [agent_rng(spec.run.seed, ids[i], STREAM_NOISE) for i in range(n)]
    loss_rng = [agent_rng(spec.run.seed, ids[i], STREAM_LOSS) for i in range(n)]
    hist = [model.positions0.copy()]
    held: dict[tuple[int, int], np.ndarray] = {}
    for k in range(spec.run.ticks):
        p = hist[-1]
        src = hist[max(k - tau, 0)]
        new = p.copy()
        for i in range(n):
            Q = model.frames[i].T
            js = sorted(nbrs[i])
            w = sigma * noise_rng[i].standard_normal((len(js), d)) if sigma > 0 else np.zeros((len(js), d))
            lost = loss_rng[i].random(len(js)) < ploss if ploss > 0 else np.zeros(len(js), bool)
            u = np.zeros(d)
            for s, j in enumerate(js):
                cut = k >= silent.get((ids[i], ids[j]), spec.run.ticks + 1)
                if k == 0 or not (lost[s] or cut):
                    held[(i, j)] = src[j]
                z = Q @ (held[(i, j)] - p[i]) + w[s]
                u += ks * (z @ z - dist[(i, j)] ** 2) * z
                if (i, j) in want:
                    u += ko * (z - want[(i, j)])
            v = model.frames[i] @ u
            if vmax is not None and np.linalg.norm(v) > vmax:
                v = v * vmax / np.linalg.norm(v)
            if k >= frozen.get(ids[i], spec.run.ticks + 1):
                v = np.zeros(d)
            new[i] = p[i] + dt * v
        hist.append(new)
    return np.array(hist)


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"noise": {"position_sigma": 0.05}},
        {"delay": {"steps": 3}},
        {"loss": {"probability": 0.3}},
        {"noise": {"position_sigma": 0.02}, "delay": {"steps": 2}, "loss": {"probability": 0.2},
         "control": {"shape_gain": 0.8, "orientation_gain": 1.5, "max_speed": 0.5}},
        {"loss": {"probability": 1.0}},
    ],
    ids=["nominal", "noise", "delay", "loss", "all", "all-lost"],
)
def test_reference_equals_an_independent_per_agent_implementation(changes: dict[str, Any]) -> None:
    doc = spec_dict("rectangle_2d") | changes
    doc["run"] = {"dt": 0.01, "duration": 3.0, "seed": 4}
    spec = parse_spec(doc)
    assert np.max(np.abs(simulate(compile_model(spec)).p - independent_simulation(spec))) < 1e-12


def test_tetrahedron_with_everything_equals_the_independent_implementation() -> None:
    doc = spec_dict("tetrahedron_3d") | {"noise": {"position_sigma": 0.01}, "delay": {"steps": 1},
                                         "loss": {"probability": 0.1}}
    doc["run"] = {"dt": 0.01, "duration": 2.0, "seed": 9}
    spec = parse_spec(doc)
    assert np.max(np.abs(simulate(compile_model(spec)).p - independent_simulation(spec))) < 1e-12


@pytest.mark.parametrize("changes", [{}, {"noise": {"position_sigma": 0.02}, "delay": {"steps": 2},
                                           "loss": {"probability": 0.2}}], ids=["nominal", "all"])
def test_a_frozen_agent_and_its_silent_readings_equal_the_independent_implementation(
        changes: dict[str, Any]) -> None:
    """A lost agent replayed: agent 4 stops at tick 120; agent 1 last hears of it at tick 119,
    agent 3 at tick 120 (the two cases of a distributed run, see test_faults_processes.py)."""
    doc = spec_dict("rectangle_2d") | changes
    doc["run"] = {"dt": 0.01, "duration": 3.0, "seed": 4}
    spec = parse_spec(doc)
    model = compile_model(spec)
    frozen, silent = {4: 120}, {(1, 4): 120, (3, 4): 121}
    traj = simulate(model, frozen_from=frozen, silent_from=silent)
    assert np.max(np.abs(traj.p - independent_simulation(spec, frozen, silent))) < 1e-12
    plain = simulate(model)
    row = model.index_of(4)
    assert np.array_equal(traj.p[:121], plain.p[:121])  # nothing changes before the loss
    assert np.all(traj.p[120:, row] == traj.p[120, row])  # frozen from tick 120 on
    assert not np.array_equal(traj.p[121:], plain.p[121:])
    if not changes:  # one held reading per tick from the cut on, nothing else lost
        assert traj.lost.tolist() == [300 - 120, 0, 300 - 121, 0]
    else:
        assert np.all(traj.lost[[0, 2]] > plain.lost[[0, 2]])


def test_fault_arguments_are_checked() -> None:
    model = compile_model(load_spec(RECT))
    with pytest.raises(ValueError, match=r"^frozen_from: agent 9 is not in the spec$"):
        simulate(model, ticks=5, frozen_from={9: 1})
    with pytest.raises(ValueError, match=r"^silent_from: agent 4 is not a neighbour of agent 2$"):
        simulate(model, ticks=5, silent_from={(2, 4): 1})
    with pytest.raises(ValueError, match=r"every reading of tick 0 arrives"):
        simulate(model, ticks=5, silent_from={(1, 4): 0})


def test_same_seed_same_trajectory_other_seed_other_trajectory() -> None:
    doc = spec_dict("rectangle_2d") | {"noise": {"position_sigma": 0.05}, "loss": {"probability": 0.2}}
    doc["run"] = {"duration": 5.0, "seed": 1}
    a, b = run(parse_spec(doc)), run(parse_spec(doc))
    assert np.array_equal(a, b)
    doc["run"]["seed"] = 2
    assert not np.allclose(a, run(parse_spec(doc)))


def test_block_draws_equal_tick_by_tick_draws() -> None:
    bulk = SensorStreams(3, 7, 4, 3, 0.1, 0.5)
    single = SensorStreams(3, 7, 4, 3, 0.1, 0.5)
    noise, lost = bulk.draw(300)
    for t in range(300):
        n1, l1 = single.draw(1)
        assert np.array_equal(n1[0], noise[t])
        assert np.array_equal(l1[0], lost[t])


def test_max_speed_is_respected() -> None:
    doc = spec_dict("rectangle_2d") | {"control": {"max_speed": 0.25}}
    doc["run"] = {"duration": 5.0}
    p = run(parse_spec(doc))
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1) / 0.01
    assert speed.max() <= 0.25 * (1 + 1e-12)
    assert speed.max() > 0.2  # the limit is active at the start


def test_simulate_writes_the_output_contract(tmp_path: Path, cli: Callable[..., tuple[int, str, str]]) -> None:
    code, out, err = cli("simulate", str(RECT), "--out", str(tmp_path), "--no-record")
    assert code == 0, err
    assert re.search(r"^converged\s+True$", out, re.M), out  # the row, not "not converged" or a word
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("spec", "backend", "dimension", "ids", "dt", "ticks", "initial_positions", "final_positions",
                "target_positions", "centroid_initial", "centroid_final", "max_distance_error",
                "orientation_error_deg", "predicted_rate", "measured_rate", "converged", "wall_time_s", "ticks_per_s"):
        assert key in s, key
    assert s["backend"] == "reference"
    assert s["ids"] == [1, 2, 3, 4]
    assert s["ticks"] == 6000
    assert s["converged"] is True
    assert s["max_distance_error"] < 1e-9
    with np.load(tmp_path / "trajectory.npz") as npz:
        assert npz["t"].shape == (6001,)
        assert npz["p"].shape == (6001, 4, 2)
        assert list(npz["ids"]) == [1, 2, 3, 4]
        assert np.allclose(npz["p"][-1], s["final_positions"], atol=0)
        assert npz["t"][-1] == pytest.approx(60.0)
    assert s["measured_rate"] == pytest.approx(s["predicted_rate_discrete"], rel=0.02)
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


#: The paper's rectangle (specs/rectangle_2d.toml) worked out by hand: initial positions, the
#: target (a 4 x 3 rectangle with p2 - p1 = (0, 3), p4 - p1 = (4, 0), centred on the initial
#: centroid, Lemma 1) and its mirror image across the line of the orientation vector (0, 3).
RECT_P0 = np.array([[0.0, 0.0], [-1.0, 4.0], [5.0, 3.0], [3.0, 0.0]])
RECT_TARGET = RECT_P0.mean(axis=0) + np.array([[-2.0, -1.5], [-2.0, 1.5], [2.0, 1.5], [2.0, -1.5]])
RECT_MIRROR = RECT_TARGET * [-1.0, 1.0] + [2 * RECT_P0.mean(axis=0)[0], 0.0]
RECT_EDGES = [(0, 1, 3.0), (0, 2, 5.0), (0, 3, 4.0), (1, 2, 4.0), (2, 3, 3.0)]
RECT_ORIENTATION = [(0, 1, np.array([0.0, 3.0]))]


def rectangle_law(p: np.ndarray) -> np.ndarray:
    """Eq. (15) for the rectangle in the world frame (every frame aligned), written out by hand:
    p (8,) -> u (8,)."""
    p = p.reshape(4, 2)
    u = np.zeros((4, 2))
    for i, j, d in RECT_EDGES:
        z = p[j] - p[i]
        e = z @ z - d * d
        u[i] += e * z
        u[j] -= e * z
    for i, j, v in RECT_ORIENTATION:
        u[i] += (p[j] - p[i]) - v
        u[j] -= (p[j] - p[i]) - v
    return u.ravel()


def rectangle_rates() -> dict[str, float]:
    """The check report's rates from an independent computation: the eigenvalues of the central
    difference Jacobian of :func:`rectangle_law` at the target (two zeros: the translations), and
    the paper's Theorem 3 matrix R^T R + L_o x I built from the edge list."""
    x, h = RECT_TARGET.ravel(), 1e-6
    J = np.array([(rectangle_law(x + h * e) - rectangle_law(x - h * e)) / (2 * h) for e in np.eye(8)]).T
    lam = np.sort(np.linalg.eigvals(-J).real)
    assert np.all(np.abs(lam[:2]) < 1e-8)  # the translations
    R = np.zeros((len(RECT_EDGES), 8))
    for k, (i, j, _) in enumerate(RECT_EDGES):
        z = RECT_TARGET[j] - RECT_TARGET[i]
        R[k, 2 * j:2 * j + 2], R[k, 2 * i:2 * i + 2] = z, -z
    L = np.zeros((4, 4))
    for i, j, _ in RECT_ORIENTATION:
        L[[i, j], [i, j]] += 1.0
        L[i, j] -= 1.0
        L[j, i] -= 1.0
    paper = np.sort(np.linalg.eigvalsh(R.T @ R + np.kron(L, np.eye(2))))
    dt = 0.01
    return {"continuous": float(lam[2]), "discrete": float(-np.log(1.0 - dt * lam[2]) / dt),
            "paper": float(paper[2]), "dt_max": float(2.0 / lam[-1])}


def test_check_reports_well_posed(cli: Callable[..., tuple[int, str, str]]) -> None:
    code, out, err = cli("check", str(RECT))
    assert (code, err) == (0, "")
    assert out.rstrip().endswith("result          well posed")
    rates = rectangle_rates()

    def number(pattern: str) -> float:
        m = re.search(pattern, out, re.M)
        assert m, (pattern, out)
        return float(m.group(1))

    # Laman: 5 edges on 4 agents in 2-D, 2n - 3 = 5 needed
    assert re.search(r"^rigidity +generic rank 5 / 5 \(= 2n - 3\): rigid$", out, re.M), out
    assert re.search(r"rank R\(target\) = 5: infinitesimally rigid$", out, re.M), out
    shown = {int(m.group(1)): [float(v) for v in m.group(2).split(",")]
             for m in re.finditer(r"^  agent (\d+) +target \[(.*)\]$", out, re.M)}
    np.testing.assert_allclose([shown[i] for i in (1, 2, 3, 4)], RECT_TARGET, atol=5e-7)  # printed to 6 digits
    assert re.search(r"^orientation +2 orientation agents, vectors span 1-D", out, re.M), out
    assert number(r"initial formation is ([\d.]+) m from the target") == pytest.approx(
        np.linalg.norm(RECT_P0 - RECT_TARGET), rel=5e-4)  # %.4g: sqrt(3.5)
    assert number(r"m from the target, ([\d.]+) m from the mirror") == pytest.approx(
        np.linalg.norm(RECT_P0 - RECT_MIRROR), rel=5e-4)  # sqrt(75.5)
    assert number(r"predicted local rate ([\d.]+) 1/s") == pytest.approx(rates["continuous"], rel=5e-6)  # %.6g
    assert number(r"sampled at dt = 0\.01: ([\d.]+) 1/s") == pytest.approx(rates["discrete"], rel=5e-6)
    assert number(r"Theorem 3 expression .* = ([\d.]+) 1/s") == pytest.approx(rates["paper"], rel=5e-6)
    assert number(r"^sampling +stable for dt < 2/lambda_max = ([\d.]+) s$") == pytest.approx(rates["dt_max"], rel=5e-4)

    code, out, _ = cli("check", str(RECT), "--json")
    report = json.loads(out)
    assert (report["generic_rank"], report["required_rank"], report["target_rank"]) == (5, 5, 5)
    assert report["generically_rigid"]
    assert report["infinitesimally_rigid"]
    assert report["minimal_orientation"] is True
    assert (report["orientation_agents"], report["orientation_rank"]) == (2, 1)
    np.testing.assert_allclose(report["target_positions"], RECT_TARGET, atol=1e-9)
    np.testing.assert_allclose(report["reflected_positions"], RECT_MIRROR, atol=1e-9)
    assert report["distance_to_target"] == pytest.approx(np.sqrt(3.5), rel=1e-12)
    assert report["distance_to_reflected"] == pytest.approx(np.sqrt(75.5), rel=1e-12)
    # the finite-difference Jacobian is good to ~1e-9 relative at this step
    assert report["predicted_rate"] == pytest.approx(rates["continuous"], rel=1e-7)
    assert report["predicted_rate_discrete"] == pytest.approx(rates["discrete"], rel=1e-7)
    assert report["paper_rate"] == pytest.approx(rates["paper"], rel=1e-9)
    assert report["dt_max"] == pytest.approx(rates["dt_max"], rel=1e-7)
    assert report["null_dimension"] == 2


def test_a_run_that_ends_in_the_mirror_image_says_so(tmp_path: Path, write_spec: Callable[..., Path],
                                                      cli: Callable[..., tuple[int, str, str]]) -> None:
    """Sec. 3.2: one orientation edge in 2-D fixes the orientation only up to a reflection across
    it. From these initial positions (nearer the target than its mirror, as the check's target is
    the nearer realisation) the rectangle still converges to the mirror image: ``converged`` is
    false, ``converged_to_reflection`` true, and ``formation check`` warned."""
    doc = spec_dict("rectangle_2d")
    for agent, position in zip(doc["agents"], [[1.6, 5.6], [-1.7, 5.5], [-0.2, 0.8], [4.4, 0.7]], strict=True):
        agent["position"] = position
    spec = write_spec(doc)  # 60 s: |p - p_mirror| decays like exp(-0.35 t), to ~1e-8 m
    code, out, _ = cli("check", str(spec))
    assert code == 0
    assert re.search(r"^warning +reflection ambiguity: .* the run may converge to the mirror image$", out, re.M), out
    code, _, err = cli("simulate", str(spec), "--out", str(tmp_path / "out"), "--no-record", "--quiet")
    assert code == 0, err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (s["converged"], s["converged_to_reflection"]) == (False, True)
    final = np.array(s["final_positions"])
    # independently: the rectangle mirrored across the vertical orientation edge, p4 - p1 = (-4, 0)
    # instead of (4, 0), around the preserved centroid (Lemma 1)
    c = np.mean([a["position"] for a in doc["agents"]], axis=0)
    mirror = c + np.array([[2.0, -1.5], [2.0, 1.5], [-2.0, 1.5], [-2.0, -1.5]])
    np.testing.assert_allclose(final, mirror, atol=1e-6)
    assert s["max_distance_error"] < 1e-6  # the shape is right, only its handedness is not
