"""What the coordinator writes: the trajectory as the run goes, and the end.

The kept rows go to ``trajectory.stream`` (:mod:`formation.trajectory_stream`, append-only) every
:data:`FLUSH_S` through a :class:`TrajectoryWriter`, so the coordinator holds a bounded buffer of
rows whatever the run's length, and a crash keeps everything up to the last append (a SIGKILL
loses well under 0.5 s of the run). Tick 0 is written before its truths are put, also as
``trajectory.npz``, so that file exists from the start. At the end the stream becomes
``trajectory.npz`` (the same file as ever) in bounded memory and is removed; after a crash
:func:`formation.trajectory_stream.salvage` does that (``formation run``, ``formation view`` and
``formation plot`` call it). ``summary.json`` and the exit code: :func:`finish`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.summary import run_summary
from formation.analysis import Analysis
from formation.errors import AgentLostError, RunError, stderr_line
from formation.metrics import distance_errors
from formation.outputs import TRAJECTORY, read_summary, write_summary, write_trajectory
from formation.trajectory_stream import STREAM, StreamWriter, to_npz
from protocol.coordinator import CoordinatorCore

#: Seconds between appends of the kept rows to ``trajectory.stream`` during a run.
FLUSH_S = 0.25


class TrajectoryWriter:
    """The run's trajectory on disk: :meth:`tick0` (the callback that starts the run, the
    shell's lock held), :meth:`flush` (the main thread, every :data:`FLUSH_S`), :meth:`finish`
    (the end). Appends keep the rows' order: :meth:`flush` does nothing before :meth:`tick0`,
    which appends under the lock the first rows it takes."""

    def __init__(self, core: CoordinatorCore, out_dir: Path) -> None:
        self.core, self.out_dir = core, out_dir
        self.stream: StreamWriter | None = None

    def _state(self, s: Any) -> dict[str, Any]:
        return self.core.model.robot.dynamics.state_outputs(s)

    def _append(self, t: Any, p: Any, s: Any) -> None:
        assert self.stream is not None
        self.stream.append({"t": t, "p": p, **self._state(s)})

    def tick0(self) -> None:
        """Tick 0 (and the rows before it): ``trajectory.stream`` created, and ``trajectory.npz``
        written, before any truth is put. Call with the shell's lock held."""
        core = self.core
        t, p, s = core.trajectory.take()
        shapes = {"t": (), "p": (core.n, core.d),
                  **{k: v.shape[1:] for k, v in self._state(np.zeros((0, core.n, core.robot.width))).items()}}
        self.stream = StreamWriter(self.out_dir / STREAM, core.model.ids, shapes)
        self._append(t, p, s)
        write_trajectory(self.out_dir, t, p, core.model.ids, self._state(s))

    def flush(self, lock: Any) -> None:
        """Append the rows kept since the last append (taken under ``lock``, the shell's)."""
        with lock:
            if self.stream is None:
                return
            rows = self.core.trajectory.take()
        self._append(*rows)

    def finish(self, lock: Any) -> None:
        """The last rows appended, ``trajectory.npz`` written from the stream, the stream removed."""
        if self.stream is None:
            return
        self.flush(lock)
        self.stream.close()
        to_npz(self.out_dir / STREAM, self.out_dir / TRAJECTORY)
        (self.out_dir / STREAM).unlink(missing_ok=True)


def finish(core: CoordinatorCore, analysis: Analysis, run_id: str, out_dir: Path, wall_s: float | None,
           profile: dict[str, float], quiet: bool, cpu_steal: float | None = None) -> int:
    """Write ``summary.json`` (after the last checkpoint), print the summary table, and turn how
    the run ended into the exit code (0, or the interrupt's) or the error the CLI reports.
    ``wall_s`` None: the run stopped before tick 0, and nothing is written. ``cpu_steal``: the
    fraction of this host's CPU time a hypervisor stole during the tick loop (:mod:`coordinator.steal`)."""
    if wall_s is None:
        assert core.stop is not None
        if core.stop.status == "interrupted":
            stderr_line(f"formation: {core.stop.message}; no outputs written")
            return core.stop.exit_code
        raise RunError(core.stop.message)
    with np.load(out_dir / TRAJECTORY) as f:  # (read back: the coordinator keeps no trajectory)
        t, p = f["t"], f["p"]
    summary = run_summary(core, analysis, run_id, wall_s, profile, cpu_steal, trajectory=(t, p))
    del t, p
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
        stderr_line(f"formation: {stop.message}; outputs written to {out_dir}")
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
