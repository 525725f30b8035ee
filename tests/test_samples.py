"""Timing samples: exact below the cap, a uniform sample of the whole run above it (protocol/samples.py)."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.summary import percentiles
from protocol import codec
from protocol.samples import Samples, quantile, quantiles


def filled(values: list[float], cap: int = 100_000, seed: int = 0) -> Samples:
    s = Samples(cap=cap, seed=seed)
    for x in values:
        s.push(x)
    return s


def test_below_the_cap_every_value_is_kept_in_order() -> None:
    values = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0]
    s = filled(values)
    assert list(s.values) == values
    assert s.seen == 8
    assert s.peak == 9.0
    for q in (0, 50, 90, 99, 100):  # the percentiles of every value (numpy's linear interpolation)
        assert quantile([s], q) == pytest.approx(float(np.percentile(values, q)))
    assert percentiles(s) == {"median": 3.5, "p99": pytest.approx(float(np.percentile(values, 99))), "max": 9.0,
                              "count": 8}
    assert percentiles(s, also=(90,))["p90"] == pytest.approx(float(np.percentile(values, 90)))


def test_above_the_cap_the_kept_values_are_a_uniform_sample_of_the_whole_run() -> None:
    # Algorithm R keeps each of the n values with probability cap / n, so the kept values of
    # 0, 1, ..., n - 1 have mean (n - 1) / 2 with a standard error of about n / sqrt(12 cap)
    # (0.9 % of n here); keeping the first ones instead would give a mean of cap / 2 (0.25 % of n)
    cap, n = 1000, 20 * 1000
    s = filled([float(x) for x in range(n)], cap=cap)
    kept = np.frombuffer(s.values)
    assert len(kept) == cap
    assert s.seen == n
    assert s.peak == n - 1
    assert len(set(kept.tolist())) == cap  # each value at most once
    assert abs(kept.mean() - (n - 1) / 2) < 5 * n / np.sqrt(12 * cap)
    late = np.count_nonzero(kept >= n - n // 4)  # the last quarter of the run: cap / 4 expected, sd ~14
    assert abs(late - cap / 4) < 5 * np.sqrt(cap * 0.25 * 0.75)


def test_the_largest_value_and_the_count_stay_exact_when_values_are_dropped() -> None:
    s = filled([100.0] + [1.0] * 999, cap=10)
    assert s.seen == 1000
    assert s.peak == 100.0
    assert percentiles(s)["max"] == 100.0
    assert percentiles(s)["count"] == 1000


def test_pooled_series_weigh_each_kept_value_by_the_share_of_the_run_it_stands_for() -> None:
    # the true pool: 9 900 values of 1.0 and 100 of 2.0, so its median is 1.0 and the top 1 % is 2.0;
    # the kept values alone (100 ones, 100 twos) would give a median of 1.5
    ones, twos = filled([1.0] * 9900, cap=100), filled([2.0] * 100)
    assert len(ones.values) == 100
    assert quantile([ones, twos], 50) == 1.0
    assert quantile([ones, twos], 98) == 1.0
    assert quantile([ones, twos], 99.5) == 2.0
    pooled = percentiles(ones, twos)
    assert (pooled["median"], pooled["max"], pooled["count"]) == (1.0, 2.0, 10_000)


@pytest.mark.skipif(int(np.__version__.split(".")[0]) < 2, reason="numpy's percentile takes weights from 2.0 on")
def test_the_weighted_percentile_is_numpys_inverted_cdf_with_weights() -> None:
    # an independent computation of the same definition, on random pools of overflowing series
    rng = np.random.default_rng(1)
    for _ in range(100):
        sizes = rng.integers(2, 200, size=int(rng.integers(1, 4)))
        series = [filled([float(x) for x in rng.exponential(size=int(n)).round(2)], cap=int(rng.integers(1, n)),
                         seed=j) for j, n in enumerate(sizes)]  # (each overflows its cap)
        a = np.concatenate([np.frombuffer(s.values) for s in series])
        w = np.concatenate([np.full(len(s.values), s.seen / len(s.values)) for s in series])
        qs = (0.0, 1.0, 50.0, 90.0, 99.0, 100.0, float(rng.uniform(0, 100)))
        expected = [float(np.percentile(a, q, weights=w, method="inverted_cdf")) for q in qs]
        assert [quantile(series, q) for q in qs] == expected
        assert quantiles(series, qs) == expected  # (all at once, from one sort)


def test_empty_series_give_none() -> None:
    assert quantile([], 50) is None
    assert quantile([Samples()], 50) is None
    assert percentiles(Samples(), Samples()) == {"median": None, "p99": None, "max": None, "count": 0}
    assert percentiles(Samples(), also=(90,))["p90"] is None


def test_a_series_travels_in_the_report_and_comes_back_the_same() -> None:
    s = filled([float(x % 7) for x in range(50)], cap=20)
    stats = {"rounds": 50, **s.report("reading_age_ms"), **Samples().report("truth_latency_ms")}
    report = codec.decode_report(codec.encode(codec.Report(agent=3, pid=1, ppid=1, host="h", rejected=0,
                                                           lost_readings=0, stats=stats)), agent=3)
    back = Samples.from_report(report.stats, "reading_age_ms")
    assert list(back.values) == list(s.values)
    assert back.seen == 50
    assert back.peak == 6.0
    assert percentiles(back) == percentiles(s)
    assert Samples.from_report(report.stats, "truth_latency_ms").seen == 0


@pytest.mark.parametrize(("stats", "seen", "peak"), [
    ({}, 0, None),  # absent
    ({"x": "text"}, 0, None),  # malformed
    ({"x": [2.0, 5.0, 1.0]}, 3, 5.0),  # a report without name_seen / name_max: it held every value
    ({"x": [2.0, 5.0], "x_seen": 1, "x_max": 1.0}, 2, 5.0),  # counts below what it holds are not believed
    ({"x": [2.0, 5.0], "x_seen": True, "x_max": "big"}, 2, 5.0),
])
def test_a_report_series_that_is_absent_or_malformed_is_read_safely(stats: dict[str, object], seen: int,
                                                                     peak: float | None) -> None:
    s = Samples.from_report(stats, "x")
    assert s.seen == seen
    assert (s.peak if s.seen else None) == peak


def test_a_cap_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="cap must be at least 1, got 0"):
        Samples(cap=0)
