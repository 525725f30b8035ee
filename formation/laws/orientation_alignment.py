"""``orientation-alignment``: orientation estimation from exchanged bearings, then displacement
control in the estimated frame (after Oh & Ahn, IEEE TAC 2014), 2-D.

Agent ``i``'s frame has the unknown angle ``theta_i``. It keeps an estimate as a vector
``w_i`` (a complex number ``w = w_re + i w_im``, meant to become ``c e^{i theta_i}`` for a
common ``c``) and exchanges it, together with the unit bearings ``b_is = z_is / |z_is|`` it
measured of each neighbour at the previous tick. From its own bearing of ``j`` and ``j``'s
bearing of ``i`` it gets the relative orientation (complex product, no angles)::

    r_ji = -b_ij conj(b_ji) = e^{i (theta_j - theta_i)}

and runs the consensus (Euler step of period dt; ``k_o`` the orientation gain)::

    w_i(k+1) = w_i + dt k_o sum_j (conj(r_ji) w_j - w_i)          (anchors keep w_i = 1)

which, in ``y_i = e^{-i theta_i} w_i``, is the plain consensus ``y' = -k_o L y``. The control is
the displacement law with the desired vectors turned into the estimated frame
``R^_i = R(arg w_i)``::

    u_i = k_s sum_j (z_ij - R^_i^T (p*_j - p*_i))

Anchors are the orientation agents (they have a compass and keep ``w = 1``), so with at least
one the formation reaches the target in the world frame; without any, it settles rotated by the
circular mean of the frames' angles, ``arg sum_i e^{i theta_i}``. Oh & Ahn estimate angles
(``theta^_i`` in R from wrapped angle differences), which is exact only when the wrapped
differences are consistent around every cycle; the vector form is the same linear consensus
after the change of variables and holds for any frames (``docs/theory.md``).

Exchange vector of an agent with ``k`` neighbours (``2 + 2k`` floats)::

    (w_re, w_im, b_1x, b_1y, ..., b_kx, b_ky)      b_s of its s-th neighbour (ascending id), 0 = none yet

``x_i(0) = (1, 0, 0, ..., 0)``: no bearing measured yet, so nothing is estimated at tick 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from formation.law import (
    AgentTables,
    BoolArray,
    Compass,
    Exchange,
    FloatArray,
    IntArray,
    Law,
    Linearisation,
    Tables,
    Vectors,
)
from formation.laws.displacement import desired_vectors
from formation.registry import Parameter

if TYPE_CHECKING:
    from formation.layout import Layout


def back_slots(model: Layout) -> IntArray:
    """For each slot ``s`` of agent ``i`` (neighbour ``j``): the slot of ``i`` among ``j``'s (n, K)."""
    idx, valid = model.slot_index, model.slot_valid
    out = np.zeros(idx.shape, dtype=np.int64)
    for i in range(model.n):
        for s in np.flatnonzero(valid[i]):
            j = int(idx[i, s])
            out[i, s] = int(np.flatnonzero(valid[j] & (idx[j] == i))[0])
    return out


class OrientationAlignment(Law):
    """Orientation alignment + displacement control (Oh & Ahn 2014), with exchanged state."""

    summary: ClassVar[str] = ("estimates frame orientations from exchanged bearings, then displacement "
                              "control in the estimated frame (2-D)")
    reference: ClassVar[str] = "Oh & Ahn, IEEE TAC 2014"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("shape_gain", 1.0, "positive", "1/s", "k_s, gain of the displacement error"),
        Parameter("orientation_gain", 1.0, "positive", "1/s", "k_o, gain of the orientation estimation"),
    )
    dimensions: ClassVar[tuple[int, ...]] = (2,)
    compass: ClassVar[Compass] = "orientation-agents"
    needs_target: ClassVar[bool] = True

    def exchange_length(self, degree: int, dimension: int) -> int:
        return 2 + 2 * degree

    def tables(self, model: Layout, target: FloatArray | None) -> Tables:
        assert target is not None
        anchors = np.array([int(i) in model.spec.orientation_agent_ids for i in model.ids], dtype=bool)
        step = np.full(model.n, model.spec.run.dt * self.orientation_gain)
        return Tables({"desired": desired_vectors(model, target), "back": back_slots(model)},
                      {"anchor": anchors, "step": step})

    def initial_exchange(self, tables: Tables, lengths: IntArray) -> FloatArray:
        x = np.zeros((lengths.shape[0], int(lengths.max(initial=0))))
        x[:, 0] = 1.0
        return x

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        n, K = valid.shape
        want, back = tables.slots["desired"], tables.slots["back"]
        wr, wi = exchange[:, 0], exchange[:, 1]
        # this tick's bearings (0 where there is none: padded slots, coinciding neighbours)
        norm = np.sqrt(z[..., 0] * z[..., 0] + z[..., 1] * z[..., 1])
        has = (norm > 0.0)[..., None]
        b = np.where(has, z / np.where(has, norm[..., None], 1.0), 0.0)
        # relative orientations r = -b_ij conj(b_ji) from the bearings of the previous tick
        m = min(K, (exchange.shape[1] - 2) // 2)  # slots with a place in the exchange vectors
        prev = np.zeros((n, K, 2))
        prev[:, :m] = exchange[:, 2:2 + 2 * m].reshape(n, m, 2)
        bx, by = prev[..., 0], prev[..., 1]
        cx = np.take_along_axis(neighbour_exchange, (2 + 2 * back)[..., None], axis=-1)[..., 0]
        cy = np.take_along_axis(neighbour_exchange, (3 + 2 * back)[..., None], axis=-1)[..., 0]
        rr = -(bx * cx + by * cy)
        ri = -(by * cx - bx * cy)
        seen = valid & (rr * rr + ri * ri > 0.0)
        jr, ji = neighbour_exchange[..., 0], neighbour_exchange[..., 1]
        dr = np.where(seen, (rr * jr + ri * ji) - wr[:, None], 0.0)  # conj(r) w_j - w_i
        di = np.where(seen, (rr * ji - ri * jr) - wi[:, None], 0.0)
        ar, ai = dr[:, 0], di[:, 0]
        for s in range(1, K):
            ar, ai = ar + dr[:, s], ai + di[:, s]
        step, anchor = tables.agents["step"], tables.agents["anchor"]
        nr = np.where(anchor, wr, wr + step * ar)
        ni = np.where(anchor, wi, wi + step * ai)
        # displacement control in the estimated frame R(arg w)
        size = np.sqrt(wr * wr + wi * wi)
        ok = size > 0.0
        c = np.where(ok, wr / np.where(ok, size, 1.0), 1.0)[:, None]
        s_ = np.where(ok, wi / np.where(ok, size, 1.0), 0.0)[:, None]
        ex = z[..., 0] - (c * want[..., 0] + s_ * want[..., 1])
        ey = z[..., 1] - (c * want[..., 1] - s_ * want[..., 0])
        ux, uy = ex[:, 0], ey[:, 0]
        for s in range(1, K):
            ux, uy = ux + ex[:, s], uy + ey[:, s]
        k = self.shape_gain
        u: FloatArray = np.stack([k * ux, k * uy], axis=-1)
        nxt = np.zeros_like(exchange)
        nxt[:, 0], nxt[:, 1] = nr, ni
        nxt[:, 2:2 + 2 * m] = b[:, :m].reshape(n, 2 * m)
        return u, nxt

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        want, back = tables.slots["desired"], tables.slots["back"]
        wr, wi = exchange[0], exchange[1]
        bearings: list[float] = []
        ar = ai = 0.0
        for s, ((zx, zy), nb) in enumerate(zip(z, neighbour_exchange, strict=True)):
            norm = math.sqrt(zx * zx + zy * zy)
            if norm > 0.0:
                bearings += [zx / norm, zy / norm]
            else:
                bearings += [0.0, 0.0]
            bx, by = exchange[2 + 2 * s], exchange[3 + 2 * s]
            cx, cy = nb[2 + 2 * back[s]], nb[3 + 2 * back[s]]
            rr = -(bx * cx + by * cy)
            ri = -(by * cx - bx * cy)
            if rr * rr + ri * ri > 0.0:
                dr, di = (rr * nb[0] + ri * nb[1]) - wr, (rr * nb[1] - ri * nb[0]) - wi
            else:
                dr, di = 0.0, 0.0
            ar, ai = (dr, di) if s == 0 else (ar + dr, ai + di)
        if tables.agent["anchor"]:
            nr, ni = wr, wi
        else:
            step = tables.agent["step"]
            nr, ni = wr + step * ar, wi + step * ai
        size = math.sqrt(wr * wr + wi * wi)
        c, s_ = (wr / size, wi / size) if size > 0.0 else (1.0, 0.0)
        ux = uy = 0.0
        for s, (zx, zy) in enumerate(z):
            ex = zx - (c * want[s][0] + s_ * want[s][1])
            ey = zy - (c * want[s][1] - s_ * want[s][0])
            ux, uy = (ex, ey) if s == 0 else (ux + ex, uy + ey)
        k = self.shape_gain
        return [k * ux, k * uy], (nr, ni, *bearings)

    def linearisation(self, model: Layout, target: FloatArray) -> Linearisation:
        from scipy.linalg import block_diag

        from formation.theory import graph_laplacian

        L = graph_laplacian(model.edges, model.n)
        anchors = [r for r, i in enumerate(model.ids) if int(i) in model.spec.orientation_agent_ids]
        free = [r for r in range(model.n) if r not in anchors]
        L_theta = L[np.ix_(free, free)] if anchors else L
        ks, ko = self.shape_gain, self.orientation_gain
        F = block_diag(ks * np.kron(L, np.eye(2)), ko * L_theta)
        formula = "k_s (L x I) (positions) and k_o L_theta (estimates" + (", anchors removed)" if anchors else ")")
        return Linearisation(np.asarray(F, dtype=np.float64), 2 + (0 if anchors else 1), formula)
