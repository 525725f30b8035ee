"""The controller of one agent: the spec's control law fed with local-frame data only.

:class:`LocalController` holds nothing but what agent ``i`` knows about its own constraints (the
law's constant data for it, e.g. desired distances, desired vectors of its orientation edges)
and the law's exchange state ``x_i``. Its inputs are ``z`` (k, d), the relative positions of
the neighbours *in the agent's own frame*, as produced by the sensor
(:class:`formation.sensing.Sensor`), and, for a law that exchanges state, the neighbours'
exchange vectors as held by the sensor (:meth:`formation.sensing.Sensor.hold_exchange`). It
never sees a world position or a rotation; that is what makes the trajectory independent of the
frames of the agents without a compass (Lemma 2, checked in ``tests/test_distributed_lockstep.py``).

Per tick ``k`` (the transport contract of :mod:`formation.law`)::

    publish controller.exchange with the position of tick k      # x_i(k); () for most laws
    z = sensor.sense(k, own, fresh_positions, arrived)
    held = sensor.hold_exchange(fresh_exchanges)                  # x_j(max(k - tau, 0)), held like z
    u = controller.command(z, held)                               # now controller.exchange is x_i(k+1)
"""

from __future__ import annotations

from collections.abc import Sequence

from formation.law import AgentLaw, Exchange
from formation.model import Neighbourhood


class LocalController:
    """Agent-side control law on plain floats. Shapes: ``k`` neighbours (ascending id order), ``d`` dimensions.

    ``exchange`` is ``x_i(k)``, the vector to publish with the position of the current tick
    (``exchange_length`` floats); ``neighbour_exchange_lengths`` (k,) the lengths of the
    neighbours' vectors, in slot order.
    """

    def __init__(self, law: AgentLaw) -> None:
        self.law = law
        self.exchange: Exchange = law.initial_exchange
        self.exchange_length = law.exchange_length
        self.neighbour_exchange_lengths = law.neighbour_exchange_lengths
        self._none: list[Exchange] = [() for _ in law.neighbour_exchange_lengths]
        self._exchanges = law.exchange_length > 0 or any(law.neighbour_exchange_lengths)
        self._step, self._tables = law.law.agent, law.tables  # (AgentLaw.step, one call less per tick)

    @classmethod
    def for_agent(cls, neighbourhood: Neighbourhood) -> LocalController:
        """The controller of the agent described by ``neighbourhood`` (its local constraint data and law)."""
        return cls(neighbourhood.law)

    def command(self, z: Sequence[Sequence[float]],
                neighbour_exchange: Sequence[Exchange] | None = None) -> list[float]:
        """Velocity command (d floats, m/s) in the agent's local frame from measurements ``z`` (k rows of d)
        and the neighbours' held exchange vectors (slot order; may be omitted for a law without
        exchanged state). Advances :attr:`exchange` to ``x_i(k+1)``."""
        if neighbour_exchange is None:
            if self._exchanges:
                raise ValueError(f"law {self.law.law.name!r} exchanges state with the neighbours: "
                                 "pass their exchange vectors")
            neighbour_exchange = self._none
        u, self.exchange = self._step(self._tables, z, self.exchange, neighbour_exchange)
        return u
