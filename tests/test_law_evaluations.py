"""The two evaluations of the control law and of the measurement agree to the last bit.

:func:`formation.control.control_command` and :func:`formation.sensing.measure` take numpy
arrays (a batch of agents: the reference simulator) or one agent's plain floats (the agent
process). Both accumulate every sum explicitly in index order, so they must return exactly the
same numbers, padding slots of the batch included. The inputs are random (no exact zeros), in 2-D
and 3-D, where a different summation order would show up as a last-bit difference.
"""

from __future__ import annotations

import numpy as np
import pytest

from formation.control import control_command
from formation.frames import random_rotation
from formation.kinematics import integrate
from formation.sensing import Sensor, SensorStreams, hold_readings, measure


def padded_batch(rng: np.random.Generator, degrees: list[int], d: int) -> dict[str, np.ndarray]:
    """A batch of agents with ``degrees[i]`` real slots each, padded like the reference's slot tables."""
    n, k_max = len(degrees), max(degrees)
    valid = np.zeros((n, k_max), dtype=bool)
    for i, k in enumerate(degrees):
        valid[i, :k] = True
    z = np.where(valid[..., None], rng.normal(scale=3.0, size=(n, k_max, d)), 0.0)
    distance_sq = np.where(valid, rng.uniform(0.5, 20.0, size=(n, k_max)), 0.0)
    desired = np.where(valid[..., None], rng.normal(size=(n, k_max, d)), 0.0)
    oriented = valid & (rng.random((n, k_max)) < 0.4)
    return {"valid": valid, "z": z, "distance_sq": distance_sq, "desired": desired, "oriented": oriented}


@pytest.mark.parametrize("d", [2, 3])
def test_the_law_on_floats_is_bit_identical_to_the_batched_law(d: int) -> None:
    rng = np.random.default_rng(20261215 + d)
    degrees = [int(x) for x in rng.integers(1, 7, size=40)]
    b = padded_batch(rng, degrees, d)
    batched = control_command(b["z"], b["distance_sq"], b["desired"], b["oriented"], 0.7, 1.3)
    for i, k in enumerate(degrees):
        one = control_command(b["z"][i, :k].tolist(), b["distance_sq"][i, :k].tolist(), b["desired"][i, :k].tolist(),
                              b["oriented"][i, :k].tolist(), 0.7, 1.3)
        assert isinstance(one, list)
        assert one == batched[i].tolist(), f"agent {i} (k = {k}): {one} != {batched[i].tolist()}"


def test_the_law_on_floats_matches_the_formula() -> None:
    """An independent check of the float path: u = ks sum_j e_j z_j + ko sum_{oriented} (z_j - desired_j)."""
    z = [[1.0, 2.0], [-3.0, 0.5], [0.25, -1.0]]
    dsq, desired, oriented = [4.0, 1.0, 2.0], [[0.5, 0.5], [9.0, 9.0], [1.0, -2.0]], [True, False, True]
    ks, ko = 2.0, 0.5
    e = [zx * zx + zy * zy - dd for (zx, zy), dd in zip(z, dsq, strict=True)]  # 1, 8.25, -0.9375
    shape = [sum(ej * zj[a] for ej, zj in zip(e, z, strict=True)) for a in range(2)]
    orient = [sum(zj[a] - dj[a] for zj, dj, o in zip(z, desired, oriented, strict=True) if o) for a in range(2)]
    expected = [ks * shape[a] + ko * orient[a] for a in range(2)]
    assert control_command(z, dsq, desired, oriented, ks, ko) == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize("d", [2, 3])
def test_measurement_on_floats_is_bit_identical_to_the_batched_measurement(d: int) -> None:
    rng = np.random.default_rng(7 + d)
    n, k = 25, 4
    frames = np.stack([random_rotation(d, rng) for _ in range(n)])
    own = rng.normal(scale=5.0, size=(n, d))
    readings = rng.normal(scale=5.0, size=(n, k, d))
    noise = rng.normal(scale=0.01, size=(n, k, d))
    batched = measure(frames, own, readings, noise)
    for i in range(n):
        one = measure(frames[i].tolist(), own[i].tolist(), readings[i].tolist(), noise[i].tolist())
        assert one == batched[i].tolist()


def test_the_float_sensor_holds_lost_readings_like_the_batched_functions() -> None:
    """Sensor (floats) against hold_readings + measure (arrays) over 300 ticks with noise and loss."""
    rng = np.random.default_rng(3)
    k, d = 3, 2
    frame = random_rotation(d, rng)
    sensor = Sensor(frame, SensorStreams(11, 4, k, d, 0.05, 0.3))
    streams = SensorStreams(11, 4, k, d, 0.05, 0.3)  # the same seeds: the same draws
    noise, lost = streams.draw(300)
    held = None
    lost_total = 0
    for t in range(300):
        own = rng.normal(size=d)
        fresh = rng.normal(size=(k, d))
        delivered = ~lost[t] if t > 0 else np.ones(k, dtype=bool)
        held = fresh.copy() if held is None else hold_readings(held, fresh, delivered)
        lost_total += int(np.count_nonzero(~delivered))
        z = sensor.sense(t, own.tolist(), [tuple(row) for row in fresh.tolist()])
        assert z == measure(frame, own, held, noise[t]).tolist()
        assert sensor.delivered == delivered.tolist()
    assert sensor.lost_total == lost_total == sum(sensor.lost_count)
    assert 0.2 < lost_total / (299 * k) < 0.4  # loss probability 0.3


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize(("max_speed", "with_frozen"), [(None, False), (0.8, False), (None, True), (0.8, True)])
def test_integration_on_floats_is_bit_identical_to_the_batched_integration(d: int, max_speed: float | None,
                                                                           with_frozen: bool) -> None:
    rng = np.random.default_rng(100 * d + int(with_frozen))
    n = 30
    frames = np.stack([random_rotation(d, rng) for _ in range(n)])
    p = rng.normal(scale=10.0, size=(n, d))
    u = rng.normal(scale=1.0, size=(n, d))
    frozen = rng.random(n) < 0.3 if with_frozen else None
    batched = integrate(p, u, frames, 0.01, max_speed, frozen)
    floats = integrate(p.tolist(), u.tolist(), frames.tolist(), 0.01, max_speed,
                       None if frozen is None else frozen.tolist())
    assert floats == batched.tolist()
    if max_speed is not None:  # the saturation did act on some agents (the test is not vacuous)
        speeds = np.linalg.norm(batched - p, axis=1) / 0.01
        assert np.isclose(speeds, max_speed).sum() >= 5
    if frozen is not None:
        assert (batched[frozen] == p[frozen]).all()
