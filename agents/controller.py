"""The controller of one agent: the core's control law fed with local-frame data only.

:class:`LocalController` holds nothing but what the paper's agent ``i`` knows about its own
constraints (desired squared distances, and for orientation edges the desired relative
vectors) and the gains. Its only input is ``z`` (k, d), the relative positions of the
neighbours *in the agent's own frame*, as produced by the sensor
(:class:`formation.sensing.Sensor`). It never sees a world position or a rotation; that is
what makes the trajectory independent of the non-orientation agents' frames (Lemma 2, checked
in ``tests/test_distributed_lockstep.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from formation.control import control_command
from formation.model import Neighbourhood
from formation.spec import ControlSpec


@dataclass(frozen=True)
class LocalController:
    """Agent-side control law on plain floats. Shapes: ``k`` neighbours (ascending id order), ``d`` dimensions.

    ``distance_sq`` (k,) m^2; ``desired`` (k, d) m (read only where ``oriented``); ``oriented`` (k,).
    """

    distance_sq: tuple[float, ...]
    desired: tuple[tuple[float, ...], ...]
    oriented: tuple[bool, ...]
    shape_gain: float
    orientation_gain: float

    @classmethod
    def for_agent(cls, neighbourhood: Neighbourhood, control: ControlSpec) -> LocalController:
        """The controller of the agent described by ``neighbourhood`` (its local constraint data)."""
        return cls(
            distance_sq=tuple(float(x) for x in neighbourhood.distance_sq),
            desired=tuple(tuple(float(x) for x in row) for row in neighbourhood.desired),
            oriented=tuple(bool(x) for x in neighbourhood.oriented),
            shape_gain=control.shape_gain,
            orientation_gain=control.orientation_gain,
        )

    def command(self, z: Sequence[Sequence[float]]) -> list[float]:
        """Velocity command (d floats) in the agent's local frame (m/s) from measurements ``z`` (k rows of d)."""
        return control_command(z, self.distance_sq, self.desired, self.oriented,
                               self.shape_gain, self.orientation_gain)
