"""A sweep: every point of the grid for every seed, in parallel, resumable (``formation sweep``).

Order of work: the spec is analysed once (its aligned target is what every run is measured
against), every point is turned into a validated spec before anything runs, runs already in
``DIR/results.csv`` are skipped, the predictions are computed once per point, then the runs go to
the engine (:mod:`experiments.engines`: this process for ``--jobs 1``, else a Dask cluster, local
or at ``--scheduler``) with the backend's job (:mod:`experiments.runner`). Every outcome the engine
yields, in whatever order the runs finish, is appended to the results at once: one code path for
the results whatever the engine. Ctrl-C (or SIGTERM) stops the work: the runs that finished are
kept, the others are cancelled (zenoh runs in progress are stopped and discarded), the results
file is rewritten sorted and the command exits 130 (143 after a SIGTERM). A scheduler that goes away is the same with
exit 4.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from experiments.engines import Engine, Job, RunFailure
from experiments.grid import Axes, Point, apply_point
from experiments.predict import Predicted, predict
from experiments.results import Key, ResultStore, RunKey
from experiments.runner import (
    BatchedJob,
    ChunkOutcome,
    ReferenceJob,
    RunChunk,
    RunOutcome,
    RunTask,
    ZenohJob,
    key_backend,
)
from formation.errors import RunError, raise_terminated, stderr_line
from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]

#: Where zenoh runs keep their directories, under the sweep's (failed runs stay there).
ZENOH_RUNS = "zenoh-runs"


@dataclass(frozen=True)
class SweepConfig:
    """Everything ``formation sweep`` was asked to do."""

    spec: FormationSpec
    target: FloatArray  # (n, d) aligned target of the spec
    axes: Axes
    seeds: tuple[int, ...]
    duration: float | None  # s; None = the spec's
    backend: str
    jobs: int
    out: Path
    quiet: bool = False
    port_base: int | None = None  # zenoh: the local cluster's worker k uses router port port_base + k
    run_timeout_s: float | None = None  # zenoh: per-run limit; None = 120 s + 0.1 s per tick


@dataclass(frozen=True)
class SweepResult:
    """What one invocation did: runs in the grid, already present, run now; elapsed seconds; the
    workers that ran them (:func:`experiments.workers.current_worker`, sorted)."""

    total: int
    skipped: int
    ran: int
    elapsed_s: float
    workers: tuple[str, ...] = ()


def check_points(config: SweepConfig) -> dict[Point, FormationSpec]:
    """The spec of every point (first seed); :class:`UsageError` for a point that is not a valid run."""
    return {point: apply_point(config.spec, point, config.seeds[0], config.duration) for point in config.axes.points()}


def build_tasks(config: SweepConfig, done: set[Key]) -> tuple[list[RunTask], int]:
    """The runs still to do (and how many runs the grid has)."""
    specs = check_points(config)
    points = list(specs)
    duration = config.spec.run.duration if config.duration is None else config.duration
    pending: list[tuple[RunKey, Point]] = []
    for point in points:
        for seed in config.seeds:
            key = RunKey(key_backend(config.backend), point, duration, seed)
            if key.as_tuple() not in done:
                pending.append((key, point))
    predictions: dict[Point, Predicted] = {}
    tasks = []
    for key, point in pending:
        if point not in predictions:
            predictions[point] = predict(specs[point], config.target)
        spec = apply_point(config.spec, point, key.seed, config.duration)
        tasks.append(RunTask(key, spec, config.target, predictions[point]))
    return tasks, len(points) * len(config.seeds)


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM like Ctrl-C while the sweep runs (so children are stopped, results kept); the
    command then exits 143, not 130 (:class:`~formation.errors.Terminated`)."""
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


#: Bytes of trajectory a chunk of the batched backend keeps (every tick of every run, as the
#: reference does): with the random numbers drawn ahead, a chunk stays within ~0.2 GB per worker.
CHUNK_BYTES = 128 * 2**20


def make_chunks(tasks: list[RunTask], workers: int) -> list[RunChunk]:
    """The runs of the batched backend in chunks: runs that may share a batch
    (:func:`formation.batch.batch_key`) in the order given, split so that a chunk's trajectory
    fits :data:`CHUNK_BYTES` and a group gives every worker a chunk."""
    from formation.batch import batch_key

    groups: dict[tuple[object, ...], list[RunTask]] = {}
    for task in tasks:
        groups.setdefault(batch_key(task.spec), []).append(task)
    chunks = []
    for group in groups.values():
        spec = group[0].spec
        per_run = (spec.run.ticks + 1) * len(spec.agents) * spec.dimension * 8
        size = max(1, min(CHUNK_BYTES // per_run, -(-len(group) // max(workers, 1))))
        chunks += [RunChunk(tuple(group[i: i + size])) for i in range(0, len(group), size)]
    return chunks


def job_of(config: SweepConfig) -> Job:
    """The backend's job (what one run, or one chunk of runs, is) with the sweep's settings."""
    if config.backend == "batched":
        return BatchedJob()  # type: ignore[return-value]
    if config.backend == "reference":
        return ReferenceJob()
    return ZenohJob(work_dir=(config.out / ZENOH_RUNS).resolve(), port_base=config.port_base,
                    timeout_s=config.run_timeout_s)


def run_sweep(config: SweepConfig, engine: Engine, advance: Callable[[int, int], None] | None = None) -> SweepResult:
    """Run what is missing of the sweep into ``config.out`` on ``engine``; ``advance(done, total)``
    after each run. :class:`RunError` (after the rest has run) when runs failed."""
    start = time.perf_counter()
    failures: list[str] = []
    workers: set[str] = set()
    with ResultStore(config.out, config.spec) as store, _sigterm_as_interrupt():
        tasks, total = build_tasks(config, store.done)
        skipped = total - len(tasks)
        finished = skipped
        if advance is not None:
            advance(skipped, total)

        notes: set[str] = set()

        def record(item: RunOutcome | ChunkOutcome | RunFailure) -> None:
            nonlocal finished
            if isinstance(item, RunFailure):
                failures.append(item.message)
                return
            if isinstance(item, ChunkOutcome):
                if item.note is not None and item.note not in notes and not config.quiet:
                    notes.add(item.note)
                    stderr_line(f"formation sweep: runs that cannot batch ({item.note}) run one by one")
                for outcome in item.outcomes:
                    record(outcome)
                return
            store.add(item.key, item.cells, item.wall_time_s, item.worker)
            workers.add(item.worker)
            finished += 1
            if advance is not None:
                advance(finished, total)

        try:
            work: list[RunTask] | list[RunChunk] = tasks
            if config.backend == "batched":
                work = make_chunks(tasks, config.jobs)
            for item in engine.outcomes(work, job_of(config)):  # type: ignore[arg-type]
                record(item)
        except KeyboardInterrupt:
            for outcome in engine.drain():  # runs that finished meanwhile are kept
                record(outcome)
            raise
        finally:
            engine.stop()  # nothing of this sweep runs on after it (stopped zenoh runs remove their directories)
            with contextlib.suppress(OSError):
                (config.out / ZENOH_RUNS).rmdir()  # only if empty: failed zenoh runs are kept there
    if failures:
        more = f" ({len(failures) - 1} more)" if len(failures) > 1 else ""
        raise RunError(f"{len(failures)} of {len(tasks)} {config.backend} runs failed; first: {failures[0]}{more}")
    return SweepResult(total, skipped, finished - skipped, time.perf_counter() - start, tuple(sorted(workers)))


def progress_bar(label: str, enabled: bool) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    """A rich progress bar on stderr: ``(advance(done, total), close())``; no-ops when disabled."""
    if not enabled or not sys.stderr.isatty():
        return (lambda _done, _total: None), (lambda: None)
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True), transient=True)
    progress.start()
    task_id = progress.add_task(label, total=None)

    def advance(done: int, total: int) -> None:
        progress.update(task_id, completed=done, total=total)

    return advance, progress.stop
