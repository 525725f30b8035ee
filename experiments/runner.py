"""Running one sweep run on a backend and turning it into a ``results.csv`` row.

- ``batched`` (the default): the reference simulator with many runs on one batch axis
  (:func:`formation.batch.simulate_models`), one job per :class:`RunChunk` of runs that share a
  graph, tick count, law and robot model; the same numbers as ``reference``, so the same rows
  (their ``backend`` cell is ``reference``: :func:`key_backend`).
- ``reference``: :func:`formation.reference.simulate` on :func:`formation.model.compile_model`
  in the process that runs the job (every tick kept; a run that blows up is stopped early).
- ``zenoh``: ``python -m formation run RUN/spec.toml --out RUN/out --no-record --quiet`` as a
  child process (the distributed emulation: router, coordinator, one process per agent), started
  and waited for by the job; each run's router takes a port that is free on the machine the job
  runs on (``formation run`` picks it) unless ``--port-base`` fixes it. Its ``trajectory.npz`` is
  measured exactly like the reference trajectory.

A *job* (:class:`ReferenceJob`, :class:`ZenohJob`) is the picklable callable an engine
(:mod:`experiments.engines`) calls once per run, in the sweep's process or in a Dask worker:
``job(task, stop) -> RunOutcome``, where ``stop`` names the sweep's stop event (or is None).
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
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from experiments.blas import single_threaded_blas
from experiments.measure import BLOWUP_FACTOR, DIVERGED, Measured, blown_up, measure, size_of
from experiments.predict import Predicted
from experiments.results import RunKey, format_cell
from experiments.workers import current_worker, stop_requested, worker_slot
from formation.errors import RunError
from formation.model import FormationModel, compile_model
from formation.outputs import TRAJECTORY
from formation.spec import FormationSpec
from formation.spec_toml import dump_spec
from transport.processes import die_with_parent

FloatArray = NDArray[np.float64]

BACKENDS = ("batched", "reference", "zenoh")


def key_backend(backend: str) -> str:
    """The ``backend`` cell of a run: ``batched`` is the reference simulator, many runs at once,
    with the same numbers, so its rows are ``reference`` rows (byte for byte the same file)."""
    return "reference" if backend == "batched" else backend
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

    @property
    def total_ticks(self) -> int:
        """Ticks of simulation this work holds."""
        return self.spec.run.ticks


@dataclass(frozen=True)
class RunChunk:
    """Runs of the ``batched`` backend that share a batch (:func:`formation.batch.batch_key`):
    one job, one Dask task."""

    tasks: tuple[RunTask, ...]

    @property
    def key(self) -> RunKey:
        """The first run's key (to name the chunk in messages)."""
        return self.tasks[0].key

    @property
    def total_ticks(self) -> int:
        """The chunk's cost in ticks of one reference run (what the local engine is chosen by):
        a batched tick costs about 0.75 of one plus 1/60 per run, and measuring a run about 40."""
        ticks = self.tasks[0].spec.run.ticks
        return int(ticks * (0.75 + len(self.tasks) / 60.0)) + 40 * len(self.tasks)


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: the measured and predicted cells, the wall time (s) of the run and the
    worker that ran it (:func:`experiments.workers.current_worker`)."""

    key: RunKey
    cells: dict[str, str]
    wall_time_s: float
    worker: str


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
    return RunOutcome(task.key, row_cells(measured, task.predicted), time.perf_counter() - start, current_worker())


@dataclass(frozen=True)
class ChunkOutcome:
    """The outcomes of a :class:`RunChunk`; ``note`` says why it ran run by run (None: batched)."""

    outcomes: tuple[RunOutcome, ...]
    note: str | None = None


def run_chunk(chunk: RunChunk) -> ChunkOutcome:
    """The runs of ``chunk`` stacked in one :func:`formation.batch.simulate_models` (the same
    numbers as :func:`run_reference` on each), measured one by one; run by run when they
    cannot batch (the reason is the outcome's note)."""
    from formation.batch import NotBatchableError, simulate_models

    start = time.perf_counter()
    tasks = chunk.tasks
    models = [compile_model(t.spec) for t in tasks]
    limits = np.array([BLOWUP_FACTOR * size_of(m) for m in models])

    def guard(_tick: int, p: FloatArray) -> NDArray[np.bool_]:
        """The reference's blow-up test (:func:`blown_up`) of every run (B, n, d), exactly, on
        the runs a cheap vectorised test with a margin of 2 selects."""
        spread = np.max(np.abs(p - p.mean(axis=1, keepdims=True)), axis=(1, 2))
        out = np.zeros(len(models), dtype=bool)
        for b in np.flatnonzero(~np.isfinite(spread) | (spread > 0.5 * limits)):
            out[b] = blown_up(models[b], np.ascontiguousarray(p[b]))
        return out

    with np.errstate(all="ignore"):
        try:
            traj = simulate_models(models, stride=1, guard=guard, guard_every=GUARD_EVERY)
        except NotBatchableError as err:
            return ChunkOutcome(tuple(run_reference(t) for t in tasks), str(err))
    per_run = (time.perf_counter() - start) / len(tasks)
    outcomes = []
    worker = current_worker()
    for b, (task, model) in enumerate(zip(tasks, models, strict=True)):
        t0 = time.perf_counter()
        if traj.aborted[b]:
            measured = measure_task(task, model, np.zeros(0), np.zeros(0), True)
        else:
            t, p = traj.run(b)
            measured = measure_task(task, model, t, p, False)
        outcomes.append(RunOutcome(task.key, row_cells(measured, task.predicted),
                                   per_run + time.perf_counter() - t0, worker))
    return ChunkOutcome(tuple(outcomes))


_BLAS_LIMITED = [False]


def _limit_blas_once() -> None:
    """Single-threaded OpenBLAS in the process that runs jobs (a cluster's worker may not have
    been started with the variables :func:`single_threaded_blas` sets)."""
    if not _BLAS_LIMITED[0]:
        single_threaded_blas()
        _BLAS_LIMITED[0] = True


@dataclass(frozen=True)
class ReferenceJob:
    """The job of the ``reference`` backend: :func:`run_reference` (``stop`` is not needed: a
    reference run takes well under a second)."""

    short_runs: ClassVar[bool] = True  # a run is CPU-bound, under a second for the paper's specs

    def __call__(self, task: RunTask, stop: str | None = None) -> RunOutcome:
        _limit_blas_once()
        return run_reference(task)


@dataclass(frozen=True)
class BatchedJob:
    """The job of the ``batched`` backend: :func:`run_chunk` on a :class:`RunChunk`."""

    short_runs: ClassVar[bool] = True

    def __call__(self, chunk: RunChunk, stop: str | None = None) -> ChunkOutcome:
        _limit_blas_once()
        return run_chunk(chunk)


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
    """Write the run's spec and start ``formation run`` in its own session.

    The child gets SIGTERM if the thread that starts it dies (:func:`die_with_parent`): the
    thread of :func:`run_zenoh` waits for the child, so that is the death of its process.
    """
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
    where = f"zenoh run {describe(run.task.key)} on {current_worker()}"
    if code != 0:
        raise RunError(f"{where} exited {code}: {_last_line(run.directory / 'stderr.txt')} (kept {run.directory})")
    wall = time.monotonic() - run.started
    model = compile_model(run.task.spec)
    try:
        with np.load(run.out / TRAJECTORY) as data:
            t, p, ids = data["t"], data["p"], data["ids"]
    except (OSError, KeyError, ValueError) as err:
        raise RunError(f"{where}: cannot read {run.out / TRAJECTORY}: {err}") from None
    if not np.array_equal(ids, model.ids) or p.shape[1:] != model.positions0.shape:
        raise RunError(f"{where}: trajectory has ids {ids.tolist()}, expected {model.ids.tolist()}")
    measured = measure_task(run.task, model, t, p, aborted=False)
    shutil.rmtree(run.directory, ignore_errors=True)
    return RunOutcome(run.task.key, row_cells(measured, run.task.predicted), wall, current_worker())


def stop_zenoh(runs: list[ZenohRun], grace_s: float = 25.0, *, hurry: bool = False) -> None:
    """Stop ``formation run`` children: SIGINT (they stop their own processes), then SIGKILL; reap.

    ``formation run`` gives its coordinator up to 15 s to write outputs and asks every one of its
    children to receive SIGTERM if it dies, so killing it does not orphan agents. ``hurry`` (a run
    to discard): SIGINT and SIGTERM, two interrupts, on which ``formation run`` kills its
    processes at once instead of letting the coordinator write outputs.
    """
    for r in runs:
        for signum in (signal.SIGINT, signal.SIGTERM) if hurry else (signal.SIGINT,):
            if r.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    r.proc.send_signal(signum)
    deadline = time.monotonic() + grace_s
    for r in runs:
        try:
            r.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                r.proc.kill()
            r.proc.wait()


#: How often a waiting zenoh job looks at the sweep's stop event (s).
STOP_POLL_S = 0.5


def zenoh_work_dir(preferred: Path) -> Path:
    """Where a zenoh job puts its run directories: ``preferred`` (the sweep's ``DIR/zenoh-runs``)
    when the sweep's directory exists on this machine (the same machine, or a shared file system),
    else ``formation-sweep-runs`` in this machine's temporary directory."""
    if not preferred.parent.is_dir():
        preferred = Path(tempfile.gettempdir()) / "formation-sweep-runs"
    preferred.mkdir(exist_ok=True)
    return preferred


def default_timeout_s(task: RunTask) -> float:
    """The default ``--run-timeout`` of a zenoh run: 120 s + 0.1 s per tick."""
    return 120.0 + 0.1 * task.spec.run.ticks


def _wait_for(run: ZenohRun, stop: str | None) -> Literal["exited", "timed-out", "stopped"]:
    """Wait for the child of ``run`` to exit, its deadline to pass or the sweep to stop."""
    last_check = time.monotonic()
    while True:
        try:
            run.proc.wait(timeout=0.05)
            return "exited"
        except subprocess.TimeoutExpired:
            pass
        now = time.monotonic()
        if now > run.deadline:
            return "timed-out"
        if now - last_check >= STOP_POLL_S:
            last_check = now
            if stop_requested(stop):
                return "stopped"


def _discard(run: ZenohRun) -> None:
    """Stop ``run`` with all its processes and remove its directory (an interrupted run is no result)."""
    stop_zenoh([run], hurry=True)
    shutil.rmtree(run.directory, ignore_errors=True)


def run_zenoh(task: RunTask, work_dir: Path, port: int | None, timeout_s: float, stop: str | None) -> RunOutcome:
    """One distributed run, start to finish: :class:`RunError` if it fails, times out or is stopped.

    Interrupted (Ctrl-C in this process, or the sweep's stop event ``stop``), the run is stopped
    with all its processes and its directory removed; a failed or timed-out run's directory is kept.
    """
    run = start_zenoh(task, zenoh_work_dir(work_dir), port, timeout_s)
    try:
        ending = _wait_for(run, stop)
    except BaseException:  # Ctrl-C in this process
        _discard(run)
        raise
    if ending == "stopped":
        _discard(run)
        raise RunError(f"zenoh run {describe(task.key)}: stopped, the sweep was interrupted")
    if ending == "timed-out":
        stop_zenoh([run])
        raise RunError(f"zenoh run {describe(task.key)} on {current_worker()} timed out after {timeout_s:.0f} s "
                       f"(kept {run.directory})")
    return finish_zenoh(run)


@dataclass(frozen=True)
class ZenohJob:
    """The job of the ``zenoh`` backend: :func:`run_zenoh` with the sweep's settings.

    ``port_base``: the run of the local cluster's worker K uses router port ``port_base + K``
    (None: ``formation run`` picks a free port). ``timeout_s``: None = :func:`default_timeout_s`.
    """

    work_dir: Path
    port_base: int | None = None
    timeout_s: float | None = None
    short_runs: ClassVar[bool] = False  # seconds per run: worth a cluster whatever the sweep's size

    def __call__(self, task: RunTask, stop: str | None = None) -> RunOutcome:
        if stop_requested(stop):  # a run that starts after the sweep was stopped: do not start it
            raise RunError(f"zenoh run {describe(task.key)}: not started, the sweep was interrupted")
        _limit_blas_once()
        port = None if self.port_base is None else self.port_base + worker_slot()
        timeout = default_timeout_s(task) if self.timeout_s is None else self.timeout_s
        return run_zenoh(task, self.work_dir, port, timeout, stop)


def describe(key: RunKey) -> str:
    """A short human-readable name of a run."""
    p = key.point
    parts = [f"noise={p.noise:g}", f"delay={p.delay}", f"loss={p.loss:g}"]
    if p.misalign_deg:
        parts.append(f"misalign={p.misalign_deg:g}deg/{p.misalign_pattern}")
    parts += [f"gain={p.gain:g}", f"dt={p.dt:g}", f"seed={key.seed}"]
    return "[" + " ".join(parts) + "]"
