"""What the coordinator writes: ``trajectory.npz`` checkpoints during the run, and the end.

``trajectory.npz`` is written by :func:`write_checkpoint` (the kept states so far, and the current
one when the run stopped between kept ticks): during the run by a :class:`CheckpointWriter`
thread, so the main thread, which keeps the real-time integration instants, never waits for a
file whose size grows with the run; at the end once more. ``summary.json`` and the exit code:
:func:`finish`.
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.summary import run_summary
from formation.analysis import Analysis
from formation.errors import AgentLostError, RunError
from formation.metrics import distance_errors
from formation.outputs import read_summary, write_summary, write_trajectory
from protocol.coordinator import CoordinatorCore


def checkpoint_rows(core: CoordinatorCore) -> tuple[Any, ...]:
    """What :func:`write_checkpoint` writes (take it under the shell's lock: the callbacks go on
    appending): times (m,) s, positions (m, n, d) m, states (m, n, S), views of rows that never
    change again (no copy), and the current tick, position and state."""
    t, p, s = core.trajectory.views()
    return t, p, s, core.k, core.p, core.s


def write_checkpoint(core: CoordinatorCore, out_dir: Path, rows: tuple[Any, ...]) -> None:
    """``out_dir/trajectory.npz`` from :func:`checkpoint_rows` (atomically: a reader sees the
    previous checkpoint or this one)."""
    t, traj, state, k, p, s = rows
    if t[-1] != k * core.dt:  # stopped between kept ticks: keep the current state too
        t = np.append(t, k * core.dt)
        traj = np.concatenate([traj, np.array(p)[None]], axis=0)
        state = np.concatenate([state, np.array(s).reshape(1, core.n, -1)], axis=0)
    write_trajectory(out_dir, t, traj, core.model.ids, core.spec.robot.state_outputs(state))


class CheckpointWriter:
    """A thread that writes the latest :meth:`submit`-ted checkpoint (an older one not yet written
    is skipped); :meth:`close` waits for the one in progress."""

    def __init__(self, core: CoordinatorCore, out_dir: Path) -> None:
        self.core, self.out_dir = core, out_dir
        self._next: tuple[Any, ...] | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name="checkpoint", daemon=True)
        self._thread.start()

    def submit(self, rows: tuple[Any, ...]) -> None:
        with self._cond:
            self._next = rows
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._next is None and not self._closed:
                    self._cond.wait()
                rows, self._next = self._next, None
            if rows is None:
                return
            write_checkpoint(self.core, self.out_dir, rows)

    def close(self) -> None:
        """Write what was submitted, and stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join()


def finish(core: CoordinatorCore, analysis: Analysis, run_id: str, out_dir: Path, wall_s: float | None,
           profile: dict[str, float], quiet: bool, cpu_steal: float | None = None) -> int:
    """Write ``summary.json`` (after the last checkpoint), print the summary table, and turn how
    the run ended into the exit code (0, or the interrupt's) or the error the CLI reports.
    ``wall_s`` None: the run stopped before tick 0, and nothing is written. ``cpu_steal``: the
    fraction of this host's CPU time a hypervisor stole during the tick loop (:mod:`coordinator.steal`)."""
    if wall_s is None:
        assert core.stop is not None
        if core.stop.status == "interrupted":
            print(f"formation: {core.stop.message}; no outputs written", file=sys.stderr)
            return core.stop.exit_code
        raise RunError(core.stop.message)
    summary = run_summary(core, analysis, run_id, wall_s, profile, cpu_steal)
    write_summary(out_dir, summary)
    if not quiet:
        from formation.commands import print_summary

        print_summary(summary, out_dir)
    stop = core.stop
    if stop is None:
        return 0
    if stop.status == "agent-lost":
        raise AgentLostError(stop.message)
    if stop.status == "interrupted":
        print(f"formation: {stop.message}; outputs written to {out_dir}", file=sys.stderr)
        return stop.exit_code
    raise RunError(stop.message)


def verdict_line(out_dir: Path, run_id: str) -> str | None:
    """``summary.json``'s ``timing.realtime_verdict`` when that summary is of run ``run_id``, in
    real time, and says real time was not held; None otherwise (no summary, lockstep, held)."""
    try:
        summary = read_summary(out_dir)
    except (OSError, ValueError):
        return None
    timing = summary.get("timing")
    if summary.get("run_id") != run_id or summary.get("mode") != "realtime" or not isinstance(timing, dict):
        return None
    if timing.get("realtime_held", True):
        return None
    return str(timing.get("realtime_verdict"))


def worst_distance_error(core: CoordinatorCore) -> float:
    """``max |e_k|`` (m) of the current state (the progress bar's figure)."""
    return float(np.max(np.abs(distance_errors(core.model, np.array(core.p)))))


def process_age_s() -> float:
    """Seconds since this process started (Linux ``/proc``; 0 where that cannot be read): the
    coordinator's clock starts with the process, so ``startup_s`` and ``--wait-agents`` count the
    interpreter's and the spec's own start-up too."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: start time, clock ticks since boot
        return max(0.0, float(Path("/proc/uptime").read_text().split()[0]) - started)
    except (OSError, ValueError, IndexError):
        return 0.0
