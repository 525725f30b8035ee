"""Formation spec files: frozen, typed records (pure data) and their structural parse from TOML.

A spec is pure data: this module knows no plug-in. It reads a TOML file (the standard library's
:mod:`tomllib`; :func:`read_document`) and checks the structure, types and ranges of every
section (:func:`parse_document`); the ``[control]`` and ``[dynamics]`` tables, whose keys depend on
the law and the robot model they name, are handed to a :class:`PluginSections` (the one
implementation is :mod:`formation.plugins`, where ``load_spec`` and ``parse_spec`` live). Errors
are :class:`~formation.errors.SpecError` s naming the field, the bad value and what was expected.
Geometric well-posedness (rigidity, realisability, orientation edges) is checked by
:func:`formation.analysis.analyse`, which needs numerics.

Units: positions and distances in metres (any consistent length unit), times in seconds, angles
in degrees.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

from formation import validation
from formation.errors import SpecError

#: How a run is timed: ``lockstep`` (every agent answers every tick) or ``realtime`` (a fixed period).
Mode = Literal["lockstep", "realtime"]
#: The modes, in the order the CLI lists them.
MODES: tuple[Mode, ...] = get_args(Mode)
#: What a run does when an agent process is lost.
AgentLossPolicy = Literal["abort", "freeze"]
AGENT_LOSS_POLICIES: tuple[AgentLossPolicy, ...] = get_args(AgentLossPolicy)

#: Upper bound on the number of agents, so a typo cannot ask for a billion processes.
MAX_AGENTS = 10_000
#: Upper bound on ticks (duration / dt) of one run.
MAX_TICKS = 10_000_000
#: Upper bound on ``delay.steps``.
MAX_DELAY_STEPS = 10_000


@dataclass(frozen=True)
class AgentSpec:
    """One agent. ``position`` is the initial world position, length ``dimension``.

    ``frame_deg`` (2-D) / ``frame_rpy_deg`` (3-D) give the local frame; ``None`` means "not
    given": aligned for orientation agents, drawn at random from ``run.seed`` otherwise.
    ``heading_deg`` is the initial heading (deg, CCW from the world x axis) of a robot model with
    one (the unicycle; ``None``: see :func:`formation.model.resolve_headings`).
    """

    id: int
    position: tuple[float, ...]
    frame_deg: float | None = None
    frame_rpy_deg: tuple[float, float, float] | None = None
    allow_misaligned: bool = False
    heading_deg: float | None = None


@dataclass(frozen=True)
class EdgeSpec:
    """A distance constraint between agents ``agents[0]`` and ``agents[1]`` (``distance`` > 0)."""

    agents: tuple[int, int]
    distance: float


@dataclass(frozen=True)
class OrientationSpec:
    """An orientation constraint: desired ``p_j - p_i`` (world frame) for ``agents = (i, j)``."""

    agents: tuple[int, int]
    vector: tuple[float, ...]


#: The law of a spec that names none.
DEFAULT_LAW = "sun2017"


@dataclass(frozen=True)
class ControlSpec:
    """The control law, its parameters and an optional speed limit (m/s, world frame).

    ``law`` is the canonical name of a registered law (:data:`formation.law.LAWS`), a dotted
    path ``"module:Class"`` or an absolute ``"/path/file.py:Class"``. ``shape_gain`` and
    ``orientation_gain`` are the gains of the shipped laws (k_s, k_o; what sweeps scale);
    ``parameters`` holds the values of any other parameter of the law, as (name, value) pairs.
    ``max_speed`` is a generic actuator limit, not a law parameter.
    """

    shape_gain: float = 1.0
    orientation_gain: float = 1.0
    max_speed: float | None = None
    law: str = DEFAULT_LAW
    parameters: tuple[tuple[str, float | int | bool], ...] = ()


#: The robot model of a spec that names none (the paper's single integrator).
DEFAULT_DYNAMICS = "single-integrator"


@dataclass(frozen=True)
class DynamicsSpec:
    """The robot model (``[dynamics] model``) and its parameters as (name, value) pairs.

    ``model`` is the canonical name of a registered model (:data:`formation.dynamics.DYNAMICS`),
    a dotted path ``"module:Class"`` or an absolute ``"/path/file.py:Class"``.
    """

    model: str = DEFAULT_DYNAMICS
    parameters: tuple[tuple[str, float | int | bool], ...] = ()


@dataclass(frozen=True)
class RunSpec:
    """Control period ``dt`` (s), simulated ``duration`` (s), RNG ``seed`` and the timing mode."""

    dt: float = 0.01
    duration: float = 60.0
    seed: int = 0
    mode: Mode = "lockstep"
    on_agent_loss: AgentLossPolicy = "abort"
    tolerance: float = 1e-3

    @property
    def ticks(self) -> int:
        """Number of control periods: ``round(duration / dt)``."""
        return round(self.duration / self.dt)


@dataclass(frozen=True)
class NoiseSpec:
    """Std-dev (m) of the Gaussian noise on each relative measurement, in the measuring frame."""

    position_sigma: float = 0.0


@dataclass(frozen=True)
class DelaySpec:
    """Neighbour data is ``steps`` control periods old."""

    steps: int = 0


@dataclass(frozen=True)
class LossSpec:
    """Each neighbour reading is lost with ``probability``; the last received one is reused."""

    probability: float = 0.0


@dataclass(frozen=True)
class FormationSpec:
    """A whole formation experiment, validated. Agents are kept in file order."""

    name: str
    dimension: int
    agents: tuple[AgentSpec, ...]
    edges: tuple[EdgeSpec, ...]
    orientation: tuple[OrientationSpec, ...] = ()
    control: ControlSpec = field(default_factory=ControlSpec)
    run: RunSpec = field(default_factory=RunSpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    delay: DelaySpec = field(default_factory=DelaySpec)
    loss: LossSpec = field(default_factory=LossSpec)
    description: str = ""
    source: str | None = None
    dynamics: DynamicsSpec = field(default_factory=DynamicsSpec)

    @property
    def ids(self) -> tuple[int, ...]:
        """Agent ids, sorted ascending (the order of every array in outputs)."""
        return tuple(sorted(a.id for a in self.agents))

    @property
    def orientation_agent_ids(self) -> frozenset[int]:
        """Ids of the agents that appear in an orientation constraint."""
        return frozenset(i for o in self.orientation for i in o.agents)

    @functools.cached_property
    def _agents_by_id(self) -> dict[int, AgentSpec]:
        return {a.id: a for a in self.agents}

    def agent(self, agent_id: int) -> AgentSpec:
        """The agent with id ``agent_id``; :class:`KeyError` if there is none."""
        return self._agents_by_id[agent_id]

    def with_overrides(self, **sections: Any) -> FormationSpec:
        """A copy with whole sections replaced, e.g. ``noise=NoiseSpec(0.1)``. Pure data: the copy
        is checked when it is compiled (:func:`formation.model.compile_model`) or by
        :func:`formation.plugins.validate_spec`."""
        return replace(self, **sections)


# --------------------------------------------------------------------------- parsing helpers


_fail = validation.fail
_check_keys = validation.check_keys
_join = validation.join
_show = validation.show
_number = validation.number
_positive = validation.positive
_integer = validation.integer


def _table(doc: Mapping[str, Any], key: str, path: str = "") -> Mapping[str, Any]:
    value = doc.get(key, {})
    if not isinstance(value, Mapping):
        raise _fail(_join(path, key), f"expected a table, got {_show(value)}")
    return value


def _vector(value: Any, length: int, path: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise _fail(path, f"expected a list of {length} numbers, got {_show(value)}")
    if len(value) != length:
        raise _fail(path, f"expected {length} numbers (dimension = {length}), got {len(value)}: {_show(value)}")
    return tuple(_number(value[k], f"{path}[{k}]") for k in range(length))


def _pair(value: Any, path: str) -> tuple[int, int]:
    if not isinstance(value, list) or len(value) != 2:
        raise _fail(path, f"expected two agent ids [i, j], got {_show(value)}")
    i, j = (_integer(v, f"{path}[{k}]") for k, v in enumerate(value))
    if i == j:
        raise _fail(path, f"an edge needs two different agents, got {_show(value)}")
    return i, j


def _choice(value: Any, choices: Sequence[str], path: str) -> str:
    if value not in choices:
        raise _fail(path, f"expected one of {', '.join(repr(c) for c in choices)}, got {_show(value)}")
    return str(value)


# --------------------------------------------------------------------------- sections

_TOP = ("name", "description", "dimension", "agents", "edges", "orientation",
        "control", "dynamics", "run", "noise", "delay", "loss")
_AGENT = ("id", "position", "frame_deg", "frame_rpy_deg", "allow_misaligned", "heading_deg")


def _parse_agents(raw: Any, dimension: int) -> tuple[AgentSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise _fail("agents", f"expected a non-empty array of [[agents]] tables, got {_show(raw)}")
    if len(raw) > MAX_AGENTS:
        raise _fail("agents", f"{len(raw)} agents exceeds the limit of {MAX_AGENTS}")
    agents: list[AgentSpec] = []
    seen: set[int] = set()
    for k, a in enumerate(raw):
        path = f"agents[{k}]"
        if not isinstance(a, Mapping):
            raise _fail(path, f"expected a table, got {_show(a)}")
        _check_keys(a, _AGENT, path)
        if "id" not in a:
            raise _fail(f"{path}.id", "missing (every agent needs a positive integer id)")
        agent_id = _integer(a["id"], f"{path}.id")
        if agent_id <= 0:
            raise _fail(f"{path}.id", f"expected a positive integer, got {agent_id}")
        if agent_id in seen:
            raise _fail(f"{path}.id", f"duplicate agent id {agent_id}")
        seen.add(agent_id)
        if "position" not in a:
            raise _fail(f"{path}.position", f"missing (agent {agent_id} needs an initial position)")
        position = _vector(a["position"], dimension, f"{path}.position")
        frame_deg: float | None = None
        frame_rpy: tuple[float, float, float] | None = None
        if "frame_deg" in a:
            if dimension != 2:
                raise _fail(f"{path}.frame_deg", "only for dimension = 2; use frame_rpy_deg = [r, p, y] in 3-D")
            frame_deg = _number(a["frame_deg"], f"{path}.frame_deg")
        if "frame_rpy_deg" in a:
            if dimension != 3:
                raise _fail(f"{path}.frame_rpy_deg", "only for dimension = 3; use frame_deg in 2-D")
            r, p, y = _vector(a["frame_rpy_deg"], 3, f"{path}.frame_rpy_deg")
            frame_rpy = (r, p, y)
        allow = a.get("allow_misaligned", False)
        if not isinstance(allow, bool):
            raise _fail(f"{path}.allow_misaligned", f"expected true or false, got {_show(allow)}")
        heading: float | None = None
        if "heading_deg" in a:
            if dimension != 2:
                raise _fail(f"{path}.heading_deg", "only for dimension = 2 (a heading is planar: the unicycle "
                                                   "exists in 2-D only)")
            heading = _number(a["heading_deg"], f"{path}.heading_deg")
        agents.append(AgentSpec(agent_id, position, frame_deg, frame_rpy, allow, heading))
    return tuple(agents)


def _parse_edges(raw: Any, ids: set[int]) -> tuple[EdgeSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise _fail("edges", f"expected a non-empty array of [[edges]] tables, got {_show(raw)}")
    edges: list[EdgeSpec] = []
    seen: set[frozenset[int]] = set()
    for k, e in enumerate(raw):
        path = f"edges[{k}]"
        if not isinstance(e, Mapping):
            raise _fail(path, f"expected a table, got {_show(e)}")
        _check_keys(e, ("agents", "distance"), path)
        pair = _pair(e.get("agents"), f"{path}.agents")
        for i in pair:
            if i not in ids:
                raise _fail(f"{path}.agents", f"agent {i} is not defined (known ids: {_ids(ids)})")
        key = frozenset(pair)
        if key in seen:
            raise _fail(f"{path}.agents", f"duplicate edge {list(pair)}")
        seen.add(key)
        if "distance" not in e:
            raise _fail(f"{path}.distance", "missing")
        edges.append(EdgeSpec(pair, _positive(e["distance"], f"{path}.distance")))
    return tuple(edges)


def _ids(ids: set[int]) -> str:
    shown = sorted(ids)
    text = ", ".join(map(str, shown[:12]))
    return text + (", ..." if len(shown) > 12 else "")


def _parse_orientation(raw: Any, dimension: int, edges: tuple[EdgeSpec, ...]) -> tuple[OrientationSpec, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise _fail("orientation", f"expected an array of [[orientation]] tables, got {_show(raw)}")
    lengths = {frozenset(e.agents): e.distance for e in edges}
    out: list[OrientationSpec] = []
    seen: set[frozenset[int]] = set()
    for k, o in enumerate(raw):
        path = f"orientation[{k}]"
        if not isinstance(o, Mapping):
            raise _fail(path, f"expected a table, got {_show(o)}")
        _check_keys(o, ("agents", "vector"), path)
        pair = _pair(o.get("agents"), f"{path}.agents")
        key = frozenset(pair)
        if key not in lengths:
            raise _fail(f"{path}.agents",
                        f"{list(pair)} is not a shape edge; every orientation edge must also be in [[edges]]")
        if key in seen:
            raise _fail(f"{path}.agents", f"duplicate orientation edge {list(pair)}")
        seen.add(key)
        if "vector" not in o:
            raise _fail(f"{path}.vector", "missing (desired p_j - p_i in the world frame)")
        vector = _vector(o["vector"], dimension, f"{path}.vector")
        norm = math.sqrt(sum(x * x for x in vector))
        d = lengths[key]
        if abs(norm - d) > 1e-9 * max(1.0, d):
            raise _fail(f"{path}.vector",
                        f"|vector| = {norm:.12g} but the edge distance is {d:.12g}; they must be equal")
        out.append(OrientationSpec(pair, vector))
    return tuple(out)


def _parse_run(t: Mapping[str, Any]) -> RunSpec:
    _check_keys(t, ("dt", "duration", "seed", "mode", "on_agent_loss", "tolerance"), "run")
    r = RunSpec()
    seed = _integer(t.get("seed", r.seed), "run.seed")
    if seed < 0:
        raise _fail("run.seed", f"expected an integer >= 0, got {seed}")
    run = RunSpec(
        dt=_positive(t.get("dt", r.dt), "run.dt"),
        duration=_positive(t.get("duration", r.duration), "run.duration"),
        seed=seed,
        mode=_choice(t.get("mode", r.mode), MODES, "run.mode"),  # type: ignore[arg-type]
        on_agent_loss=_choice(t.get("on_agent_loss", r.on_agent_loss), AGENT_LOSS_POLICIES, "run.on_agent_loss"),  # type: ignore[arg-type]
        tolerance=_positive(t.get("tolerance", r.tolerance), "run.tolerance"),
    )
    if run.ticks < 1:
        raise _fail("run.duration", f"duration {run.duration} is shorter than one period dt = {run.dt}")
    if run.ticks > MAX_TICKS:
        raise _fail("run.duration", f"{run.ticks} ticks (duration / dt) exceeds the limit of {MAX_TICKS}")
    return run


def _parse_noise(t: Mapping[str, Any]) -> NoiseSpec:
    _check_keys(t, ("position_sigma",), "noise")
    sigma = _number(t.get("position_sigma", 0.0), "noise.position_sigma")
    if sigma < 0:
        raise _fail("noise.position_sigma", f"expected a number >= 0, got {sigma}")
    return NoiseSpec(sigma)


def _parse_delay(t: Mapping[str, Any]) -> DelaySpec:
    _check_keys(t, ("steps",), "delay")
    steps = _integer(t.get("steps", 0), "delay.steps")
    if not 0 <= steps <= MAX_DELAY_STEPS:
        raise _fail("delay.steps", f"expected an integer in [0, {MAX_DELAY_STEPS}], got {steps}")
    return DelaySpec(steps)


def _parse_loss(t: Mapping[str, Any]) -> LossSpec:
    _check_keys(t, ("probability",), "loss")
    p = _number(t.get("probability", 0.0), "loss.probability")
    if not 0.0 <= p <= 1.0:
        raise _fail("loss.probability", f"expected a probability in [0, 1], got {p}")
    return LossSpec(p)


class PluginSections(Protocol):
    """What :func:`parse_document` needs of the plug-ins: the ``[control]`` and ``[dynamics]``
    tables parsed against the law and the robot model they name (``relative_to``: the spec's
    directory, for a plug-in given as a ``.py`` file), and the cross-field checks of a whole spec.
    :mod:`formation.plugins` is the implementation."""

    def control(self, table: Mapping[str, Any], relative_to: Path | None) -> ControlSpec: ...

    def dynamics(self, table: Mapping[str, Any], relative_to: Path | None) -> DynamicsSpec: ...

    def check(self, spec: FormationSpec) -> FormationSpec: ...


def parse_document(doc: Mapping[str, Any], source: str | None, plugins: PluginSections) -> FormationSpec:
    """Validate a decoded TOML document and return the frozen spec.

    Raises :class:`SpecError` (with ``source`` attached) on the first problem found.
    """
    try:
        _check_keys(doc, _TOP, "")
        name = doc.get("name")
        if not isinstance(name, str) or not name.strip():
            raise _fail("name", f"expected a non-empty string, got {_show(name)}")
        description = doc.get("description", "")
        if not isinstance(description, str):
            raise _fail("description", f"expected a string, got {_show(description)}")
        if "dimension" not in doc:
            raise _fail("dimension", "missing (expected 2 or 3)")
        dimension = doc["dimension"]
        if isinstance(dimension, bool) or dimension not in (2, 3):
            raise _fail("dimension", f"expected 2 or 3, got {_show(dimension)}")
        agents = _parse_agents(doc.get("agents"), dimension)
        if len(agents) < dimension:
            raise _fail("agents",
                        f"{len(agents)} agents cannot form a rigid formation in {dimension}-D (need >= {dimension})")
        edges = _parse_edges(doc.get("edges"), {a.id for a in agents})
        orientation = _parse_orientation(doc.get("orientation"), dimension, edges)
        relative_to = Path(source).parent if source else None
        spec = FormationSpec(
            name=name,
            dimension=dimension,
            agents=agents,
            edges=edges,
            orientation=orientation,
            control=plugins.control(_table(doc, "control"), relative_to),
            dynamics=plugins.dynamics(_table(doc, "dynamics"), relative_to),
            run=_parse_run(_table(doc, "run")),
            noise=_parse_noise(_table(doc, "noise")),
            delay=_parse_delay(_table(doc, "delay")),
            loss=_parse_loss(_table(doc, "loss")),
            description=description,
            source=source,
        )
        return plugins.check(spec)
    except SpecError as err:
        raise err.with_source(source) if source else err from None


def read_document(path: str | Path) -> Mapping[str, Any]:
    """The decoded TOML document of the spec file at ``path`` (a :class:`SpecError` naming the
    file when it cannot be read or is not TOML)."""
    p = Path(path)
    source = str(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise SpecError("", "no such file", source) from None
    except IsADirectoryError:
        raise SpecError("", "is a directory, expected a .toml spec file", source) from None
    except OSError as err:
        raise SpecError("", f"cannot read: {err.strerror}", source) from None
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise SpecError("", "not UTF-8 text; expected a TOML spec file", source) from None
    except tomllib.TOMLDecodeError as err:
        raise SpecError("", f"invalid TOML: {err}", source) from None
