"""Robot dynamics: the models' interface, their registry, and a model bound to a formation.

A :class:`Dynamics` is the physics of one period: it turns each agent's command, the control
law's velocity ``u_i`` in the agent's own frame (m/s), held over the period ``dt`` (zero-order
hold), into the agent's motion. The *action* (the law, in the agent) and the *physics* (this, in
the coordinator and the reference simulator) are separate steps.

State. Every model has the *reported position* ``p_i`` (n, d), m, world frame: what the agent's
neighbours sense, what the law acts on, what ``trajectory.npz`` holds and what the realised
target is reached by. A model may add a *state beyond position* ``s_i`` of
:meth:`Dynamics.state_length` floats (n, S): the unicycle its heading (rad), the double
integrator its velocity (m/s). ``s`` travels to the agent with its truth (``protocol/codec.py``,
field ``s``) and to the recorder with the world truth; ``trajectory.npz`` keeps it under
:attr:`Dynamics.state_name`.

Frames. An agent's frame ``R_i`` is constant, except for a model with a heading
(:attr:`Dynamics.heading`): there an agent without a compass senses and commands in its body
frame, ``R_i(k) = R(theta_i(k))`` (:meth:`BoundDynamics.frames`), while an agent with a compass
(the law's :meth:`~formation.law.Law.compass_agents`) turns its body-frame readings into the world
frame with its compass heading: its frame stays ``R_i`` (the identity, or a compass error:
``allow_misaligned``).

One step, two evaluations (as for the control law): :meth:`Dynamics.batch` on numpy arrays for
every agent (the reference simulator) and :meth:`Dynamics.floats` on plain Python floats (the
coordinator), with the same IEEE operations in the same order, so a lockstep distributed run
equals the reference bit for bit. Transcendental functions are evaluated by :mod:`math`, element
by element, in both (numpy's vectorised ``sin``/``cos`` may differ in the last bit).

The registry (:data:`DYNAMICS`) is the laws' (:mod:`formation.registry`): ``[dynamics] model =
NAME`` is a registered id, an installed entry point of group ``formation.dynamics``, a
``"package.module:Class"`` or a ``"file.py:Class"``; the model's parameters sit beside it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from numpy.typing import NDArray

from formation.frames import heading_frame, heading_frames
from formation.registry import Plugin, Registry

if TYPE_CHECKING:  # the theory pulls in scipy: an agent process never needs it
    from formation.layout import Layout
    from formation.theory import Rates

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
#: Rows of floats: one agent per row.
Rows = Sequence[Sequence[float]]

#: The model of a spec that names none.
DEFAULT_DYNAMICS = "single-integrator"


class Dynamics(Plugin, ABC):
    """A robot model (see the module docstring for the contract)."""

    #: Dimensions the model exists in.
    dimensions: ClassVar[tuple[int, ...]] = (2, 3)
    #: Whether the state has a heading (``heading_deg``; the frames of agents without a compass turn with it).
    heading: ClassVar[bool] = False
    #: The name of the state beyond position in ``trajectory.npz`` ("" when there is none) and its unit.
    state_name: ClassVar[str] = ""
    state_unit: ClassVar[str] = ""
    #: Whether that state is the world velocity (the recording then draws it as the velocity arrows).
    state_is_velocity: ClassVar[bool] = False
    #: Source of the model (for listings).
    reference: ClassVar[str] = ""

    def state_length(self, dimension: int) -> int:
        """Floats of state beyond position per agent (default 0)."""
        return 0

    def initial_state(self, positions: FloatArray, headings: FloatArray | None) -> FloatArray:
        """``s(0)`` (n, S): ``positions`` (n, d) m; ``headings`` (n,) rad when :attr:`heading`. Default zeros."""
        return np.zeros((positions.shape[0], self.state_length(positions.shape[1])))

    def state_outputs(self, state: FloatArray) -> dict[str, FloatArray]:
        """The state beyond position (T, n, S) as ``trajectory.npz`` keeps it: under
        :attr:`state_name`, (T, n) when S = 1, else (T, n, S); nothing when S = 0."""
        if not self.state_name or state.shape[-1] == 0:
            return {}
        out: FloatArray = state[..., 0] if state.shape[-1] == 1 else state
        return {self.state_name: out}

    def body_points(self, positions: FloatArray, state: FloatArray) -> FloatArray:
        """Where the robot's body is (..., d) m, for drawing: the reported position by default."""
        return positions

    def heading_of(self, state: FloatArray) -> FloatArray:
        """The headings (..., ) rad in ``state`` (..., S) (only when :attr:`heading`)."""
        raise NotImplementedError(f"dynamics {self.name!r} has no heading")

    @abstractmethod
    def batch(self, positions: FloatArray, state: FloatArray, commands: FloatArray, frames: FloatArray,
              dt: float, max_speed: float | None, frozen: BoolArray | None) -> tuple[FloatArray, FloatArray]:
        """One period for every agent: ``positions`` (n, d) m, ``state`` (n, S), ``commands`` (n, d)
        m/s in each agent's frame ``frames`` (n, d, d) of this tick, ``max_speed`` the spec's limit
        on the world velocity (m/s), ``frozen`` (n,) agents that do not move. Returns the next
        positions and state."""

    @abstractmethod
    def floats(self, positions: Rows, state: Rows, commands: Rows, frames: Sequence[Rows], dt: float,
               max_speed: float | None, frozen: Sequence[bool] | None) -> tuple[list[list[float]], list[list[float]]]:
        """:meth:`batch` on plain floats (n rows each): the same operations in the same order."""

    def rates(self, F: FloatArray, trivial: int, dt: float, paper: FloatArray | None = None) -> Rates:
        """The loop's rates from the law's linearisation ``F`` (world frame, ``p' = -F p`` for a
        single integrator) with ``trivial`` zero eigenvalues, sampled at ``dt`` (default: the
        single integrator's, :func:`formation.theory.rates`)."""
        from formation.theory import rates

        return rates(F, trivial, dt, paper)

    def sampled_plant(self, dt: float) -> tuple[FloatArray, FloatArray] | None:
        """The model linearised at rest and sampled at ``dt``, per coordinate: ``(Phi, Gamma)`` with
        ``y(k+1) = Phi y(k) + Gamma u(k)``, ``y = (position, ...)`` (q, q) and (q, 1), for the
        delayed-loop predictions (:mod:`formation.stability`). ``None``: the single integrator's
        ``x(k+1) = x(k) + dt u(k)``."""
        return None

    def describe(self) -> str:
        """One line for ``formation check``: the model and its parameters (with units)."""
        units = {p.name: f" {p.unit}" if p.unit else "" for p in self.parameters}
        return self.name + "".join(f", {k} = {v:g}{units.get(k, '')}" for k, v in self.values.items())

    def rate_expression(self, formula: str) -> str:
        """What the predicted rate is, given the formula of the law's ``F`` (for ``formation check``)."""
        return f"lambda_min+({formula})"


DYNAMICS: Registry[Dynamics] = Registry("dynamics model", Dynamics, group="formation.dynamics",
                                        listing="`formation dynamics`")
for _id, _target in (("single-integrator", "formation.robots.single_integrator:SingleIntegrator"),
                     ("unicycle", "formation.robots.unicycle:Unicycle"),
                     ("double-integrator", "formation.robots.double_integrator:DoubleIntegrator")):
    DYNAMICS.register(_id, _target)


@dataclass(frozen=True)
class BoundDynamics:
    """A model bound to a formation: ``frames0`` (n, d, d) the frames at tick 0, ``turning`` (n,)
    the agents whose frame is their body frame (it turns with the heading), ``initial`` (n, S)
    ``s(0)``, the spec's ``dt`` (s) and ``max_speed`` (m/s or None)."""

    dynamics: Dynamics
    frames0: FloatArray
    turning: BoolArray
    initial: FloatArray
    dt: float
    max_speed: float | None

    @cached_property
    def turning_rows(self) -> tuple[int, ...]:
        """The rows of the turning agents."""
        return tuple(int(r) for r in np.flatnonzero(self.turning))

    @property
    def width(self) -> int:
        """``S``, floats of state beyond position per agent (0: the position is the whole state)."""
        return int(self.initial.shape[1])

    @property
    def turns(self) -> bool:
        """Whether some agent's frame turns (changes with the state)."""
        return bool(self.turning.any())

    def frames(self, state: FloatArray) -> FloatArray:
        """The agents' frames (n, d, d) in state ``state`` (n, S) (``frames0`` when none turns)."""
        if not self.turns:
            return self.frames0
        out = self.frames0.copy()
        out[self.turning] = heading_frames(self.dynamics.heading_of(state[self.turning]))
        return out

    def frame_rows(self, state: Rows, rows: list[list[list[float]]]) -> list[list[list[float]]]:
        """:meth:`frames` on floats: ``rows`` (the frames of the previous state, n rows of d rows)
        with every turning agent's frame replaced by that of its heading in ``state``."""
        out = list(rows)
        for r in self.turning_rows:
            out[r] = heading_frame(state[r][0])
        return out

    def agent_frame(self, row: int) -> Callable[[Sequence[float]], list[list[float]]] | None:
        """The frame of agent ``row`` as a function of its state (None: its frame is constant)."""
        return (lambda s: heading_frame(s[0])) if self.turning[row] else None

    def step(self, positions: FloatArray, state: FloatArray, commands: FloatArray, frames: FloatArray,
             frozen: BoolArray | None = None) -> tuple[FloatArray, FloatArray]:
        """:meth:`Dynamics.batch` with the spec's ``dt`` and ``max_speed``."""
        return self.dynamics.batch(positions, state, commands, frames, self.dt, self.max_speed, frozen)

    def step_floats(self, positions: Rows, state: Rows, commands: Rows, frames: Sequence[Rows],
                    frozen: Sequence[bool] | None = None) -> tuple[list[list[float]], list[list[float]]]:
        """:meth:`Dynamics.floats` with the spec's ``dt`` and ``max_speed``."""
        return self.dynamics.floats(positions, state, commands, frames, self.dt, self.max_speed, frozen)


def bind_dynamics(model: Layout, robot: Dynamics) -> BoundDynamics:
    """``robot`` bound to ``model`` (frames, which agents turn, initial state)."""
    spec = model.spec
    compass = model.compass
    turning = np.array([robot.heading and int(i) not in compass for i in model.ids], dtype=bool)
    headings = model.headings if robot.heading else None
    initial = np.asarray(robot.initial_state(model.positions0, headings), dtype=np.float64).reshape(model.n, -1)
    width = robot.state_length(model.d)
    if initial.shape[1] != width:
        raise ValueError(f"dynamics {robot.name!r}: initial_state has {initial.shape[1]} columns, "
                         f"state_length says {width}")
    return BoundDynamics(robot, model.frames, turning, initial, spec.run.dt, spec.control.max_speed)
