"""``bearing``: bearing-only formation control (Zhao & Zelazo, IEEE TAC 2016).

    u_i = -k sum_j P(g_ij) g*_ij,   g_ij = z_ij / |z_ij|,   P(g) = I - g g^T

with ``g*_ij`` the bearings of the realised target's edges (world frame: every agent needs a
compass). Only directions are used: the centroid is invariant and, in continuous time, so is
the scale ``|p - 1 x c|``; the formation converges (almost globally, for an infinitesimally
bearing-rigid target) to the target with the initial centroid and scale, not to the spec's
distances. A neighbour at zero distance has no bearing and contributes nothing.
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


def unit_rows(v: FloatArray) -> FloatArray:
    """``v / |v|`` along the last axis, 0 where ``|v| = 0``."""
    norm = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    out: FloatArray = np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)
    return out


def scaled_target(target: FloatArray, initial: FloatArray) -> FloatArray:
    """The target moved to the centroid and scaled to the size ``|p - 1 x c|`` of ``initial``:
    where bearing-only control converges (it fixes neither)."""
    c_t, c_0 = target.mean(axis=0), initial.mean(axis=0)
    scale = float(np.linalg.norm(initial - c_0)) / float(np.linalg.norm(target - c_t))
    out: FloatArray = c_0 + scale * (target - c_t)
    return out


def bearing_laplacian(positions: FloatArray, edges: IntArray) -> FloatArray:
    """``B = (H x I)^T diag(P(g_k) / |e_k|) (H x I)`` (dn, dn) at ``positions`` (n, d)."""
    n, d = positions.shape
    B = np.zeros((n, d, n, d))
    for i, j in edges:
        e = positions[j] - positions[i]
        length = float(np.linalg.norm(e))
        g = e / length
        M = (np.eye(d) - np.outer(g, g)) / length
        B[i, :, i, :] += M
        B[j, :, j, :] += M
        B[i, :, j, :] -= M
        B[j, :, i, :] -= M
    return B.reshape(n * d, n * d)



class Bearing(Law):
    """Bearing-only formation control with a gradient-like law (Zhao & Zelazo 2016)."""

    summary: ClassVar[str] = "bearing-only control (Zhao & Zelazo 2016) to the realised target's bearings"
    reference: ClassVar[str] = "Zhao & Zelazo, IEEE TAC 2016"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("shape_gain", 1.0, "positive", "m/s", "k, gain of the bearing error"),
    )
    compass: ClassVar[Compass] = "every-agent"
    needs_target: ClassVar[bool] = True

    def tables(self, model: Layout, target: FloatArray | None) -> Tables:
        assert target is not None
        return Tables({"bearing": unit_rows(desired_vectors(model, target))}, {})

    def batch(self, tables: Tables, z: FloatArray, valid: BoolArray, exchange: FloatArray,
              neighbour_exchange: FloatArray) -> tuple[FloatArray, FloatArray]:
        want = tables.slots["bearing"]
        d = z.shape[-1]
        sq = z[..., 0] * z[..., 0]
        for a in range(1, d):
            sq = sq + z[..., a] * z[..., a]
        norm = np.sqrt(sq)
        seen = norm > 0.0  # padded slots (z = 0) and coinciding neighbours have no bearing
        g = z / np.where(seen, norm, 1.0)[..., None]
        dot = g[..., 0] * want[..., 0]
        for a in range(1, d):
            dot = dot + g[..., a] * want[..., a]
        term = np.where(seen[..., None], g * dot[..., None] - want, 0.0)
        acc = term[..., 0, :]
        for s in range(1, term.shape[-2]):
            acc = acc + term[..., s, :]
        u: FloatArray = self.shape_gain * acc
        return u, exchange

    def agent(self, tables: AgentTables, z: Vectors, exchange: Exchange,
              neighbour_exchange: Sequence[Exchange]) -> tuple[list[float], Exchange]:
        want = tables.slots["bearing"]
        dims = range(len(z[0]))
        acc: list[float] = []
        for s, zs in enumerate(z):
            sq = zs[0] * zs[0]
            for a in dims[1:]:
                sq = sq + zs[a] * zs[a]
            norm = math.sqrt(sq)
            if norm > 0.0:
                g = [zs[a] / norm for a in dims]
                dot = g[0] * want[s][0]
                for a in dims[1:]:
                    dot = dot + g[a] * want[s][a]
                term = [g[a] * dot - want[s][a] for a in dims]
            else:
                term = [0.0 for _ in dims]
            acc = term if s == 0 else [acc[a] + term[a] for a in dims]
        k = self.shape_gain
        return [k * x for x in acc], exchange

    def linearisation(self, model: Layout, target: FloatArray) -> Linearisation:
        F = self.shape_gain * bearing_laplacian(scaled_target(target, model.positions0), model.edges)
        return Linearisation(F, model.d + 1, "k (H x I)^T diag(P(g*_k)/|e_k|) (H x I) at the initial scale")
