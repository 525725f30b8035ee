"""The xdist workers' port slices (tests/worker_ports.py) are disjoint, lie in the range and cover
it up to the remainder; outside xdist the whole range is used."""

from __future__ import annotations

import pytest

from tests.worker_ports import worker_ports


def test_outside_xdist_the_whole_range(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert worker_ports(17400, 17999) == (17400, 17999)


@pytest.mark.parametrize("count", [2, 3, 7])
def test_the_slices_are_disjoint_and_inside_the_range(monkeypatch: pytest.MonkeyPatch, count: int) -> None:
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(count))
    slices = []
    for index in range(count):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{index}")
        slices.append(worker_ports(17400, 17999))
    ports = [p for low, high in slices for p in range(low, high + 1)]
    assert len(ports) == len(set(ports))
    assert min(ports) == 17400
    assert max(ports) <= 17999
    assert len(ports) == 600 - 600 % count


def test_a_range_too_small_for_the_workers_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "4")
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw1")
    with pytest.raises(ValueError, match="cannot be sliced"):
        worker_ports(100, 102)
