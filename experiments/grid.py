"""Sweep axes, the cartesian grid of sweep points, and turning a point into a run's spec.

A *point* fixes every axis: measurement noise (m), delay (ticks), loss probability, compass error
(degrees) and its pattern, a gain scale, the control period (s), the control law and the robot
model (by name). An axis not given on the command line keeps the spec's value (gain scale 1, no
compass error, the spec's law and model). A point applied to the frozen spec gives a new validated spec
(:meth:`FormationSpec.with_overrides`); the compass error rebuilds the frames of the agents that
have a compass under the point's law (:func:`formation.plugins.compass_of`: the orientation
agents for the paper's law, every agent for the displacement and bearing laws) with
:func:`dataclasses.replace`.

The fields of :class:`Point` are the axes everywhere else: the key columns of ``results.csv``,
their parsing and sorting, the resume keys and run names all follow :data:`POINT_FIELDS` and
their types (``float``, ``int`` or ``str``). A new axis, a categorical one such as a control law
by name included, is a field here (with the value rows written before it existed have, in
:data:`experiments.results.ADDED_COLUMNS`), its flag in :func:`parse_axes` (:func:`parse_choices`
for names) and what it changes in :func:`apply_point`.
"""

from __future__ import annotations

import difflib
import itertools
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace

from formation import plugins
from formation.dynamics import DYNAMICS
from formation.errors import SpecError, UsageError
from formation.law import LAWS
from formation.plugins import compass_of, validate_spec
from formation.spec import DEFAULT_DYNAMICS, MAX_DELAY_STEPS, MAX_TICKS, DelaySpec, FormationSpec, LossSpec, NoiseSpec

#: Compass-error patterns: ``alternating`` rotates the orientation agents by +d, -d, +d, ... in
#: ascending id order; ``uniform`` rotates every one by +d.
PATTERNS = ("alternating", "uniform")
#: The pattern recorded for points without compass error (both patterns are the same run).
NO_PATTERN = "none"


@dataclass(frozen=True, order=True)
class Point:
    """One point of the grid (every axis fixed). Sorting follows the field order."""

    noise: float  # position_sigma, m
    delay: int  # ticks
    loss: float  # probability
    misalign_deg: float  # compass error of the orientation agents, degrees
    misalign_pattern: str  # "alternating" | "uniform" | "none" (no compass error)
    gain: float  # factor applied to both gains
    dt: float  # control period, s
    law: str  # the control law (formation laws)
    dynamics: str = DEFAULT_DYNAMICS  # the robot model (formation dynamics)

    def values(self) -> tuple[float | str, ...]:
        """The axis values in :data:`POINT_FIELDS` order."""
        return tuple(getattr(self, name) for name in POINT_FIELDS)


#: The axes, in the order of the key columns (and of sorting).
POINT_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Point))
#: The type of each axis's values (what a ``results.csv`` cell is parsed as).
POINT_TYPES: dict[str, type] = {name: typing.get_type_hints(Point)[name] for name in POINT_FIELDS}


def point_from_cells(cells: Mapping[str, str]) -> Point:
    """The point of a ``results.csv`` row (ValueError on a malformed cell)."""
    return Point(**{name: kind(cells[name]) for name, kind in POINT_TYPES.items()})


@dataclass(frozen=True)
class Axes:
    """The values of every axis (each non-empty, no duplicates, in the order given)."""

    noise: tuple[float, ...]
    delay: tuple[int, ...]
    loss: tuple[float, ...]
    misalign_deg: tuple[float, ...]
    misalign_pattern: tuple[str, ...]
    gain: tuple[float, ...]
    dt: tuple[float, ...]
    law: tuple[str, ...]
    dynamics: tuple[str, ...] = (DEFAULT_DYNAMICS,)

    def points(self) -> list[Point]:
        """The cartesian product, canonical (no compass error -> pattern ``none``), sorted, unique."""
        out: set[Point] = set()
        for noise, delay, loss, deg, pattern, gain, dt, law, dynamics in itertools.product(
            self.noise, self.delay, self.loss, self.misalign_deg, self.misalign_pattern, self.gain, self.dt,
            self.law, self.dynamics,
        ):
            out.add(Point(noise, delay, loss, deg, pattern if deg != 0.0 else NO_PATTERN, gain, dt, law, dynamics))
        return sorted(out)


def _split(text: str, flag: str, what: str) -> list[str]:
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise UsageError(f"{flag}: expected a comma-separated list of {what}, got {text!r}")
    return items


def parse_floats(text: str, flag: str, check: Callable[[float], bool], what: str) -> tuple[float, ...]:
    """Parse ``"0,0.01,0.1"``; every value must be finite and pass ``check`` (``what`` says how)."""
    out: list[float] = []
    for item in _split(text, flag, what):
        try:
            x = float(item)
        except ValueError:
            raise UsageError(f"{flag}: expected a comma-separated list of {what}, got {item!r}") from None
        if not math.isfinite(x) or not check(x):
            raise UsageError(f"{flag}: expected {what}, got {item}")
        out.append(x + 0.0)  # -0.0 -> 0.0
    return tuple(dict.fromkeys(out))


def parse_ints(text: str, flag: str, low: int, high: int, what: str) -> tuple[int, ...]:
    """Parse ``"0,2,5"``; every value an integer in ``[low, high]``."""
    out: list[int] = []
    for item in _split(text, flag, what):
        try:
            k = int(item)
        except ValueError:
            raise UsageError(f"{flag}: expected a comma-separated list of {what}, got {item!r}") from None
        if not low <= k <= high:
            raise UsageError(f"{flag}: expected {what}, got {k}")
        out.append(k)
    return tuple(dict.fromkeys(out))


def parse_choices(text: str, flag: str, choices: tuple[str, ...]) -> tuple[str, ...]:
    """Parse ``"alternating,uniform"``: names, each one of ``choices`` (a near miss is suggested)."""
    items = _split(text, flag, f"names ({', '.join(choices)})")
    for item in items:
        if item not in choices:
            near = difflib.get_close_matches(item, choices, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise UsageError(f"{flag}: expected one of {', '.join(choices)}, got {item!r}{hint}")
    return tuple(dict.fromkeys(items))


def parse_axes(
    spec: FormationSpec, *, noise: str | None, delay: str | None, loss: str | None,
    misalign_deg: str | None, misalign_pattern: str | None, gain: str | None, dt: str | None,
    law: str | None = None, dynamics: str | None = None,
) -> Axes:
    """The axes from the command-line strings; an axis not given keeps the spec's value.

    ``law``: names of registered laws (``formation laws``), or the spec's own law; ``dynamics``:
    names of registered robot models (``formation dynamics``), or the spec's own; each is checked
    against the spec (its dimension) here, before anything runs.
    """
    axes = Axes(
        noise=parse_floats(noise, "--noise", lambda x: x >= 0.0, "noise std-devs >= 0 (m)")
        if noise is not None else (spec.noise.position_sigma,),
        delay=parse_ints(delay, "--delay", 0, MAX_DELAY_STEPS, f"delays in ticks, integers in [0, {MAX_DELAY_STEPS}]")
        if delay is not None else (spec.delay.steps,),
        loss=parse_floats(loss, "--loss", lambda x: 0.0 <= x <= 1.0, "loss probabilities in [0, 1]")
        if loss is not None else (spec.loss.probability,),
        misalign_deg=parse_floats(misalign_deg, "--misalign-deg", lambda x: abs(x) < 360.0,
                                  "compass errors in degrees, |x| < 360")
        if misalign_deg is not None else (0.0,),
        misalign_pattern=parse_choices(misalign_pattern, "--misalign-pattern", PATTERNS)
        if misalign_pattern is not None else ("alternating",),
        gain=parse_floats(gain, "--gain", lambda x: x > 0.0, "gain factors > 0") if gain is not None else (1.0,),
        dt=parse_floats(dt, "--dt", lambda x: x > 0.0, "control periods > 0 (s)") if dt is not None else (spec.run.dt,),
        law=parse_choices(law, "--law", tuple(dict.fromkeys([*LAWS.ids(), spec.control.law])))
        if law is not None else (spec.control.law,),
        dynamics=parse_choices(dynamics, "--dynamics", tuple(dict.fromkeys([*DYNAMICS.ids(), spec.dynamics.model])))
        if dynamics is not None else (spec.dynamics.model,),
    )
    for name in axes.dynamics:
        for law_name in axes.law:
            try:
                under_dynamics(under_law(spec, law_name), name)
            except SpecError as err:
                raise UsageError(f"--dynamics: {name!r} cannot run spec {spec.name!r}: {err.message}") from None
    for name in axes.law:
        try:
            under_law(spec, name)
        except SpecError as err:
            raise UsageError(f"--law: {name!r} cannot run spec {spec.name!r}: {err.message}") from None
    if any(d != 0.0 for d in axes.misalign_deg) and not any(compass_of(under_law(spec, x)) for x in axes.law):
        raise UsageError(f"--misalign-deg: under {', '.join(axes.law)} no agent of spec {spec.name!r} has a compass "
                         "(shape-only control), so a compass error changes nothing")
    return axes


def under_law(spec: FormationSpec, law: str) -> FormationSpec:
    """``spec`` under the control law ``law``: the spec itself if it is its law, else that law with
    the spec's gains where the law has them (its defaults otherwise) and the speed limit kept."""
    if law == spec.control.law:
        return spec
    names = {p.name for p in LAWS.resolve(law, "--law")[1].parameters}
    c = spec.control
    gains = {name: getattr(c, name) for name in ("shape_gain", "orientation_gain") if name in names}
    return plugins.with_law(spec, law, **gains)


def under_dynamics(spec: FormationSpec, model: str) -> FormationSpec:
    """``spec`` under the robot model ``model``: the spec itself if it is its model, else that model
    with its default parameters (initial headings dropped when it has none)."""
    return spec if model == spec.dynamics.model else plugins.with_dynamics(spec, model)


def misalign(spec: FormationSpec, degrees: float, pattern: str) -> FormationSpec:
    """Rotate the frames of the agents with a compass (:func:`formation.plugins.compass_of`:
    the orientation agents under the paper's law) by the compass error ``degrees`` (allow_misaligned).

    ``alternating``: +, -, +, ... in ascending id order; ``uniform``: all +. 2-D adds to
    ``frame_deg``; 3-D to the yaw of ``frame_rpy_deg`` (a rotation about the world z axis of the
    frame, since ``R = Rz(yaw) Ry(pitch) Rx(roll)``). Other agents are unchanged.
    """
    if degrees == 0.0:
        return spec
    if pattern not in PATTERNS:
        raise ValueError(f"unknown compass-error pattern {pattern!r}")
    oriented = sorted(compass_of(spec))
    signs = {agent_id: 1.0 if pattern == "uniform" or k % 2 == 0 else -1.0 for k, agent_id in enumerate(oriented)}
    agents = []
    for a in spec.agents:
        if a.id in signs:
            delta = signs[a.id] * degrees
            if spec.dimension == 2:
                a = replace(a, frame_deg=(a.frame_deg or 0.0) + delta, allow_misaligned=True)
            else:
                roll, pitch, yaw = a.frame_rpy_deg or (0.0, 0.0, 0.0)
                a = replace(a, frame_rpy_deg=(roll, pitch, yaw + delta), allow_misaligned=True)
        agents.append(a)
    return validate_spec(replace(spec, agents=tuple(agents)))


def apply_point(spec: FormationSpec, point: Point, seed: int, duration: float | None) -> FormationSpec:
    """The spec of one run: ``point`` applied to ``spec``, run seed ``seed``, optional ``duration`` (s).

    Raises :class:`UsageError` naming the axis when the combination is not a valid run.
    """
    run = replace(spec.run, dt=point.dt, seed=seed, duration=spec.run.duration if duration is None else duration)
    if run.ticks < 1:
        raise UsageError(f"--dt: dt = {point.dt:g} s is longer than the run ({run.duration:g} s)")
    if run.ticks > MAX_TICKS:
        raise UsageError(f"--dt: dt = {point.dt:g} s gives {run.ticks} ticks, more than the limit of {MAX_TICKS}")
    try:
        spec = under_dynamics(under_law(spec, point.law), point.dynamics)
        c = spec.control  # (replace keeps the law and its other parameters)
        control = replace(c, shape_gain=point.gain * c.shape_gain, orientation_gain=point.gain * c.orientation_gain)
        varied = validate_spec(spec.with_overrides(
            noise=NoiseSpec(point.noise), delay=DelaySpec(point.delay), loss=LossSpec(point.loss),
            control=control, run=run,
        ))
        return misalign(varied, point.misalign_deg, point.misalign_pattern)
    except SpecError as err:  # pragma: no cover - the axes are validated above
        raise UsageError(f"sweep point {point}: {err}") from None
