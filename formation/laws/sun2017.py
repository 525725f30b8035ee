"""``sun2017``: the paper's law (eq. 15), distance-gradient shape control plus an orientation term.

    u_i = k_s sum_j (|z_ij|^2 - d_ij^2) z_ij + k_o sum_{j in N_i^o} (z_ij - (p^_j - p^_i))

evaluated by :func:`formation.control.control_command` (both forms). Only the orientation agents
need a compass (Assumption 1); every other agent's command rotates with its frame (Lemma 2).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from typing import TYPE_CHECKING, ClassVar

from formation.control import command_of_one, control_command
from formation.law import AgentTables, BoolArray, Compass, Exchange, FloatArray, Law, Linearisation, Tables, Vectors
from formation.registry import Parameter

if TYPE_CHECKING:
    from formation.layout import Layout


class Sun2017(Law):
    """Sun, Park, Anderson & Ahn (Automatica 2017), eq. (15)."""

    summary: ClassVar[str] = "the paper: distance gradient + orientation term on the orientation edges"
    reference: ClassVar[str] = "Sun, Park, Anderson, Ahn, Automatica 2017"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("shape_gain", 1.0, "positive", "1/(m^2 s)", "k_s, gain of the distance-gradient term"),
        Parameter("orientation_gain", 1.0, "positive", "1/s", "k_o, gain of the orientation term"),
    )
    compass: ClassVar[Compass] = "orientation-agents"
    frame_invariant: ClassVar[bool] = True

    def tables(self, model: Layout, target: FloatArray | None) -> Tables:
        return Tables({"distance_sq": model.slot_distance_sq, "desired": model.slot_desired,
                       "oriented": model.slot_oriented}, {})

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        s = tables.slots
        u = control_command(z, s["distance_sq"], s["desired"], s["oriented"],
                            self.shape_gain, self.orientation_gain)
        return u, exchange

    @cached_property
    def gains(self) -> tuple[float, float]:
        """``(k_s, k_o)`` as floats."""
        return self.shape_gain, self.orientation_gain

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        s = tables.slots  # (every tick of every agent: the float form of control_command, called directly)
        ks, ko = self.gains
        return command_of_one(z, s["distance_sq"], s["desired"], s["oriented"], ks, ko), exchange

    def linearisation(self, model: Layout, target: FloatArray) -> Linearisation:
        from formation.theory import PAPER_RATE_MAX_DOF, expected_null_dimension, linearisation, paper_linearisation

        ks, ko = self.shape_gain, self.orientation_gain
        F = linearisation(target, model.edges, model.orient_edges, ks, ko)
        oriented = bool(model.orient_edges.shape[0])
        paper = (paper_linearisation(target, model.edges, model.orient_edges, ks, ko)
                 if model.n * model.d <= PAPER_RATE_MAX_DOF else None)
        return Linearisation(F, expected_null_dimension(model.n, model.d, oriented),
                             "2 k_s R^T R + k_o L_o x I", paper, "R^T R + L_o x I")
