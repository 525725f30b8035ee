"""Well-posedness analysis of a formation (what ``formation check`` reports).

:func:`analyse` raises :class:`~formation.errors.IllPosedError` for a formation the controller
cannot stabilise (not rigid, unrealisable, degenerate target, insufficient orientation edges)
and otherwise returns an :class:`Analysis` with the realised target
(:func:`formation.model.realise_target`) and the predicted rates.

:func:`load_checked_spec` is the one validation of a spec file, shared by every command that takes
a SPEC: it reads and parses the file (:func:`formation.spec.load_spec`: structure, types, ranges)
and checks that the formation is well posed (:func:`analyse`: rigidity, a
realisation of the distances and orientation vectors, infinitesimal rigidity of the target, enough
non-parallel orientation vectors in 3-D): exactly what ``formation check`` does. Every command
that takes a SPEC (``check``, ``simulate``, ``run``, ``coordinator``, ``agent``, ``recorder``,
``sweep``, ``compose``, ``secrets``, ``check-law`` with a spec, and any new one) calls it before
it opens a connection, starts a process or writes a file, so a bad spec is the same single line
and exit code 2 everywhere (``tests/test_bad_input.py`` runs every subcommand with a SPEC
argument, found in the parser, on a corpus of malformed specs).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.errors import SpecError
from formation.frames import rotation_angle_deg
from formation.model import SOFT_RATIO, FormationModel, compile_model, realise_target
from formation.plugins import law_of, load_spec, robot_of
from formation.spec import FormationSpec
from formation.theory import Rates

FloatArray = NDArray[np.float64]

#: ``formation check`` lists the target positions of at most this many agents.
REPORT_MAX_AGENTS = 20


@dataclass(frozen=True)
class Analysis:
    """Everything ``formation check`` reports. Lengths in metres, rates in 1/s."""

    model: FormationModel
    generic_rank: int
    required_rank: int
    target: FloatArray  # (n, d), centroid = initial centroid
    target_residual: float
    target_rank: int
    orientation_agents: int
    orientation_rank: int  # dimension spanned by the orientation vectors
    orientation_shares_agent: bool
    minimal_orientation: bool  # vectors span d-1 dims: a mirror image meets every constraint
    reflected: FloatArray | None  # (n, d) the mirror-image target, if minimal
    distance_to_target: float  # |p(0) - target|
    distance_to_reflected: float | None
    rates: Rates
    rate_formula: str = "2 k_s R^T R + k_o L_o x I"  # what F is under the spec's law
    warnings: tuple[str, ...] = field(default=())
    singular_min: float = float("nan")  # smallest non-zero singular value of R(target), m
    singular_max: float = float("nan")  # largest, m
    stalled: bool = False  # realised to target_residual only: a soft formation's descent stalled

    @property
    def soft(self) -> bool:
        """Whether the formation is soft (:data:`formation.model.SOFT_RATIO`)."""
        return bool(self.singular_min < SOFT_RATIO * self.singular_max)

    @property
    def oriented(self) -> bool:
        return bool(self.model.orient_edges.shape[0] > 0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (used by ``formation check --json`` and ``summary.json``)."""
        r = self.rates
        return {
            "spec": self.model.spec.name,
            "law": self.model.spec.control.law,
            "dynamics": self.model.spec.dynamics.model,
            "agents": self.model.n,
            "dimension": self.model.d,
            "edges": int(self.model.edges.shape[0]),
            "orientation_edges": int(self.model.orient_edges.shape[0]),
            "generic_rank": self.generic_rank,
            "required_rank": self.required_rank,
            "generically_rigid": self.generic_rank == self.required_rank,
            "target_positions": self.target.tolist(),
            "target_residual": self.target_residual,
            "target_rank": self.target_rank,
            "infinitesimally_rigid": self.target_rank == self.required_rank,
            "orientation_agents": self.orientation_agents,
            "orientation_rank": self.orientation_rank,
            "minimal_orientation": self.minimal_orientation,
            "reflected_positions": None if self.reflected is None else self.reflected.tolist(),
            "distance_to_target": self.distance_to_target,
            "distance_to_reflected": self.distance_to_reflected,
            "predicted_rate": r.continuous,
            "predicted_rate_discrete": r.discrete,
            "paper_rate": r.paper,
            "dt_max": r.dt_max,
            "null_dimension": r.null_dimension,
            "smallest_singular_value": self.singular_min,
            "largest_singular_value": self.singular_max,
            "soft": self.soft,
            "realisation_stalled": self.stalled,
            "warnings": list(self.warnings),
        }


def predicted_rates(model: FormationModel, target: FloatArray) -> tuple[Rates, str]:
    """The rates of the spec's law linearised at ``target``, through the spec's robot model
    (:meth:`formation.dynamics.Dynamics.rates`), and the formula of its ``F`` (NaN rates when the
    law gives no linearisation)."""
    spec = model.spec
    lin = law_of(spec).linearisation(model, target)
    if lin is None:
        nan = float("nan")
        return Rates(np.zeros(0), 0, 0, nan, nan, nan, nan, None), ""
    r = robot_of(spec).rates(lin.F, lin.trivial, spec.run.dt, lin.paper)
    return r, lin.formula


def analyse(spec: FormationSpec, seed: int = 0) -> Analysis:
    """Check that ``spec`` is well posed and compute its target and rates.

    ``seed`` only drives the random configurations of the generic-rank test and of the
    realisation restarts, so the report is deterministic.
    """
    model = compile_model(spec)
    t = model.realised if seed == 0 else realise_target(model, seed)
    warnings = list(t.warnings)
    r, formula = predicted_rates(model, t.target)
    if spec.run.dt >= r.dt_max:
        warnings.append(f"dt = {spec.run.dt} s >= dt_max = {r.dt_max:.4g} s: the sampled loop is unstable")
    law = law_of(spec)
    robot = model.robot
    if robot.turns and not law.frame_invariant:
        turning = ", ".join(str(int(model.ids[r])) for r in robot.turning_rows)
        warnings.append(f"law {spec.control.law!r} does not claim frame invariance (Lemma 2), but under "
                        f"{spec.dynamics.model!r} the frames of agents {turning} (no compass) turn with their headings")
    role = "orientation" if law.compass == "orientation-agents" else "compass"
    compass = law.compass_agents(spec)
    for k, agent_id in enumerate(model.ids):
        if int(agent_id) in compass and rotation_angle_deg(model.frames[k]) > 0:
            warnings.append(f"{role} agent {agent_id} is misaligned by "
                            f"{rotation_angle_deg(model.frames[k]):.3g} deg (allow_misaligned)")
    return Analysis(
        model=model, generic_rank=t.generic_rank, required_rank=t.required_rank, target=t.target,
        target_residual=t.residual, target_rank=t.target_rank, orientation_agents=t.orientation_agents,
        orientation_rank=t.orientation_rank, orientation_shares_agent=t.orientation_shares_agent,
        minimal_orientation=t.minimal_orientation, reflected=t.reflected, distance_to_target=t.distance_to_target,
        distance_to_reflected=t.distance_to_reflected, rates=r, rate_formula=formula, warnings=tuple(warnings),
        singular_min=t.singular_min, singular_max=t.singular_max, stalled=t.stalled,
    )


def load_checked_spec(path: str | Path) -> tuple[FormationSpec, Analysis]:
    """The spec in ``path`` and its analysis; :class:`~formation.errors.SpecError` (or its
    subclass ``IllPosedError``) attributed to the file when it is malformed or ill posed."""
    spec = load_spec(path)
    try:
        return spec, analyse(spec)
    except SpecError as err:
        raise err.with_source(str(path)) from None


def format_report(a: Analysis) -> str:
    """The human-readable report of ``formation check``."""
    m, spec = a.model, a.model.spec
    n, d = m.n, m.d
    r = a.rates
    lines = [
        f"spec            {spec.name}  ({spec.source or '-'})",
        f"formation       {n} agents, {d}-D, {m.edges.shape[0]} distance edges, "
        f"{m.orient_edges.shape[0]} orientation edges",
        f"rigidity        generic rank {a.generic_rank} / {a.required_rank} (= {d}n - {d * (d + 1) // 2}): "
        f"{'rigid' if a.generic_rank == a.required_rank else 'NOT rigid'}",
        f"target          realised, residual {a.target_residual:.2e} m; rank R(target) = {a.target_rank}: "
        f"{'infinitesimally rigid' if a.target_rank == a.required_rank else 'NOT infinitesimally rigid'}",
    ]
    for k, agent_id in enumerate(m.ids[:REPORT_MAX_AGENTS]):
        lines.append(f"  agent {agent_id:<4d}    target {np.array2string(a.target[k], precision=6, separator=', ')}")
    if n > REPORT_MAX_AGENTS:
        lines.append(f"  ... {n - REPORT_MAX_AGENTS} more (formation check --json lists all)")
    if a.oriented:
        lines.append(
            f"orientation     {a.orientation_agents} orientation agents, vectors span {a.orientation_rank}-D"
            f"{', share an agent' if a.orientation_shares_agent else ''}; |p^_j - p^_i| = d_ij on every edge"
        )
        if a.minimal_orientation and a.distance_to_reflected is not None:
            lines.append(
                f"reflection      minimal set: mirror image also meets every constraint; initial formation is "
                f"{a.distance_to_target:.4g} m from the target, {a.distance_to_reflected:.4g} m from the mirror"
            )
        else:
            lines.append("reflection      none (orientation vectors span the space)")
    else:
        lines.append("orientation     not controlled (shape only): the final orientation is arbitrary")
    lines.insert(1, f"law             {spec.control.law}" + "".join(
        f", {k} = {v:g}" for k, v in law_of(spec).values.items()))
    lines.insert(2, f"dynamics        {robot_of(spec).describe()}")
    if a.rate_formula:
        lines.append(
            f"rate            predicted local rate {r.continuous:.6g} 1/s = "
            f"{robot_of(spec).rate_expression(a.rate_formula)}; sampled at dt = {spec.run.dt}: {r.discrete:.6g} 1/s"
        )
    else:
        lines.append(f"rate            law {spec.control.law!r} gives no linearisation: no predicted rate")
    if r.paper is not None:
        lines.append(f"                paper's Theorem 3 expression lambda_min+(R^T R + L_o x I) = {r.paper:.6g} 1/s "
                     "(drops the factor 2 of de/dp = 2R)")
    if a.soft:
        lines.append(f"soft            slowest mode: smallest non-zero singular value of R(target) "
                     f"{a.singular_min:.3g} "
                     f"({a.singular_min / a.singular_max:.2g} of the largest); the shape block of F decays at "
                     f"2 k_s s_min^2 = {2.0 * spec.control.shape_gain * a.singular_min ** 2:.3g} 1/s"
                     + (" (the realisation stalled along it: see the warning)" if a.stalled else ""))
    if a.rate_formula:
        bound = "min(2/k_v, 2/lambda_max)" if robot_of(spec).sampled_plant(spec.run.dt) is not None else "2/lambda_max"
        lines.append(f"sampling        stable for dt < {bound} = {r.dt_max:.4g} s")
    lines.extend(f"warning         {w}" for w in a.warnings)
    lines.append("result          well posed")
    return "\n".join(lines)
