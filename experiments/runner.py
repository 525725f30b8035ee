"""Running one sweep run on a backend and turning it into a ``results.csv`` row.

- ``reference``: :func:`formation.reference.simulate` on :func:`formation.model.compile_model`
  in the worker process (every tick kept; a run that blows up is stopped early).
- ``zenoh``: ``python -m formation run RUN/spec.toml --out RUN/out --no-record --quiet`` as a
  child process (the distributed emulation: router, coordinator, one process per agent); its
  ``trajectory.npz`` is measured exactly like the reference trajectory.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from experiments.measure import DIVERGED, Measured, blown_up, measure
from experiments.predict import Predicted
from experiments.results import RunKey, format_cell
from experiments.spec_toml import dump_spec
from formation.children import die_with_parent
from formation.errors import RunError
from formation.model import FormationModel, compile_model
from formation.outputs import TRAJECTORY
from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]

BACKENDS = ("reference", "zenoh")
#: The reference checks for blow-up every this many ticks.
GUARD_EVERY = 10


@dataclass(frozen=True)
class RunTask:
    """One run: its key, its spec (point, seed and duration applied), the aligned target (n, d)
    and the point's predictions."""

    key: RunKey
    spec: FormationSpec
    target: FloatArray
    predicted: Predicted


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: the measured and predicted cells and the wall time (s) of the run."""

    key: RunKey
    cells: dict[str, str]
    wall_time_s: float


def row_cells(measured: Measured, predicted: Predicted) -> dict[str, str]:
    """The measured and predicted cells of a row."""
    m, p = measured, predicted
    values = {
        "converged": m.converged, "stable": m.stable, "diverged": m.diverged,
        "rms_distance_error": m.rms_distance_error, "max_distance_error": m.max_distance_error,
        "orientation_error_deg": m.orientation_error_deg, "drift_speed": m.drift_speed,
        "time_to_1pct": m.time_to_1pct, "measured_rate": m.measured_rate,
        "predicted_rate": p.rate, "predicted_rho": p.rho, "predicted_stable": p.stable,
        "predicted_rms_distance_error": p.rms_distance_error,
        "predicted_orientation_error_deg": p.orientation_error_deg, "predicted_drift_speed": p.drift_speed,
    }
    return {k: format_cell(v) for k, v in values.items()}


def measure_task(task: RunTask, model: FormationModel, t: FloatArray, p: FloatArray, aborted: bool) -> Measured:
    """Measure a finished run of ``task``."""
    point = task.key.point
    if aborted:
        return DIVERGED
    with np.errstate(all="ignore"):
        return measure(model, task.target, t, p, noisy=point.noise > 0.0, misaligned=point.misalign_deg != 0.0)


class _BlowUpError(Exception):
    pass


def run_reference(task: RunTask) -> RunOutcome:
    """Run ``task`` with the reference simulator in this process."""
    from formation.reference import simulate

    start = time.perf_counter()
    model = compile_model(task.spec)

    def guard(_tick: int, positions: FloatArray) -> None:
        if blown_up(model, positions):
            raise _BlowUpError

    with np.errstate(all="ignore"):
        try:
            traj = simulate(model, stride=1, progress=guard, progress_every=GUARD_EVERY)
            t, p, aborted = traj.t, traj.p, False
        except _BlowUpError:
            t = p = np.zeros(0)
            aborted = True
    measured = measure_task(task, model, t, p, aborted)
    return RunOutcome(task.key, row_cells(measured, task.predicted), time.perf_counter() - start)


def init_worker() -> None:
    """Pool worker initialiser: Ctrl-C is the parent's business (it shuts the pool down)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# --------------------------------------------------------------------------- zenoh backend


@dataclass
class ZenohRun:
    """A ``formation run`` child of the sweep."""

    task: RunTask
    directory: Path
    proc: subprocess.Popen[bytes]
    started: float
    deadline: float
    port: int | None

    @property
    def out(self) -> Path:
        return self.directory / "out"


def zenoh_command(spec_path: Path, out: Path, port: int | None) -> list[str]:
    """The command line of one distributed run."""
    cmd = [sys.executable, "-m", "formation", "run", str(spec_path), "--out", str(out), "--no-record", "--quiet"]
    if port is not None:
        cmd += ["--port", str(port)]
    return cmd


def start_zenoh(task: RunTask, work_dir: Path, port: int | None, timeout_s: float) -> ZenohRun:
    """Write the run's spec and start ``formation run`` in its own session (Ctrl-C is forwarded)."""
    directory = Path(tempfile.mkdtemp(prefix="run-", dir=work_dir))
    spec_path = directory / "spec.toml"
    spec_path.write_text(dump_spec(task.spec))
    with open(directory / "stderr.txt", "wb") as err, open(directory / "stdout.txt", "wb") as out:
        proc = subprocess.Popen(zenoh_command(spec_path, directory / "out", port), stdin=subprocess.DEVNULL,
                                stdout=out, stderr=err, start_new_session=True, preexec_fn=die_with_parent)
    now = time.monotonic()
    return ZenohRun(task, directory, proc, now, now + timeout_s, port)


def _last_line(path: Path) -> str:
    try:
        lines = [s for s in path.read_text(errors="replace").splitlines() if s.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


def finish_zenoh(run: ZenohRun) -> RunOutcome:
    """Measure a ``formation run`` that exited 0 and remove its directory; :class:`RunError` otherwise."""
    code = run.proc.returncode
    if code != 0:
        raise RunError(f"zenoh run {describe(run.task.key)} exited {code}: {_last_line(run.directory / 'stderr.txt')} "
                       f"(kept {run.directory})")
    wall = time.monotonic() - run.started
    model = compile_model(run.task.spec)
    try:
        with np.load(run.out / TRAJECTORY) as data:
            t, p, ids = data["t"], data["p"], data["ids"]
    except (OSError, KeyError, ValueError) as err:
        raise RunError(f"zenoh run {describe(run.task.key)}: cannot read {run.out / TRAJECTORY}: {err}") from None
    if not np.array_equal(ids, model.ids) or p.shape[1:] != model.positions0.shape:
        raise RunError(f"zenoh run {describe(run.task.key)}: trajectory has ids {ids.tolist()}, "
                       f"expected {model.ids.tolist()}")
    measured = measure_task(run.task, model, t, p, aborted=False)
    shutil.rmtree(run.directory, ignore_errors=True)
    return RunOutcome(run.task.key, row_cells(measured, run.task.predicted), wall)


def stop_zenoh(runs: list[ZenohRun], grace_s: float = 25.0) -> None:
    """Stop ``formation run`` children: SIGINT (they stop their own processes), then SIGKILL; reap.

    ``formation run`` gives its coordinator up to 15 s to write outputs and asks every one of its
    children to receive SIGTERM if it dies, so killing it does not orphan agents.
    """
    for r in runs:
        if r.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                r.proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for r in runs:
        try:
            r.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                r.proc.kill()
            r.proc.wait()


def describe(key: RunKey) -> str:
    """A short human-readable name of a run."""
    p = key.point
    parts = [f"noise={p.noise:g}", f"delay={p.delay}", f"loss={p.loss:g}"]
    if p.misalign_deg:
        parts.append(f"misalign={p.misalign_deg:g}deg/{p.misalign_pattern}")
    parts += [f"gain={p.gain:g}", f"dt={p.dt:g}", f"seed={key.seed}"]
    return "[" + " ".join(parts) + "]"
