"""Watching a run's processes from outside: their roles, CPU, run-queue wait and the runnable count.

Shared by the benchmark scripts (``bench/flood.py``, ``bench/soak.py``, ``bench/recording_overhead.py``):
:func:`descendants` of a process, the :func:`role` of one from its command line (a process forked
by ``formation agents`` is named ``agent-N``), and :class:`Watch`, which samples a run while it goes.
"""

from __future__ import annotations

import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any

from transport.processes import descendants as descendants  # (re-exported for the other benchmarks)

HZ = os.sysconf("SC_CLK_TCK")


def role(pid: int) -> str | None:
    """``router``, ``coordinator``, ``recorder`` or ``agent`` (None: another process)."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        name = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return None
    if name.startswith("agent-"):  # forked by `formation agents`: the parent's command line
        return "agent"
    if b"agents" in args:  # that parent itself
        return None
    for piece in (b"router", b"coordinator", b"recorder"):
        if piece in args:
            return piece.decode()
    return "agent" if b"agent" in args or b"--id" in args else None


def cpu_and_wait(pid: int) -> tuple[float, float]:
    """(CPU s, run-queue wait s) of a process so far."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rfind(")") + 2:].split()
        cpu = (int(fields[11]) + int(fields[12])) / HZ
        wait = sum(int(Path(f"/proc/{pid}/task/{t}/schedstat").read_text().split()[1])
                   for t in os.listdir(f"/proc/{pid}/task")) * 1e-9
    except (OSError, IndexError):
        return 0.0, 0.0
    return cpu, wait


def procs_running() -> int:
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("procs_running"):
            return int(line.split()[1])
    return 0


#: Watch: the run's processes are read every this many 20 ms samples of the runnable count. Reading
#: every thread of every process every 20 ms cost this watcher 1.97 ms of CPU per tick of a 10-agent
#: run (0.31 ms now), taken from the run it watched; the bare pattern, not watched, had it to itself.
PROCESS_EVERY = 25


class Watch:
    """Samples the children of ``pid``: the runnable count every 20 ms, each process's CPU and
    run-queue wait every 0.5 s (:data:`PROCESS_EVERY`).

    The rates are taken over the middle half of the run's wall time, so start-up (interpreter,
    imports, session, discovery: about 0.3 s of CPU per process) and the end are left out. Counted
    in, as this script did before, they added about 0.2 ms per tick to each agent of a 1 000-tick
    run.
    """

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.samples: dict[int, list[tuple[float, float, float]]] = {}  # pid -> (time, cpu s, wait s)
        self.roles: dict[int, str] = {}
        self.running: list[tuple[float, int]] = []
        self.own_cpu_rate = 0.0  # this watcher's own CPU, s per s
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        turn = 0
        started, cpu0 = time.monotonic(), time.thread_time()
        while not self.done.wait(0.02):
            self.own_cpu_rate = (time.thread_time() - cpu0) / max(time.monotonic() - started, 1e-9)
            now = time.monotonic()
            self.running.append((now, procs_running()))
            turn += 1
            if turn % PROCESS_EVERY:
                continue
            for pid in descendants(self.pid):
                r = self.roles.get(pid) or role(pid)
                if r is not None:
                    self.roles[pid] = r
                    cpu, wait = cpu_and_wait(pid)
                    self.samples.setdefault(pid, []).append((now, cpu, wait))

    def stop(self) -> dict[str, Any]:
        """CPU per role and the summed run-queue wait, in s per s of wall time over the middle half
        (``cpu_rate``, ``runqueue_wait_rate``), and each role's CPU s over the processes' lives (``cpu_s``)."""
        self.done.set()
        self.thread.join()
        cpu_s: dict[str, float] = {}
        for pid, series in self.samples.items():
            cpu_s[self.roles[pid]] = cpu_s.get(self.roles[pid], 0.0) + series[-1][1]
        times = [t for series in self.samples.values() for t, _, _ in series]
        if not times:
            return {"cpu_rate": {}, "count": {}, "runqueue_wait_rate": 0.0, "procs_running_mean": 0.0,
                    "procs_running_max": 0, "cpu_s": cpu_s, "watch_cpu_rate": self.own_cpu_rate}
        first, last = min(times), max(times)
        lo, hi = first + 0.25 * (last - first), first + 0.75 * (last - first)
        cpu_rate: dict[str, float] = {}
        count: dict[str, int] = {}
        wait_rate = 0.0
        for pid, series in self.samples.items():
            mid = [x for x in series if lo <= x[0] <= hi]
            if len(mid) < 2 or mid[-1][0] <= mid[0][0]:
                continue
            span = mid[-1][0] - mid[0][0]
            r = self.roles[pid]
            cpu_rate[r] = cpu_rate.get(r, 0.0) + (mid[-1][1] - mid[0][1]) / span
            count[r] = count.get(r, 0) + 1
            wait_rate += (mid[-1][2] - mid[0][2]) / span
        running = [n for t, n in self.running if lo <= t <= hi] or [0]
        return {"cpu_rate": cpu_rate, "count": count, "runqueue_wait_rate": wait_rate,
                "procs_running_mean": statistics.mean(running), "procs_running_max": max(running), "cpu_s": cpu_s,
                "watch_cpu_rate": self.own_cpu_rate}
