"""The layout of a formation: a spec turned into the arrays every backend computes with.

Agents are indexed ``0..n-1`` in ascending id order. Neighbour tables are padded to the
largest degree ``K``; a padded slot points at the agent itself with desired distance 0 and no
orientation target, so it contributes exactly ``0.0`` to the control law (``e = 0``, ``z = 0``).
The slots of agent ``i`` list its neighbours in ascending id order, the order in which the
agent process draws its noise and loss numbers.

A layout knows no plug-in: what it needs of them comes in as data (the ids of the agents with a
compass under the law, whether the robot model has a heading). The laws and robot models bind to
a :class:`Layout`; :class:`formation.model.FormationModel` is a layout with its plug-ins bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.frames import (
    STREAM_FRAME,
    agent_rng,
    heading_frame,
    random_angle_deg,
    random_rotation,
    rotation_2d,
    rotation_rpy,
)
from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Layout:
    """Arrays of one formation. Shapes: n agents, m edges, mo orientation edges, d dims, K slots.

    ``compass`` the ids of the agents with a world-aligned frame under the spec's law.
    """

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
    compass: frozenset[int] = frozenset()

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

    @property
    def degrees(self) -> IntArray:
        """Number of neighbours of each agent, shape (n,)."""
        out: IntArray = self.slot_valid.sum(axis=1).astype(np.int64)
        return out


def resolve_headings(spec: FormationSpec, compass: frozenset[int], has_heading: bool) -> FloatArray | None:
    """Initial headings (n,) rad in ascending id order under a model with a heading, else None.

    ``heading_deg`` where given. Otherwise: for an agent without a compass (not in ``compass``),
    whose frame is its heading, the angle of its frame (``frame_deg``, or the random frame it
    would get under the single integrator: the same draw); for an agent with a compass, 0 (along
    the world x axis).
    """
    if not has_heading:
        return None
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


def resolve_frames(spec: FormationSpec, compass: frozenset[int], headings: FloatArray | None = None) -> FloatArray:
    """Local frames ``R_i`` (n, d, d) in ascending id order (at tick 0).

    Given frames are used as they are; a missing frame is the identity for an agent in ``compass``
    (that needs a compass under the spec's law (the orientation agents for the paper's law: Assumption 1)) and a
    uniformly random rotation drawn from ``agent_rng(seed, id, STREAM_FRAME)`` for every other agent.
    Under a model with a heading (``headings`` (n,) rad, :func:`resolve_headings`) the frame of an
    agent without a compass is its body frame (:func:`formation.frames.heading_frame`).
    """
    d = spec.dimension
    oriented = compass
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


def lay_out(spec: FormationSpec, compass: frozenset[int], has_heading: bool) -> Layout:
    """The arrays of ``spec``: ``compass`` the agents with a compass under its law, ``has_heading``
    whether its robot model has a heading (both from :func:`formation.plugins.plugins_of`)."""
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
    headings = resolve_headings(spec, compass, has_heading)
    return Layout(
        spec=spec, ids=ids, positions0=positions0, edges=edges, distances=distances,
        orient_edges=orient_edges, orient_vectors=orient_vectors, frames=resolve_frames(spec, compass, headings),
        slot_index=slot_index, slot_valid=slot_valid, slot_distance_sq=slot_d2,
        slot_desired=slot_desired, slot_oriented=slot_oriented, headings=headings,
        compass=compass,
    )
