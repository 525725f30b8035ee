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

from collections.abc import Sequence
from typing import overload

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


def gather_readings(values: FloatArray, index: NDArray[np.int64], rows: NDArray[np.int64] | None = None) -> FloatArray:
    """``values[index]`` ((N, w) -> (N, K, w)), or ``values[rows, index]`` ((H, N, w) -> (N, K, w)):
    an exact copy in Fortran (component-major) order, one component at a time. The simulators keep
    their per-agent arrays in that order: the laws' slot and coordinate slices are then contiguous,
    and the same operations on the same numbers run 3-5 times faster on a long agent axis."""
    out = np.empty(index.shape + (values.shape[-1],), order="F")
    for a in range(values.shape[-1]):
        out[..., a] = values[index, a] if rows is None else values[rows, index, a]
    return out


def hold_readings(held: FloatArray, fresh: FloatArray, delivered: BoolArray) -> FloatArray:
    """Hold-last-value: ``fresh`` (..., k, d) where ``delivered`` (..., k), else ``held``."""
    out: FloatArray = np.where(delivered[..., None], fresh, held)
    return out


#: One agent's k vectors of d floats (k rows).
Vectors = Sequence[Sequence[float]]


@overload
def measure(frames: FloatArray, own: FloatArray, readings: FloatArray, noise: FloatArray) -> FloatArray: ...


@overload
def measure(frames: Vectors, own: Sequence[float], readings: Vectors, noise: Vectors) -> list[list[float]]: ...


def measure(frames: FloatArray | Vectors, own: FloatArray | Sequence[float], readings: FloatArray | Vectors,
            noise: FloatArray | Vectors) -> FloatArray | list[list[float]]:
    """Relative measurements in the local frame.

    ``frames`` (..., d, d) the agents' ``R_i``; ``own`` (..., d) true own positions; ``readings``
    (..., k, d) world positions of the neighbours as received; ``noise`` (..., k, d), metres.
    Returns ``z`` (..., k, d) = ``R_i^T (readings - own) + noise``.

    With ``frames`` a numpy array, the arguments are arrays (any batch). Otherwise they are one
    agent's plain floats (``frames`` d rows of d, ``own`` d, ``readings`` and ``noise`` k rows
    of d) and the result is k lists of d floats, computed with the same operations in the same
    order as :func:`formation.kinematics.world_to_local` (so bit for bit the same numbers).
    """
    if isinstance(frames, np.ndarray):
        rel = np.asarray(readings) - np.asarray(own)[..., None, :]
        out: FloatArray = world_to_local(frames, rel) + noise
        return out
    rows = frames
    if len(own) == 2:  # the common case, unrolled: (x - p) . R[:, a] summed over b in order, + noise
        (px, py), ((r00, r01), (r10, r11)) = own, rows
        return [[(x - px) * r00 + (y - py) * r10 + wx, (x - px) * r01 + (y - py) * r11 + wy]
                for (x, y), (wx, wy) in zip(readings, noise, strict=True)]
    dims = range(len(own))
    z = []
    for x, w in zip(readings, noise, strict=True):
        v = [x[b] - own[b] for b in dims]
        acc = [v[0] * rows[0][a] for a in dims]
        for b in dims[1:]:
            acc = [acc[a] + v[b] * rows[b][a] for a in dims]
        z.append([acc[a] + w[a] for a in dims])
    return z


#: Ticks of random numbers a :class:`Sensor` draws at once (the same numbers as one draw per tick).
DRAW_BLOCK = 256


class Sensor:
    """The sensor of one agent process, on plain floats (the reference simulator uses the same
    functions, batched on arrays; both give the same numbers to the last bit).

    ``lost_count`` (k,) counts the readings of each neighbour slot that were not delivered
    (emulated loss, or not arrived in real time), ``lost_total`` is their sum, and ``delivered``
    (k,) says which readings of the last tick were delivered (the others were held). ``rows`` is
    the agent's true frame ``R_i`` (d rows of d floats) the readings are expressed in; a robot whose
    frame turns with its heading (:mod:`formation.dynamics`) sets it every tick.
    """

    def __init__(self, frame: FloatArray, streams: SensorStreams) -> None:
        k, d = streams.k, streams.d
        self.streams = streams
        self.rows: list[list[float]] = frame.tolist()  # R_i (d, d), the agent's true frame
        self.held: list[Sequence[float]] | None = None
        self.held_exchange: list[tuple[float, ...]] | None = None
        self.lost_count = [0] * k
        self.lost_total = 0
        self.delivered = [True] * k
        self._all = [True] * k
        self._noise: list[list[list[float]]] = [[[0.0] * d for _ in range(k)]]
        self._delivered: list[list[bool]] = [self._all]
        self._complete = [True]
        self._random = streams.sigma > 0.0 or streams.loss > 0.0
        self._next = DRAW_BLOCK if self._random else 0

    def _draw(self) -> tuple[list[list[float]], list[bool], bool]:
        """This tick's noise (k rows of d, m), delivered flags (k,) and whether all are delivered."""
        if not self._random:
            return self._noise[0], self._all, True
        b = self._next
        if b == DRAW_BLOCK:
            noise, lost = self.streams.draw(DRAW_BLOCK)
            self._noise = noise.tolist()
            self._delivered = (~lost).tolist()
            self._complete = [all(row) for row in self._delivered]
            b = 0
        self._next = b + 1
        return self._noise[b], self._delivered[b], self._complete[b]

    def sense(self, tick: int, own: Sequence[float], fresh: Sequence[Sequence[float]],
              arrived: Sequence[bool] | None = None) -> list[list[float]]:
        """``z`` (k rows of d floats, m) for tick ``tick`` from ``own`` (d,) and ``fresh`` (k, d)
        neighbour positions (world frame, m).

        ``arrived`` (k,) marks readings the network really delivered (``None``: all of them); a
        reading that did not arrive is held like an emulated loss. At tick 0 nothing is held yet,
        so a reading that did not arrive there is an error of the caller.
        """
        if not self._random and arrived is None and self.held is not None:
            # no noise, no loss and every reading in: the common case, on a short path (the same numbers)
            self.held = list(fresh)
            self.delivered = self._all
            return measure(self.rows, own, self.held, self._noise[0])
        noise, delivered, complete = self._draw()
        if self.held is None or tick == 0:  # nothing to hold yet: no emulated loss
            delivered, complete = self._all, True
            if self.held is None:
                self.held = list(fresh)
        if arrived is not None:
            delivered = [ok and came for ok, came in zip(delivered, arrived, strict=True)]
            complete = complete and all(arrived)
        if complete:
            self.held = list(fresh)
        else:
            self.held = [x if ok else h for x, h, ok in zip(fresh, self.held, delivered, strict=True)]
            for s, ok in enumerate(delivered):
                if not ok:
                    self.lost_count[s] += 1
                    self.lost_total += 1
        self.delivered = delivered
        return measure(self.rows, own, self.held, noise)

    def hold_exchange(self, fresh: Sequence[tuple[float, ...]]) -> list[tuple[float, ...]]:
        """The neighbours' exchange vectors (slot order) as the law receives them this tick.

        ``fresh`` are the vectors that came with this tick's readings (the one of a reading that
        did not arrive is ignored); call right after :meth:`sense` of the same tick: a reading and
        its exchange travel in one message, so a reading that was held holds its exchange too.
        """
        if self.held_exchange is None or all(self.delivered):
            self.held_exchange = list(fresh)
        else:
            self.held_exchange = [x if ok else h for x, h, ok in zip(fresh, self.held_exchange, self.delivered,
                                                                     strict=True)]
        return self.held_exchange
