"""``displacement``: linear displacement-based consensus on the realised target's edge vectors.

    u_i = k sum_j (z_ij - (p*_j - p*_i))

with ``z_ij`` measured in agent ``i``'s frame and ``p*`` the realised target (what
``formation check`` prints). The desired vectors are world-frame vectors, so the law is right
only when every agent's frame is world-aligned: every agent needs a compass. In the world frame
``p' = -k ((L x I_d) p + b)`` with ``b_i = sum_j R_i (p*_j - p*_i)``: a common compass error
``R`` rotates the formation by ``R``; unequal errors make it drift with velocity
``-k mean_i(b_i)`` (``docs/theory.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from formation.law import (
    AgentTables,
    BoolArray,
    Compass,
    Exchange,
    FloatArray,
    Law,
    Linearisation,
    Tables,
    Vectors,
)
from formation.registry import Parameter

if TYPE_CHECKING:
    from formation.layout import Layout


def desired_vectors(model: Layout, target: FloatArray) -> FloatArray:
    """``p*_j - p*_i`` (n, K, d) for every real slot of ``model``, zero in padded slots."""
    rel = target[model.slot_index] - target[:, None, :]
    out: FloatArray = np.where(model.slot_valid[..., None], rel, 0.0)
    return out


class Displacement(Law):
    """Displacement-based formation control (consensus on relative positions)."""

    summary: ClassVar[str] = "linear consensus on the realised target's edge vectors (needs aligned compasses)"
    reference: ClassVar[str] = "e.g. Oh, Park & Ahn, Automatica 2015 (survey), displacement-based control"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("shape_gain", 1.0, "positive", "1/s", "k, gain of the displacement error"),
    )
    compass: ClassVar[Compass] = "every-agent"
    needs_target: ClassVar[bool] = True

    def tables(self, model: Layout, target: FloatArray | None) -> Tables:
        assert target is not None
        return Tables({"desired": desired_vectors(model, target)}, {})

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        err = z - tables.slots["desired"]  # (n, K, d); exactly 0 in padded slots
        acc = err[..., 0, :]
        for s in range(1, err.shape[-2]):
            acc = acc + err[..., s, :]
        u: FloatArray = self.shape_gain * acc
        return u, exchange

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        want = tables.slots["desired"]
        dims = range(len(z[0]))
        acc = [z[0][a] - want[0][a] for a in dims]
        for s in range(1, len(z)):
            acc = [acc[a] + (z[s][a] - want[s][a]) for a in dims]
        k = self.shape_gain
        return [k * x for x in acc], exchange

    def linearisation(self, model: Layout, target: FloatArray) -> Linearisation:
        from formation.theory import graph_laplacian

        L = graph_laplacian(model.edges, model.n)
        F = np.asarray(self.shape_gain * np.kron(L, np.eye(model.d)), dtype=np.float64)
        return Linearisation(F, model.d, "k (L x I), L the graph Laplacian")
