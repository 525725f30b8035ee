"""A spec's plug-ins, resolved and validated in one place: the law of ``[control]``, the robot
model of ``[dynamics]`` and the agents that need a compass under that law.

:mod:`formation.spec` is pure data and knows no plug-in; this module completes it. It parses the
two tables whose keys depend on the plug-in they name (each parameter is validated once, when the
plug-in is made from it), and makes the cross-field checks that need the plug-ins (dimensions,
headings, Assumption 1). :func:`load_spec` and :func:`parse_spec` are the two ways in;
:func:`validate_spec` checks a spec built in code (e.g. by :meth:`FormationSpec.with_overrides`),
and :func:`formation.model.compile_model` calls it, so no model is built from an unchecked spec.

The plug-ins of a spec (:func:`plugins_of`) are cached per spec: specs are frozen and hashable,
and plug-ins are immutable. Registering a plug-in (:func:`register_law`,
:func:`register_dynamics`) clears the caches.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

from formation import validation
from formation.dynamics import DYNAMICS, Dynamics
from formation.errors import SpecError
from formation.law import COMMON_GAINS, LAWS, Law
from formation.registry import Parameter
from formation.spec import (
    DEFAULT_DYNAMICS,
    DEFAULT_LAW,
    ControlSpec,
    DynamicsSpec,
    FormationSpec,
    parse_document,
    read_document,
)

#: Plug-ins made while parsing, keyed by the section they were made from (each parameter is
#: validated once: here, when the plug-in is made). At most :data:`MAX_MADE` of each are kept (a
#: sweep over many gains makes many sections; past the bound the cache starts again).
_LAWS: dict[ControlSpec, Law] = {}
_ROBOTS: dict[DynamicsSpec, Dynamics] = {}
MAX_MADE = 4096


@dataclass(frozen=True)
class Plugins:
    """The plug-ins of one spec: its ``law``, its ``robot`` model, and ``compass``, the ids of the
    agents that need a world-aligned frame under the law (Assumption 1 for the paper's law)."""

    law: Law
    robot: Dynamics
    compass: frozenset[int]


def law_values(control: ControlSpec, parameters: tuple[Parameter, ...]) -> dict[str, Any]:
    """The raw values of ``parameters`` in ``control`` (common gains from its fields)."""
    extra = dict(control.parameters)
    return {p.name: getattr(control, p.name) if p.name in COMMON_GAINS else extra.get(p.name, p.default)
            for p in parameters}


def make_law(control: ControlSpec) -> Law:
    """The law of a ``[control]`` section (made, and its parameters validated, once per section)."""
    law = _LAWS.get(control)
    if law is None:
        if len(_LAWS) >= MAX_MADE:
            _LAWS.clear()
        cls = LAWS.resolve(control.law, "control.law")[1]
        law = _LAWS[control] = cls(law_values(control, cls.parameters), path="control", name=control.law)
    return law


def make_dynamics(dynamics: DynamicsSpec) -> Dynamics:
    """The robot model of a ``[dynamics]`` section (made once per section)."""
    robot = _ROBOTS.get(dynamics)
    if robot is None:
        if len(_ROBOTS) >= MAX_MADE:
            _ROBOTS.clear()
        cls = DYNAMICS.resolve(dynamics.model, "dynamics.model")[1]
        robot = _ROBOTS[dynamics] = cls(dict(dynamics.parameters), path="dynamics", name=dynamics.model)
    return robot


@lru_cache(maxsize=256)
def plugins_of(spec: FormationSpec) -> Plugins:
    """The plug-ins of ``spec``, once it passed :func:`validate_spec` (a :class:`SpecError` otherwise)."""
    validate_spec(spec)
    law = make_law(spec.control)
    return Plugins(law, make_dynamics(spec.dynamics), law.compass_agents(spec))


def law_of(spec: FormationSpec) -> Law:
    """The control law of ``[control]`` with its parameters."""
    return plugins_of(spec).law


def robot_of(spec: FormationSpec) -> Dynamics:
    """The robot model of ``[dynamics]`` with its parameters."""
    return plugins_of(spec).robot


def compass_of(spec: FormationSpec) -> frozenset[int]:
    """Ids of the agents that need a world-aligned frame under the spec's law."""
    return plugins_of(spec).compass


def register_law(id: str, entry_point: str | type[Law], *, override: bool = False) -> None:
    """Register a law under ``id`` in this process (``"module:Class"`` or the class).

    Registration is per process: a distributed run starts new processes, so a law used there is
    named in the spec by its dotted path or file, or installed as an entry point.
    """
    LAWS.register(id, entry_point, override=override)
    _clear()


def register_dynamics(id: str, entry_point: str | type[Dynamics], *, override: bool = False) -> None:
    """Register a robot model under ``id`` in this process (``"module:Class"`` or the class); a
    distributed run names it by dotted path or file instead (see :func:`register_law`)."""
    DYNAMICS.register(id, entry_point, override=override)
    _clear()


def _clear() -> None:
    _LAWS.clear()
    _ROBOTS.clear()
    plugins_of.cache_clear()


# --------------------------------------------------------------------------- the two tables


def _parse_control(t: Mapping[str, Any], relative_to: Path | None) -> ControlSpec:
    """``[control]``: ``law`` (default ``sun2017``), the law's parameters, ``max_speed``.

    A law given as a ``.py`` path is taken relative to ``relative_to`` (the spec's directory).
    """
    name, cls = LAWS.resolve(t.get("law", DEFAULT_LAW), "control.law", relative_to)
    validation.check_keys(t, ("law", "max_speed", *(p.name for p in cls.parameters)), "control")
    law = cls({k: v for k, v in t.items() if k not in ("law", "max_speed")}, path="control", name=name)
    c = ControlSpec()
    max_speed = t.get("max_speed")
    control = ControlSpec(
        shape_gain=float(law.values.get("shape_gain", c.shape_gain)),
        orientation_gain=float(law.values.get("orientation_gain", c.orientation_gain)),
        max_speed=None if max_speed is None else validation.positive(max_speed, "control.max_speed"),
        law=name,
        parameters=tuple((k, v) for k, v in law.values.items() if k not in COMMON_GAINS),
    )
    if len(_LAWS) >= MAX_MADE:
        _LAWS.clear()
    _LAWS[control] = law
    return control


def _parse_dynamics(t: Mapping[str, Any], relative_to: Path | None) -> DynamicsSpec:
    """``[dynamics]``: ``model`` (default ``single-integrator``) and the model's parameters."""
    name, cls = DYNAMICS.resolve(t.get("model", DEFAULT_DYNAMICS), "dynamics.model", relative_to)
    given = {k: v for k, v in t.items() if k != "model"}
    known = [p.name for p in cls.parameters]
    for key in given:
        owners = [] if key in known else [other for other in DYNAMICS.ids() if other != name and key in
                                          {p.name for p in DYNAMICS.resolve(other, "dynamics.model")[1].parameters}]
        if owners:
            raise validation.fail(f"dynamics.{key}", f"not a parameter of model {name!r} (it is one of {owners[0]!r}: "
                                           f"set model = {owners[0]!r})")
    robot = cls(given, path="dynamics", name=name)
    dynamics = DynamicsSpec(name, tuple(robot.values.items()))
    if len(_ROBOTS) >= MAX_MADE:
        _ROBOTS.clear()
    _ROBOTS[dynamics] = robot
    return dynamics


def _check(spec: FormationSpec) -> FormationSpec:
    """Cross-field checks that need the whole spec: the law and the robot model exist in the
    spec's dimension, initial headings are given only to a model with a heading (and not beside
    the frame of an agent whose frame is its heading), and the agents that need a compass under
    the law are aligned (Assumption 1 for the paper's law)."""
    cls = LAWS.resolve(spec.control.law, "control.law")[1]
    if spec.dimension not in cls.dimensions:
        dims = " and ".join(f"{d}-D" for d in cls.dimensions)
        raise validation.fail("control.law", f"law {spec.control.law!r} exists in {dims} only, got dimension = "
                                             f"{spec.dimension}")
    robot = DYNAMICS.resolve(spec.dynamics.model, "dynamics.model")[1]
    if spec.dimension not in robot.dimensions:
        dims = " and ".join(f"{d}-D" for d in robot.dimensions)
        raise validation.fail("dynamics.model", f"model {spec.dynamics.model!r} exists in {dims} only, got "
                                                f"dimension = {spec.dimension}")
    law = make_law(spec.control)
    compass = law.compass_agents(spec)
    for k, a in enumerate(spec.agents):
        if a.heading_deg is None:
            continue
        if not robot.heading:
            raise validation.fail(f"agents[{k}].heading_deg", f"dynamics.model {spec.dynamics.model!r} has no heading "
                                                    "(heading_deg is the initial heading of a unicycle)")
        if a.frame_deg is not None and a.id not in compass:
            raise validation.fail(f"agents[{k}].frame_deg",
                        f"agent {a.id} has no compass, so its frame is its heading under dynamics.model "
                        f"{spec.dynamics.model!r}: give heading_deg only (got frame_deg = {a.frame_deg}, "
                        f"heading_deg = {a.heading_deg})")
    if law.compass == "orientation-agents":
        who, why = "orientation agent {id}", " (Assumption 1)"
    else:
        who, why = "agent {id}", f" (law {spec.control.law!r} needs a compass on every agent)"
    for k, a in enumerate(spec.agents):
        if a.id not in compass or a.allow_misaligned:
            continue
        if a.frame_deg is not None and a.frame_deg % 360.0 != 0.0:
            raise validation.fail(
                f"agents[{k}].frame_deg",
                f"{who.format(id=a.id)} must be aligned with the world frame{why}, "
                f"got {a.frame_deg}; set allow_misaligned = true to study compass errors",
            )
        if a.frame_rpy_deg is not None and any(x % 360.0 != 0.0 for x in a.frame_rpy_deg):
            raise validation.fail(
                f"agents[{k}].frame_rpy_deg",
                f"{who.format(id=a.id)} must be aligned with the world frame{why}, "
                f"got {list(a.frame_rpy_deg)}; set allow_misaligned = true to study compass errors",
            )
    return spec


class _Sections:
    """The :class:`formation.spec.PluginSections` of the registries."""

    control = staticmethod(_parse_control)
    dynamics = staticmethod(_parse_dynamics)
    check = staticmethod(_check)


SECTIONS = _Sections()


def parse_spec(doc: Mapping[str, Any], source: str | None = None) -> FormationSpec:
    """Validate a decoded TOML document and return the frozen spec (a :class:`SpecError`, with
    ``source`` attached, on the first problem found)."""
    return parse_document(doc, source, SECTIONS)


def load_spec(path: str | Path) -> FormationSpec:
    """Read and validate the spec file at ``path``."""
    return parse_spec(read_document(path), str(path))


def validate_spec(spec: FormationSpec) -> FormationSpec:
    """``spec`` itself, once the cross-field checks passed (raises :class:`SpecError`)."""
    try:
        return _check(spec)
    except SpecError as err:
        raise err.with_source(spec.source) if spec.source else err from None


def _relative_to(spec: FormationSpec) -> Path | None:
    return Path(spec.source).parent if spec.source else None


def with_law(spec: FormationSpec, law: str, **parameters: Any) -> FormationSpec:
    """A copy of ``spec`` under the control law ``law`` with ``parameters`` (validated as
    ``[control]`` is; the speed limit is kept)."""
    table: dict[str, Any] = {"law": law, **parameters}
    if spec.control.max_speed is not None:
        table["max_speed"] = spec.control.max_speed
    try:
        control = _parse_control(table, _relative_to(spec))
    except SpecError as err:
        raise err.with_source(spec.source) if spec.source else err from None
    return validate_spec(replace(spec, control=control))


def with_dynamics(spec: FormationSpec, model: str, **parameters: Any) -> FormationSpec:
    """A copy of ``spec`` under the robot model ``model`` with ``parameters`` (validated as
    ``[dynamics]`` is). Initial headings are dropped when the new model has none."""
    try:
        dynamics = _parse_dynamics({"model": model, **parameters}, _relative_to(spec))
    except SpecError as err:
        raise err.with_source(spec.source) if spec.source else err from None
    agents = spec.agents
    if not make_dynamics(dynamics).heading:
        agents = tuple(replace(a, heading_deg=None) for a in agents)
    return validate_spec(replace(spec, dynamics=dynamics, agents=agents))
