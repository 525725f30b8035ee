"""The compiled formation: the spec turned into the arrays every backend computes with, and its
realised target (:func:`realise_target`: the well-posedness checks of ``formation check`` and a
configuration meeting every distance and orientation constraint, ``FormationModel.realised``).

Agents are indexed ``0..n-1`` in ascending id order. Neighbour tables are padded to the
largest degree ``K``; a padded slot points at the agent itself with desired distance 0 and no
orientation target, so it contributes exactly ``0.0`` to the control law (``e = 0``, ``z = 0``).
The slots of agent ``i`` list its neighbours in ascending id order, the order in which the
agent process draws its noise and loss numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from formation.errors import IllPosedError
from formation.frames import (
    STREAM_FRAME,
    agent_rng,
    heading_frame,
    random_angle_deg,
    random_rotation,
    rotation_2d,
    rotation_rpy,
)
from formation.rigidity import (
    DENSE_MAX_UNKNOWNS,
    SingularExtremes,
    align_orientation,
    degeneracy_tolerance,
    generic_rank,
    realise,
    reflect,
    rigid_rank,
    singular_extremes,
)
from formation.spec import FormationSpec

if TYPE_CHECKING:
    from formation.dynamics import BoundDynamics
    from formation.law import AgentLaw, BoundLaw

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Relative tolerance (times the largest distance) below which constraints count as met.
REALISATION_TOL = 1e-9
#: A formation is *soft* when the smallest non-zero singular value of its rigidity matrix at the
#: target is below this fraction of the largest (a long strip, a ring of many agents).
SOFT_RATIO = 1e-2
#: A soft formation whose realisation stalls within this fraction of the scale (the largest
#: distance) is realisable: the descent crawls along its slowest mode (reported), it is not
#: stuck against an inconsistency. A stiff one, or a larger miss, is an error.
STALL_FRACTION = 1e-2


@dataclass(frozen=True)
class Neighbourhood:
    """What agent ``agent_id`` is told about its own constraints (local data only).

    ``ids`` (k,) neighbour ids ascending; ``distance_sq`` (k,) desired squared distances;
    ``desired`` (k, d) desired ``p_j - p_i`` as given in the spec's world frame (zero where
    ``oriented`` is false); ``oriented`` (k,) whether the edge carries an orientation constraint;
    ``law`` the spec's control law with this agent's constant data and exchange layout.
    """

    agent_id: int
    ids: tuple[int, ...]
    distance_sq: FloatArray
    desired: FloatArray
    oriented: BoolArray
    law: AgentLaw


@dataclass(frozen=True)
class FormationModel:
    """Arrays of one formation. Shapes: n agents, m edges, mo orientation edges, d dims, K slots."""

    spec: FormationSpec
    ids: IntArray  # (n,)
    positions0: FloatArray  # (n, d) initial world positions
    edges: IntArray  # (m, 2) agent indices
    distances: FloatArray  # (m,)
    orient_edges: IntArray  # (mo, 2) agent indices, vector = p[:,1] - p[:,0]
    orient_vectors: FloatArray  # (mo, d)
    frames: FloatArray  # (n, d, d) local axes in world coordinates (R_i); Q_i = R_i.T
    slot_index: IntArray  # (n, K) neighbour index per slot (self for padding)
    slot_valid: BoolArray  # (n, K)
    slot_distance_sq: FloatArray  # (n, K)
    slot_desired: FloatArray  # (n, K, d)
    slot_oriented: BoolArray  # (n, K)
    headings: FloatArray | None = None  # (n,) initial headings (rad) under a model with a heading

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    @property
    def d(self) -> int:
        return int(self.positions0.shape[1])

    def index_of(self, agent_id: int) -> int:
        """Row of ``agent_id`` in every ``(n, ...)`` array."""
        hits = np.flatnonzero(self.ids == agent_id)
        if hits.size == 0:
            raise KeyError(agent_id)
        return int(hits[0])

    def neighbour_ids(self, agent_id: int) -> tuple[int, ...]:
        """The neighbours of ``agent_id``, ascending (its slot order)."""
        i = self.index_of(agent_id)
        return tuple(int(self.ids[j]) for j in self.slot_index[i][self.slot_valid[i]])

    def neighbourhood(self, agent_id: int) -> Neighbourhood:
        """The local constraint data of one agent, unpadded (binds the law: see :attr:`law`)."""
        i = self.index_of(agent_id)
        valid = self.slot_valid[i]
        return Neighbourhood(
            agent_id=agent_id,
            ids=self.neighbour_ids(agent_id),
            distance_sq=self.slot_distance_sq[i][valid].copy(),
            desired=self.slot_desired[i][valid].copy(),
            oriented=self.slot_oriented[i][valid].copy(),
            law=self.law.agent(i),
        )

    @cached_property
    def realised(self) -> RealisedTarget:
        """The realised target of the spec (:func:`realise_target`; a large target imports scipy):
        computed on first use, once per model, the same numbers in every process."""
        return realise_target(self)

    @cached_property
    def law(self) -> BoundLaw:
        """The spec's control law bound to this formation (:func:`formation.law.bind_law`)."""
        from formation.law import bind_law

        return bind_law(self)

    @cached_property
    def robot(self) -> BoundDynamics:
        """The spec's robot model bound to this formation (:func:`formation.dynamics.bind_dynamics`)."""
        from formation.dynamics import bind_dynamics

        return bind_dynamics(self)

    @property
    def degrees(self) -> IntArray:
        """Number of neighbours of each agent, shape (n,)."""
        out: IntArray = self.slot_valid.sum(axis=1).astype(np.int64)
        return out


def resolve_headings(spec: FormationSpec) -> FloatArray | None:
    """Initial headings (n,) rad in ascending id order under a model with a heading, else None.

    ``heading_deg`` where given. Otherwise: for an agent without a compass under the spec's law,
    whose frame is its heading, the angle of its frame (``frame_deg``, or the random frame it
    would get under the single integrator: the same draw); for an agent with a compass, 0 (along
    the world x axis).
    """
    if not spec.robot.heading:
        return None
    compass = spec.compass_agent_ids
    out = np.empty(len(spec.agents))
    for row, agent_id in enumerate(spec.ids):
        a = spec.agent(agent_id)
        if a.heading_deg is not None:
            deg = a.heading_deg
        elif agent_id in compass:
            deg = 0.0
        elif a.frame_deg is not None:
            deg = a.frame_deg
        else:
            deg = random_angle_deg(agent_rng(spec.run.seed, agent_id, STREAM_FRAME))
        out[row] = math.radians(deg)
    return out


def resolve_frames(spec: FormationSpec, headings: FloatArray | None = None) -> FloatArray:
    """Local frames ``R_i`` (n, d, d) in ascending id order (at tick 0).

    Given frames are used as they are; a missing frame is the identity for an agent that needs a
    compass under the spec's law (the orientation agents for the paper's law: Assumption 1) and a
    uniformly random rotation drawn from ``agent_rng(seed, id, STREAM_FRAME)`` for every other agent.
    Under a model with a heading (``headings`` (n,) rad, :func:`resolve_headings`) the frame of an
    agent without a compass is its body frame (:func:`formation.frames.heading_frame`).
    """
    d = spec.dimension
    oriented = spec.compass_agent_ids
    out = np.empty((len(spec.agents), d, d))
    for row, agent_id in enumerate(spec.ids):
        a = spec.agent(agent_id)
        if headings is not None and agent_id not in oriented:
            out[row] = heading_frame(float(headings[row]))
        elif d == 2 and a.frame_deg is not None:
            out[row] = rotation_2d(a.frame_deg)
        elif d == 3 and a.frame_rpy_deg is not None:
            out[row] = rotation_rpy(*a.frame_rpy_deg)
        elif agent_id in oriented:
            out[row] = np.eye(d)
        else:
            out[row] = random_rotation(d, agent_rng(spec.run.seed, agent_id, STREAM_FRAME))
    return out


def compile_model(spec: FormationSpec) -> FormationModel:
    """Build the arrays of ``spec`` (no validation beyond what :mod:`formation.spec` did)."""
    ids = np.array(spec.ids, dtype=np.int64)
    n, d = len(ids), spec.dimension
    index = {int(agent_id): k for k, agent_id in enumerate(ids)}
    positions0 = np.array([spec.agent(int(i)).position for i in ids], dtype=np.float64).reshape(n, d)
    edges = np.array([[index[e.agents[0]], index[e.agents[1]]] for e in spec.edges], dtype=np.int64)
    distances = np.array([e.distance for e in spec.edges], dtype=np.float64)
    orient_edges = np.array([[index[o.agents[0]], index[o.agents[1]]] for o in spec.orientation],
                            dtype=np.int64).reshape(-1, 2)
    orient_vectors = np.array([o.vector for o in spec.orientation], dtype=np.float64).reshape(-1, d)

    # neighbour tables
    neighbours: list[dict[int, tuple[float, FloatArray | None]]] = [{} for _ in range(n)]
    for (a, b), dist in zip(edges, distances, strict=True):
        neighbours[a][int(b)] = (float(dist) ** 2, None)
        neighbours[b][int(a)] = (float(dist) ** 2, None)
    for (a, b), vec in zip(orient_edges, orient_vectors, strict=True):
        neighbours[a][int(b)] = (neighbours[a][int(b)][0], vec)
        neighbours[b][int(a)] = (neighbours[b][int(a)][0], -vec)
    K = max(len(nb) for nb in neighbours)
    slot_index = np.repeat(np.arange(n, dtype=np.int64)[:, None], K, axis=1)
    slot_valid = np.zeros((n, K), dtype=bool)
    slot_d2 = np.zeros((n, K))
    slot_desired = np.zeros((n, K, d))
    slot_oriented = np.zeros((n, K), dtype=bool)
    for i, nb in enumerate(neighbours):
        for s, j in enumerate(sorted(nb)):  # index order == id order
            d2, maybe_vec = nb[j]
            slot_index[i, s] = j
            slot_valid[i, s] = True
            slot_d2[i, s] = d2
            if maybe_vec is not None:
                slot_desired[i, s] = maybe_vec
                slot_oriented[i, s] = True
    headings = resolve_headings(spec)
    return FormationModel(
        spec=spec, ids=ids, positions0=positions0, edges=edges, distances=distances,
        orient_edges=orient_edges, orient_vectors=orient_vectors, frames=resolve_frames(spec, headings),
        slot_index=slot_index, slot_valid=slot_valid, slot_distance_sq=slot_d2,
        slot_desired=slot_desired, slot_oriented=slot_oriented, headings=headings,
    )


def _orientation_checks(model: FormationModel) -> tuple[int, int, bool]:
    spec, d = model.spec, model.d
    mo = model.orient_edges.shape[0]
    agents = len(spec.orientation_agent_ids)
    vec_rank = int(np.linalg.matrix_rank(model.orient_vectors, tol=1e-9)) if mo else 0
    shares = False
    if mo >= 2:
        counts = np.bincount(model.orient_edges.reshape(-1), minlength=model.n)
        shares = bool(counts.max() >= 2)
    if mo == 0:
        return agents, vec_rank, shares  # shape-only control: orientation is not controlled
    if d == 3 and mo < 2:
        pair = list(spec.orientation[0].agents)
        raise IllPosedError(
            "orientation",
            f"1 orientation edge {pair} ({agents} orientation agents) cannot fix a 3-D orientation; "
            "need at least 2 edges with non-parallel vectors (3 orientation agents)",
        )
    if d == 3 and vec_rank < 2:
        pairs = [list(o.agents) for o in spec.orientation]
        raise IllPosedError(
            "orientation",
            f"the orientation vectors of edges {pairs} are parallel (collinear); "
            "3-D needs two non-parallel orientation vectors",
        )
    return agents, vec_rank, shares


@dataclass(frozen=True)
class RealisedTarget:
    """The realised target of a formation and the checks made on the way (see :func:`realise_target`)."""

    generic_rank: int
    required_rank: int
    target: FloatArray  # (n, d), centroid = initial centroid
    residual: float
    target_rank: int
    orientation_agents: int
    orientation_rank: int
    orientation_shares_agent: bool
    minimal_orientation: bool
    reflected: FloatArray | None
    distance_to_target: float
    distance_to_reflected: float | None
    warnings: tuple[str, ...]
    #: The smallest non-zero and the largest singular value of ``R(target)`` (m).
    singular_min: float = float("nan")
    singular_max: float = float("nan")
    #: The realisation stalled along the slowest mode of a soft formation, ``residual`` above
    #: :data:`REALISATION_TOL` (the target is the best configuration found).
    stalled: bool = False

    @property
    def soft(self) -> bool:
        """Whether the formation is soft (:data:`SOFT_RATIO`)."""
        return bool(self.singular_min < SOFT_RATIO * self.singular_max)


def realise_target(model: FormationModel, seed: int = 0) -> RealisedTarget:
    """Check that the formation is well posed and realise its target (what ``formation check``
    prints); a deterministic function of the spec (``seed`` drives the generic-rank test and the
    realisation's restarts). Raises :class:`IllPosedError`.

    Every process that binds a law needing the target computes this (``model.realised``), so it
    depends on nothing but the spec.
    """
    n, d = model.n, model.d
    rng = np.random.default_rng(seed)
    required = rigid_rank(n, d)
    g_rank = generic_rank(model.edges, n, d, rng)
    if g_rank < required:
        missing = required - g_rank
        raise IllPosedError(
            "edges",
            f"the graph is not rigid in {d}-D: rank of the rigidity matrix is {g_rank}, "
            f"needs {required} = {d}*{n} - {d * (d + 1) // 2}; {missing} independent distance "
            f"constraint{'s' if missing > 1 else ''} missing",
        )
    agents_o, vec_rank, shares = _orientation_checks(model)
    empty_e = np.zeros((0, 2), dtype=np.int64)
    empty_v = np.zeros((0, d))
    scale = max(float(model.distances.max()), 1.0)
    rows = max(model.edges.shape[0], n * d)

    trivial = n * d - required
    few = trivial + 4

    def soft_at(positions: FloatArray) -> tuple[bool, SingularExtremes]:
        """Whether ``R(positions)`` has full rank (to rounding) and is soft (:data:`SOFT_RATIO`),
        and its extreme singular values."""
        ext = singular_extremes(positions, model.edges, few)
        full = ext.rank(float(np.max(np.abs(positions))), 0.0, rows) >= required
        nonzero = ext.smallest[max(trivial - (n * d - ext.count), 0):]
        return bool(full and nonzero.size and nonzero[0] < SOFT_RATIO * ext.largest), ext

    singular: SingularExtremes | None = None
    stalled = False
    shape_only = realise(model.positions0, model.edges, model.distances, empty_e, empty_v, rng)
    if shape_only.residual > REALISATION_TOL * scale:
        soft, singular = soft_at(shape_only.positions)
        stalled = soft and shape_only.residual <= STALL_FRACTION * scale
        if not stalled:
            raise IllPosedError(
                "edges",
                f"the distances cannot be realised in {d}-D: best configuration found misses a "
                f"constraint by {shape_only.residual:.3g} m after {shape_only.attempts} attempts",
            )
    if model.orient_edges.shape[0]:
        if stalled or n * d > DENSE_MAX_UNKNOWNS:
            # turn the realised shape onto the vectors first: a descent would otherwise rotate hundreds
            # of agents step by step (a stalled one would stall again: it descends once)
            start = align_orientation(shape_only.positions, model.orient_edges, model.orient_vectors)
            full = realise(start, model.edges, model.distances, model.orient_edges, model.orient_vectors, rng,
                           attempts=1 if stalled else 40)
        else:
            full = realise(shape_only.positions, model.edges, model.distances, model.orient_edges,
                           model.orient_vectors, rng)
        if full.residual > max(REALISATION_TOL * scale, 2.0 * shape_only.residual):
            raise IllPosedError(
                "orientation",
                f"the orientation vectors are inconsistent with the distances: no {d}-D "
                f"configuration meets both (best misses by {full.residual:.3g} m)",
            )
        target, residual = full.positions, full.residual
    else:
        target, residual = shape_only.positions, shape_only.residual
    if singular is None or not stalled:
        singular = singular_extremes(target, model.edges, few)
    # a stalled soft realisation is not near a degenerate configuration: rounding is the tolerance
    tol = 0.0 if stalled else degeneracy_tolerance(residual, scale)
    t_rank = singular.rank(float(np.max(np.abs(target))) if target.size else 1.0, tol, rows)
    nonzero = singular.smallest[max(trivial - (n * d - singular.count), 0):]
    s_min = float(nonzero[0]) if nonzero.size else 0.0
    s_max = singular.largest
    if t_rank < required:
        raise IllPosedError(
            "edges",
            f"the target formation is not infinitesimally rigid (Theorem 1): rank R = {t_rank}, "
            f"needs {required}; the realisation is degenerate (e.g. collinear)",
        )

    p0 = model.positions0
    minimal = bool(model.orient_edges.shape[0]) and vec_rank == d - 1
    reflected = None
    dist_reflected = None
    dist_target = float(np.linalg.norm(p0 - target))
    warnings: list[str] = []
    if minimal:
        mirror = reflect(target, model.orient_vectors)
        dist_mirror = float(np.linalg.norm(p0 - mirror))
        if dist_mirror < dist_target:  # the mirror image is the nearer realisation: it is the target
            target, mirror, dist_target, dist_mirror = mirror, target, dist_mirror, dist_target
        reflected, dist_reflected = mirror, dist_mirror
        if dist_target > 0.7 * dist_mirror:
            warnings.append(
                f"reflection ambiguity: the initial formation is {dist_target:.3g} m from the target "
                f"and {dist_mirror:.3g} m from its mirror image; the run may converge to the mirror image"
            )
    if not shares and model.orient_edges.shape[0] >= 2:
        warnings.append("orientation edges share no agent (the paper's construction picks adjacent edges; "
                        "non-parallel vectors are what the linearisation needs)")
    if stalled:
        warnings.append(f"soft formation: the realisation stalls {residual:.3g} m from meeting every constraint, "
                        f"crawling along its slowest mode (smallest non-zero singular value of R {s_min:.3g}, "
                        f"{s_min / s_max:.2g} of the largest); the target is the best configuration found")
    return RealisedTarget(g_rank, required, target, residual, t_rank, agents_o, vec_rank, shares, minimal,
                          reflected, dist_target, dist_reflected, tuple(warnings), s_min, s_max, stalled)
