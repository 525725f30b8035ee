"""The compiled formation: a :class:`~formation.layout.Layout` with its plug-ins bound (the law,
the robot model) and its realised target (:func:`realise_target`: the well-posedness checks of
``formation check`` and a configuration meeting every distance and orientation constraint,
``FormationModel.realised``). :func:`compile_model` is the one place where a spec's plug-ins are
resolved (:func:`formation.plugins.plugins_of`) and bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from formation.dynamics import BoundDynamics, bind_dynamics
from formation.errors import IllPosedError
from formation.law import AgentLaw, BoundLaw, bind_law
from formation.layout import BoolArray, FloatArray, IntArray, Layout, lay_out
from formation.plugins import plugins_of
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

__all__ = ["BoolArray", "FloatArray", "FormationModel", "IntArray", "Neighbourhood", "RealisedTarget",
           "compile_model", "realise_target"]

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
    """What agent ``agent_id`` is told about its own constraints (local data only): ``ids`` its
    neighbours, ascending (its slot order), and ``law`` the spec's control law with this agent's
    constant data (desired distances, desired vectors of its orientation edges) and exchange layout.
    """

    agent_id: int
    ids: tuple[int, ...]
    law: AgentLaw


@dataclass(frozen=True)
class FormationModel(Layout):
    """A layout with the spec's plug-ins bound: built by :func:`compile_model`."""

    def neighbourhood(self, agent_id: int) -> Neighbourhood:
        """The local constraint data of one agent, unpadded (binds the law: see :attr:`law`)."""
        return Neighbourhood(agent_id, self.neighbour_ids(agent_id), self.law.agent(self.index_of(agent_id)))

    @cached_property
    def realised(self) -> RealisedTarget:
        """The realised target of the spec (:func:`realise_target`; a large target imports scipy):
        computed on first use, once per model, the same numbers in every process."""
        return realise_target(self)

    @cached_property
    def law(self) -> BoundLaw:
        """The spec's control law bound to this formation (:func:`formation.law.bind_law`; a law
        that needs the target gets :attr:`realised`)."""
        law = plugins_of(self.spec).law
        return bind_law(self, law, self.realised.target if law.needs_target else None)

    @cached_property
    def robot(self) -> BoundDynamics:
        """The spec's robot model bound to this formation (:func:`formation.dynamics.bind_dynamics`)."""
        return bind_dynamics(self, plugins_of(self.spec).robot)



def compile_model(spec: FormationSpec) -> FormationModel:
    """Check ``spec`` (:func:`formation.plugins.validate_spec`: a :class:`SpecError` otherwise)
    and build its arrays; the law and the robot model are bound on first use."""
    plugins = plugins_of(spec)
    layout = lay_out(spec, plugins.compass, plugins.robot.heading)
    return FormationModel(**{f: getattr(layout, f) for f in layout.__dataclass_fields__})


def _orientation_checks(model: Layout) -> tuple[int, int, bool]:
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


def realise_target(model: Layout, seed: int = 0) -> RealisedTarget:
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
