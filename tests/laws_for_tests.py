"""Laws for the tests: one that is fine (a user's law by dotted path) and deliberately broken ones,
each breaking one rule of the law contract (``formation check-law`` must name the cause)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from formation.law import AgentTables, BoolArray, Compass, Exchange, FloatArray, Law, Tables, Vectors
from formation.laws.displacement import Displacement
from formation.registry import Parameter


class HalfDisplacement(Displacement):
    """A user's law by dotted path: the displacement law at half its gain (numbers: ``u / 2``)."""

    summary: ClassVar[str] = "displacement at half gain (tests)"

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        u, x = super().agent(tables, z, exchange, neighbour_exchange)
        return [0.5 * a for a in u], x

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        u, x = super().batch(tables, z, valid, exchange, neighbour_exchange)
        return 0.5 * u, x


class ReversedSum(Displacement):
    """Broken: the per-agent form sums the neighbour slots in reverse order."""

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        want = tables.slots["desired"]
        dims = range(len(z[0]))
        last = len(z) - 1
        acc = [z[last][a] - want[last][a] for a in dims]
        for s in range(last - 1, -1, -1):
            acc = [acc[a] + (z[s][a] - want[s][a]) for a in dims]
        k = self.shape_gain
        return [k * x for x in acc], exchange


class WorldFrameWithoutCompass(Displacement):
    """Broken: claims that only orientation agents need a compass, but uses world-frame desired
    vectors for every agent."""

    compass: ClassVar[Compass] = "orientation-agents"
    frame_invariant: ClassVar[bool] = True


class LeakyPadding(Displacement):
    """Broken: every slot's term has an offset, so the padded slots of the batch contribute too."""

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        err = z - tables.slots["desired"] + 0.25
        acc = err[..., 0, :]
        for s in range(1, err.shape[-2]):
            acc = acc + err[..., s, :]
        u: FloatArray = self.shape_gain * acc
        return u, exchange

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        want = tables.slots["desired"]
        dims = range(len(z[0]))
        acc = [z[0][a] - want[0][a] + 0.25 for a in dims]
        for s in range(1, len(z)):
            acc = [acc[a] + (z[s][a] - want[s][a] + 0.25) for a in dims]
        k = self.shape_gain
        return [k * x for x in acc], exchange


_instances = itertools.count()


class GlobalState(Displacement):
    """Broken: each law object gets a slightly different gain from a global counter."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.values["shape_gain"] = float(self.values["shape_gain"]) * (1.0 + 1e-9 * next(_instances))


class NumpyScalars(Displacement):
    """Broken: the per-agent form returns numpy scalars (they would not go on the wire)."""

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        u, x = super().agent(tables, z, exchange, neighbour_exchange)
        return [np.float64(a) for a in u], x


class BadDefault(Displacement):
    """Broken: a parameter whose default is not valid for its kind."""

    parameters: ClassVar[tuple[Parameter, ...]] = (Parameter("shape_gain", -1.0, "positive", "1/s", "k"),)


class UnbatchedDisplacement(Displacement):
    """The displacement law declaring that its runs may not share a batch (a sweep runs them one by one)."""

    batchable: ClassVar[bool] = False


class AgentOnlyDisplacement(Displacement):
    """The displacement law written as its per-agent form only: the batched form is derived."""

    batch = Law.batch  # (undoes the parent's: this law has no batched form of its own)
