"""The emulated relative-position sensor: local frame, seeded noise, message loss with hold.

The sensor is emulated hardware: it is allowed to see world-frame data (its own true position
and the neighbour positions it was sent) and turns them into what the controller gets::

    x_j(k) = p_j(k - tau)   if the reading for j is delivered at tick k, else x_j(k - 1)
    z_ij(k) = Q_i (x_j(k) - p_i(k)) + sigma * w_ij(k),   w_ij(k) ~ N(0, I_d)

At ``k = 0`` every reading is delivered (there is no earlier one to hold). The standard normals
``w`` come from ``agent_rng(seed, i, STREAM_NOISE)`` and the loss uniforms ``u`` (lost when
``u < probability``) from ``agent_rng(seed, i, STREAM_LOSS)``; at each tick agent ``i`` draws
``(k, d)`` normals and ``k`` uniforms for its neighbours in ascending id order. Streams are only
consumed when the matching effect is enabled (``sigma > 0``, ``probability > 0``), which changes
nothing since they are independent.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formation.frames import STREAM_LOSS, STREAM_NOISE, agent_rng
from formation.kinematics import world_to_local

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class SensorStreams:
    """The two random streams of one agent with ``k`` neighbours in ``d`` dimensions."""

    def __init__(self, seed: int, agent_id: int, k: int, d: int, sigma: float, loss: float) -> None:
        self.k, self.d, self.sigma, self.loss = k, d, sigma, loss
        self._noise = agent_rng(seed, agent_id, STREAM_NOISE)
        self._loss = agent_rng(seed, agent_id, STREAM_LOSS)

    def draw(self, ticks: int) -> tuple[FloatArray, BoolArray]:
        """Noise (ticks, k, d) in metres (already scaled by sigma) and lost flags (ticks, k).

        Drawing ``T`` ticks at once gives exactly the numbers of ``T`` calls with ``ticks=1``.
        """
        if self.sigma > 0.0:
            noise = self.sigma * self._noise.standard_normal((ticks, self.k, self.d))
        else:
            noise = np.zeros((ticks, self.k, self.d))
        if self.loss > 0.0:
            lost = self._loss.random((ticks, self.k)) < self.loss
        else:
            lost = np.zeros((ticks, self.k), dtype=bool)
        return noise, lost


def hold_readings(held: FloatArray, fresh: FloatArray, delivered: BoolArray) -> FloatArray:
    """Hold-last-value: ``fresh`` (..., k, d) where ``delivered`` (..., k), else ``held``."""
    out: FloatArray = np.where(delivered[..., None], fresh, held)
    return out


def measure(frames: FloatArray, own: FloatArray, readings: FloatArray, noise: FloatArray) -> FloatArray:
    """Relative measurements in the local frame.

    ``frames`` (..., d, d) the agents' ``R_i``; ``own`` (..., d) true own positions; ``readings``
    (..., k, d) world positions of the neighbours as received; ``noise`` (..., k, d), metres.
    Returns ``z`` (..., k, d) = ``R_i^T (readings - own) + noise``.
    """
    out: FloatArray = world_to_local(frames, readings - own[..., None, :]) + noise
    return out


class Sensor:
    """The sensor of one agent process (the reference simulator uses the same functions, batched)."""

    def __init__(self, frame: FloatArray, streams: SensorStreams) -> None:
        self.frame = frame
        self.streams = streams
        self.held: FloatArray | None = None
        self.lost_count = np.zeros(streams.k, dtype=np.int64)

    def sense(self, tick: int, own: FloatArray, fresh: FloatArray, arrived: BoolArray | None = None) -> FloatArray:
        """``z`` (k, d) for tick ``tick`` from ``own`` (d,) and ``fresh`` (k, d) neighbour positions.

        ``arrived`` (k,) marks readings the network really delivered (real-time mode); a reading
        that did not arrive is held like an emulated loss. At tick 0 nothing is held yet, so a
        reading that did not arrive there is an error of the caller.
        """
        noise, lost = self.streams.draw(1)
        delivered = ~lost[0]
        if arrived is not None:
            delivered &= arrived
        if self.held is None or tick == 0:
            delivered = np.ones_like(delivered) if arrived is None else arrived.copy()
            if self.held is None:
                self.held = fresh.copy()
        self.lost_count += ~delivered
        self.held = hold_readings(self.held, fresh, delivered)
        return measure(self.frame, own, self.held, noise[0])
