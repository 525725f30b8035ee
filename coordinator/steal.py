"""CPU time stolen by a hypervisor: the share of a machine's CPU time it took for other guests.

A virtual machine's CPU is *stolen* while it is ready to run and the host runs someone else;
Linux counts that time in the ``steal`` column of ``/proc/stat`` (``vmstat`` shows it as ``st``).
On a shared 2-core VM it was seen to swing from 0 to 40 % within an hour, and a real-time run's
stale commands with it (docs/distributed.md, Performance), so ``summary.json`` reports it for
the tick loop (``cpu_steal_fraction``) and ``bench/realtime.py`` for each of its runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

PROC_STAT = Path("/proc/stat")


class CpuTime(NamedTuple):
    """All CPUs' time so far, in clock ticks: ``stolen`` of it, and ``total`` (``user`` to ``steal``;
    the guest columns are already counted in ``user``)."""

    stolen: int
    total: int


def parse_cpu_time(text: str) -> CpuTime | None:
    """The aggregate ``cpu`` line of ``/proc/stat`` text; None if there is none, or no ``steal``
    column (kernels before 2.6.11)."""
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            try:
                values = [int(x) for x in fields[1:9]]
            except ValueError:
                return None
            return CpuTime(values[7], sum(values)) if len(values) == 8 else None
    return None


def cpu_time(path: Path = PROC_STAT) -> CpuTime | None:
    """This machine's :class:`CpuTime` now; None where ``/proc/stat`` cannot be read (not Linux)."""
    try:
        return parse_cpu_time(path.read_text())
    except OSError:
        return None


def stolen_since(before: CpuTime | None, after: CpuTime | None = None) -> float | None:
    """The fraction (0..1) of the machine's CPU time stolen between ``before`` and ``after``
    (default: now); None if either is unknown or no time passed."""
    after = cpu_time() if after is None else after
    if before is None or after is None or after.total <= before.total:
        return None
    return min(max((after.stolen - before.stolen) / (after.total - before.total), 0.0), 1.0)
