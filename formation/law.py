"""The control-law interface, the laws' registry, and a law bound to a formation.

A :class:`Law` is a registered plug-in (:mod:`formation.registry`) with validated parameters.
It computes each agent's velocity command **in that agent's own frame** from

* ``z``: the relative positions of the agent's neighbours as measured in its own frame (m),
  one row per neighbour slot, slots in ascending neighbour id order;
* its constant per-agent data (:class:`Tables`, built once from the formation by
  :meth:`Law.tables`, e.g. desired distances, or desired edge vectors of the realised target);
* optionally, *exchanged state* (below).

It gives the command twice: :meth:`Law.batch` for any number of agents on numpy arrays (the
reference simulator) and :meth:`Law.agent` for one agent on plain Python floats (the agent
process). Both must do the same IEEE operations in the same order (accumulate sums explicitly,
slot by slot and coordinate by coordinate in index order, never with a numpy reduction, ``@`` or
``einsum``; only ``+ - * /`` and ``sqrt``, which both numpy and Python round correctly), so they
agree to the last bit: that is what makes a lockstep distributed run equal the reference
exactly. ``formation check-law NAME`` (:mod:`formation.law_check`) checks it.

**Exchanged state (the transport contract).** A law may declare an exchange vector per agent,
``x_i``: a tuple of :meth:`Law.exchange_length` floats (0 for most laws). Each agent ``i``
publishes ``x_i(k)`` together with its position for tick ``k``; ``x_i(0)`` is the law's initial
value (:meth:`Law.initial_exchange`) and ``x_i(k+1)`` is returned by the law's evaluation at tick
``k``. At tick ``k`` agent ``i``'s law receives, for each neighbour slot ``s`` (neighbour ``j``,
ascending id order), ``x_j(max(k - tau, 0))`` with ``tau = delay.steps``, under the same loss
with hold as the position reading: a reading and its exchange travel in one message, so a lost
reading holds both, and at ``k = 0`` all are delivered. The law also receives its own ``x_i(k)``
(it is the law's own state: an estimator keeps its estimate there). Per agent::

    u_i(k), x_i(k+1) = law.agent(tables_i, z_i(k), x_i(k), [x_j(max(k - tau, 0)) held, for each slot])

Neighbour ``j``'s vector has ``exchange_length(degree_j, d)`` floats; in the batched form every
agent's vector is zero-padded to the largest length ``L``.

**Compass.** :attr:`Law.compass` says which agents need a world-aligned frame: the paper's law
only its orientation agents (Assumption 1), displacement and bearing laws every agent. Frame
defaults and the Assumption-1 check of :mod:`formation.spec` follow it: such an agent without a
frame is aligned, every other agent gets a random frame, and a rotated frame on such an agent
is an error unless it says ``allow_misaligned = true`` (a compass error).

**Target.** A law with ``needs_target = True`` gets the realised target of the spec
(:func:`formation.model.realise_target`, what ``formation check`` prints): a deterministic
function of the spec, computed in every process that binds the law (the coordinator, the
reference, each agent), so every process has the same numbers.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from formation.registry import Plugin, Registry

if TYPE_CHECKING:
    from formation.layout import Layout
    from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
#: Which agents need a world-aligned frame (see the module docstring).
Compass = Literal["orientation-agents", "every-agent", "none"]
#: One agent's k rows of d floats.
Vectors = Sequence[Sequence[float]]
#: One agent's exchange vector.
Exchange = tuple[float, ...]

#: Parameter names stored in :class:`~formation.spec.ControlSpec`'s own fields (sweeps scale them).
COMMON_GAINS = ("shape_gain", "orientation_gain")


@dataclass(frozen=True)
class Tables:
    """A law's constant data for every agent. ``slots`` arrays are (n, K, ...) per neighbour
    slot, zero in padded slots; ``agents`` arrays are (n, ...) per agent."""

    slots: Mapping[str, NDArray[Any]]
    agents: Mapping[str, NDArray[Any]]

    def row(self, i: int, k: int) -> AgentTables:
        """Agent ``i``'s data as plain Python values (its ``k`` real slots)."""
        return AgentTables({name: a[i, :k].tolist() for name, a in self.slots.items()},
                           {name: a[i].tolist() for name, a in self.agents.items()})


@dataclass(frozen=True)
class AgentTables:
    """One agent's rows of :class:`Tables`: ``slots[name]`` a list of k entries, ``agent[name]``
    one value (a float, a bool or a list)."""

    slots: Mapping[str, list[Any]]
    agent: Mapping[str, Any]


@dataclass(frozen=True)
class Linearisation:
    """The closed loop linearised at the target: ``J = -F`` (world frame, agent-major blocks).

    ``trivial`` eigenvalues of ``F`` are zero by symmetry (translations, ...); ``formula`` says
    what ``F`` is (for the report); ``paper`` is a published expression to compare with, if any.
    Only the eigenvalues of ``F`` are used: a block-triangular loop may give its diagonal blocks.
    """

    F: FloatArray
    trivial: int
    formula: str
    paper: FloatArray | None = None
    paper_formula: str = ""


class Law(Plugin, ABC):
    """A formation control law (see the module docstring for the contract)."""

    #: Dimensions the law exists in.
    dimensions: ClassVar[tuple[int, ...]] = (2, 3)
    #: Which agents need a world-aligned frame.
    compass: ClassVar[Compass] = "every-agent"
    #: Claims ``u(Q z) = Q u(z)`` (and the same next exchange) for agents without a compass (Lemma 2).
    frame_invariant: ClassVar[bool] = False
    #: Whether :meth:`tables` needs the realised target.
    needs_target: ClassVar[bool] = False
    #: Source of the law (for listings).
    reference: ClassVar[str] = ""

    def exchange_length(self, degree: int, dimension: int) -> int:
        """Floats in the exchange vector of an agent with ``degree`` neighbours (default 0)."""
        return 0

    def tables(self, model: Layout, target: FloatArray | None) -> Tables:
        """The constant per-agent data for ``model`` (``target`` (n, d) if :attr:`needs_target`;
        default: none)."""
        return Tables({}, {})

    def initial_exchange(self, tables: Tables, lengths: IntArray) -> FloatArray:
        """``x_i(0)`` of every agent, (n, L) zero-padded (default: zeros)."""
        return np.zeros((lengths.shape[0], int(lengths.max(initial=0))))

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Commands of every agent: ``z`` (n, K, d) m, zero in padded slots; ``valid`` (n, K);
        ``exchange`` (n, L) own ``x_i(k)``; ``neighbour_exchange`` (n, K, L), zero in padded slots.
        Returns ``u`` (n, d) m/s in each agent's frame and ``x(k+1)`` (n, L).

        Optional, for speed: a law that does not define it is evaluated by
        :meth:`BoundLaw.command` as the loop of :meth:`agent` over the agents, which equals the
        per-agent form by construction (:meth:`has_batch` says which)."""
        raise NotImplementedError(f"law {self.name!r} has no batched form (BoundLaw.command loops over agent)")

    @classmethod
    def has_batch(cls) -> bool:
        """Whether the law defines its own batched form (else :meth:`BoundLaw.command` derives it)."""
        return cls.batch is not Law.batch

    @abstractmethod
    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        """One agent's command (d floats, m/s, own frame) and next exchange, on plain floats."""

    @cached_property
    def shape_gain(self) -> float:
        """``k_s`` (1/s), for a law with a ``shape_gain`` parameter (validated when the law was made)."""
        return float(self.values["shape_gain"])

    @cached_property
    def orientation_gain(self) -> float:
        """``k_o`` (1/s), for a law with an ``orientation_gain`` parameter."""
        return float(self.values["orientation_gain"])

    def linearisation(self, model: Layout, target: FloatArray) -> Linearisation | None:
        """The loop linearised at ``target`` (None: the law gives no rate)."""
        return None

    def compass_agents(self, spec: FormationSpec) -> frozenset[int]:
        """Ids of the agents that need a world-aligned frame under this law."""
        if self.compass == "every-agent":
            return frozenset(spec.ids)
        if self.compass == "orientation-agents":
            return spec.orientation_agent_ids
        return frozenset()


LAWS: Registry[Law] = Registry("law", Law, group="formation.laws", listing="`formation laws`")
for _id, _target in (("sun2017", "formation.laws.sun2017:Sun2017"),
                     ("displacement", "formation.laws.displacement:Displacement"),
                     ("bearing", "formation.laws.bearing:Bearing"),
                     ("orientation-alignment", "formation.laws.orientation_alignment:OrientationAlignment")):
    LAWS.register(_id, _target)


@dataclass(frozen=True)
class AgentLaw:
    """The law of one agent: its constant data and exchange layout, evaluated on plain floats.

    ``exchange_length`` floats in its own exchange vector (``initial_exchange`` is ``x_i(0)``);
    ``neighbour_exchange_lengths`` (k,) those of its neighbours, in slot order.
    """

    law: Law
    tables: AgentTables
    exchange_length: int
    initial_exchange: Exchange
    neighbour_exchange_lengths: tuple[int, ...]

    def step(self, z: Vectors, exchange: Exchange,
             neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        """``u_i(k)`` (d floats, own frame, m/s) and ``x_i(k+1)`` from ``z_i(k)`` (k rows of d),
        ``x_i(k)`` and the held ``x_j(max(k - tau, 0))`` of each neighbour slot."""
        return self.law.agent(self.tables, z, exchange, neighbour_exchange)


@dataclass(frozen=True)
class BoundLaw:
    """A law bound to a formation: its tables, exchange layout, and the batched evaluation.

    ``valid`` (n, K) real slots; ``exchange_lengths`` (n,); ``initial`` (n, L) ``x(0)``.
    """

    law: Law
    tables: Tables
    valid: BoolArray
    degrees: IntArray
    slot_index: IntArray
    exchange_lengths: IntArray
    initial: FloatArray

    @property
    def exchange_width(self) -> int:
        """``L``, the padded length of the exchange vectors (0: the law exchanges nothing)."""
        return int(self.initial.shape[1])

    def command(self, z: FloatArray, exchange: FloatArray,
                neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Every agent's command ``u`` (n, d) and ``x(k+1)`` (n, L): :meth:`Law.batch`, or for a law
        with the per-agent form only, :meth:`Law.agent` of each agent in turn on its real slots
        (the same floats an agent process computes, so equal to it by construction)."""
        if self.law.has_batch():
            return self.law.batch(self.tables, z, self.valid, exchange, neighbour_exchange)
        n, d = z.shape[0], z.shape[2]
        u = np.zeros((n, d))
        nxt = np.zeros((n, self.exchange_width))
        for i, a in enumerate(self.agents):
            k = len(a.neighbour_exchange_lengths)
            own = tuple(exchange[i, : a.exchange_length].tolist())
            theirs = [tuple(neighbour_exchange[i, s, :m].tolist()) for s, m in enumerate(a.neighbour_exchange_lengths)]
            ui, xi = a.step(z[i, :k].tolist(), own, theirs)
            u[i] = ui
            nxt[i, : len(xi)] = xi
        return u, nxt

    @cached_property
    def agents(self) -> tuple[AgentLaw, ...]:
        """The per-agent law of every row (:meth:`agent`)."""
        return tuple(self.agent(i) for i in range(self.degrees.shape[0]))

    def agent(self, i: int) -> AgentLaw:
        """The per-agent law of row ``i`` (agent ``ids[i]``)."""
        k = int(self.degrees[i])
        n_len = int(self.exchange_lengths[i])
        neighbours = tuple(int(self.exchange_lengths[j]) for j in self.slot_index[i, :k])
        return AgentLaw(self.law, self.tables.row(i, k), n_len,
                        tuple(float(x) for x in self.initial[i, :n_len]), neighbours)


def bind_law(model: Layout, law: Law, target: FloatArray | None = None) -> BoundLaw:
    """Bind ``law`` to ``model``; a law that :attr:`~Law.needs_target` gets ``target`` (n, d), the
    realised target of the spec (:attr:`formation.model.FormationModel.realised`)."""
    if law.needs_target and target is None:
        raise ValueError(f"law {law.name!r} needs the realised target")
    tables = law.tables(model, target if law.needs_target else None)
    degrees = model.degrees
    lengths = np.array([law.exchange_length(int(k), model.d) for k in degrees], dtype=np.int64)
    initial = np.asarray(law.initial_exchange(tables, lengths), dtype=np.float64).reshape(model.n, -1)
    if initial.shape[1] != int(lengths.max(initial=0)):
        raise ValueError(f"law {law.name!r}: initial_exchange has {initial.shape[1]} columns, "
                         f"exchange_length says {int(lengths.max(initial=0))}")
    return BoundLaw(law, tables, model.slot_valid, degrees, model.slot_index, lengths, initial)
