"""``coordinator.steal``: the CPU time a hypervisor stole, from ``/proc/stat`` text and from this machine."""

from __future__ import annotations

from pathlib import Path

import pytest

from coordinator.steal import CpuTime, cpu_time, parse_cpu_time, stolen_since

#: A /proc/stat of a 2-CPU VM (its first lines): user nice system idle iowait irq softirq steal guest guest_nice.
STAT = """cpu  805703 34945 177025 709881 4287 0 17902 83403 0 0
cpu0 402851 17472 88512 354940 2143 0 8951 41701 0 0
cpu1 402852 17473 88513 354941 2144 0 8951 41702 0 0
intr 123456 0 0
procs_running 3
"""


def test_the_aggregate_line_gives_steal_and_the_total_up_to_steal() -> None:
    # by hand: 805703 + 34945 + 177025 + 709881 + 4287 + 0 + 17902 + 83403 (guest is inside user)
    assert parse_cpu_time(STAT) == CpuTime(stolen=83403, total=1833146)


def test_the_stolen_fraction_between_two_readings() -> None:
    before, after = CpuTime(100, 1000), CpuTime(130, 1200)
    assert stolen_since(before, after) == pytest.approx(30 / 200)
    assert stolen_since(before, before) is None  # no time passed
    assert stolen_since(None, after) is None


@pytest.mark.parametrize("text", ["", "intr 1 2 3\n", "cpu  1 2 3 4 5 6 7\n", "cpu  1 2 3 x 5 6 7 8\n"])
def test_text_without_a_usable_cpu_line_is_unknown(text: str) -> None:
    assert parse_cpu_time(text) is None


def test_a_machine_without_proc_stat_is_unknown(tmp_path: Path) -> None:
    assert cpu_time(tmp_path / "no-such-file") is None
    assert stolen_since(cpu_time(tmp_path / "no-such-file")) is None


def test_this_machine_counts_time_forward() -> None:
    first = cpu_time()
    assert first is not None, "the tests run on Linux"
    assert 0 <= first.stolen <= first.total
    later = cpu_time()
    assert later is not None
    assert later.total >= first.total
