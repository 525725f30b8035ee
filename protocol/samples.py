"""Timing samples a process keeps for its end-of-run statistics (latencies, ages, waits; ms).

A :class:`Samples` counts every value it is given and keeps the largest exactly; for the
percentiles it keeps at most :data:`MAX_SAMPLES` of them, a uniform random sample of the whole
run (reservoir sampling, Vitter's Algorithm R), as float64 in an ``array("d")``: 8 bytes a value
instead of the 32 of a list of Python floats, so a long run's samples hold 0.8 MB per statistic
at most (a list's 3.2 MB was most of an agent's memory growth in a 30-minute real-time run,
``bench/soak.py``).

Earlier builds kept the *first* :data:`MAX_SAMPLES` values: the coordinator's command latencies
of a 20-agent real-time run at dt = 0.01 s (20 a tick) then described its first 50 s only.
Below the cap nothing changes: every value is kept, in order, and the percentiles are those of
all of them. Above it, each kept value stands for ``seen / len(values)`` of the run's values;
:func:`quantiles` weighs them so when it pools series of different lengths (every agent's truth
latencies with the coordinator's command latencies).

On the wire (an agent's end-of-run report, ``docs/protocol.md``) a series ``name`` is three
statistics: ``name`` (the kept values), ``name_seen`` (how many were given) and ``name_max``.
"""

from __future__ import annotations

import math
import random
from array import array
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Cap on the number of timing values kept per statistic.
MAX_SAMPLES = 100_000


class Samples:
    """One timing statistic of a run: :attr:`seen` values given, :attr:`peak` the largest of them
    (-inf before the first), :attr:`values` the kept ones (all of them while ``seen <= cap``)."""

    __slots__ = ("_random", "cap", "peak", "seen", "values")

    def __init__(self, cap: int = MAX_SAMPLES, seed: int = 0) -> None:
        if cap < 1:
            raise ValueError(f"Samples: cap must be at least 1, got {cap}")
        self.cap = cap
        self.values: array[float] = array("d")
        self.seen = 0
        self.peak = -math.inf
        self._random = random.Random(seed).random  # (a fixed seed: the same values keep the same sample)

    def push(self, x: float) -> None:
        """Count ``x``; keep it while there is room, else in place of a random kept value with
        probability ``cap / seen`` (Algorithm R: every value of the run is kept with that probability)."""
        self.seen += 1
        if x > self.peak:
            self.peak = x
        values = self.values
        if len(values) < self.cap:
            values.append(x)
        else:
            slot = int(self._random() * self.seen)
            if slot < self.cap:
                values[slot] = x

    def report(self, name: str) -> dict[str, Any]:
        """The series as the report's statistics ``name``, ``name_seen`` and ``name_max``."""
        return {name: self.values.tolist(), f"{name}_seen": self.seen,
                f"{name}_max": self.peak if self.seen else None}

    @classmethod
    def from_report(cls, stats: Mapping[str, Any], name: str) -> Samples:
        """The series ``name`` of a report's statistics (empty if absent or malformed; a report
        without ``name_seen`` and ``name_max`` holds every value)."""
        values, seen, peak = stats.get(name), stats.get(f"{name}_seen"), stats.get(f"{name}_max")
        out = cls()
        if not isinstance(values, list) or not values:
            return out
        out.values = array("d", (float(x) for x in values))
        out.seen = len(values)
        out.peak = max(out.values)
        if isinstance(seen, int) and not isinstance(seen, bool) and seen > len(values):
            out.seen = seen
        if isinstance(peak, int | float) and not isinstance(peak, bool) and peak >= out.peak:
            out.peak = float(peak)
        return out


def quantiles(series: Sequence[Samples], qs: Sequence[float]) -> list[float] | None:
    """The ``qs``-th percentiles (0..100) of the values of every series pooled, None if there are none
    (the pool is gathered, and sorted when weighted, once for all of ``qs``).

    While every series kept all its values these are ``numpy.percentile`` of them (linear
    interpolation); otherwise each kept value weighs ``seen / len(values)`` of its series, and a
    percentile is that of the weighted values: the smallest value whose cumulative weight reaches
    ``q`` % of the whole (numpy's ``method="inverted_cdf"`` with ``weights``).
    """
    kept = [s for s in series if len(s.values)]
    if not kept:
        return None
    a = np.concatenate([np.frombuffer(s.values, dtype=np.float64) for s in kept])
    if all(s.seen == len(s.values) for s in kept):
        return [float(x) for x in np.percentile(a, list(qs))]
    w = np.concatenate([np.full(len(s.values), s.seen / len(s.values)) for s in kept])
    order = np.argsort(a, kind="stable")  # (by hand: numpy's percentile takes weights from 2.0 on only)
    ranked, cumulative = a[order], np.cumsum(w[order])
    at = np.searchsorted(cumulative, np.asarray(qs, dtype=np.float64) / 100.0 * cumulative[-1], side="left")
    return [float(ranked[min(int(i), len(a) - 1)]) for i in at]


def quantile(series: Sequence[Samples], q: float) -> float | None:
    """The ``q``-th percentile of the pooled series (:func:`quantiles` of one ``q``)."""
    found = quantiles(series, (q,))
    return None if found is None else found[0]
