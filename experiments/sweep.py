"""A sweep: every point of the grid for every seed, in parallel, resumable (``formation sweep``).

Order of work: the spec is analysed once (its aligned target is what every run is measured
against), every point is turned into a validated spec before anything runs, runs already in
``DIR/results.csv`` are skipped, the predictions are computed once per point, then the runs go:
``reference`` in a :class:`~concurrent.futures.ProcessPoolExecutor` (spawn context; with
``jobs = 1`` in this process), ``zenoh`` as up to ``jobs`` concurrent ``formation run`` children.
Every finished run is appended to the results at once. Ctrl-C (or SIGTERM) stops the work: the
reference pool finishes the runs it is in (each well under a second) and those are kept; Zenoh
runs are interrupted and discarded; the results file is rewritten sorted either way and the
command exits 130.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import shutil
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import numpy as np
from numpy.typing import NDArray

from experiments.grid import Axes, Point, apply_point
from experiments.predict import Predicted, predict
from experiments.results import Key, ResultStore, RunKey
from experiments.runner import (
    RunOutcome,
    RunTask,
    ZenohRun,
    describe,
    finish_zenoh,
    init_worker,
    run_reference,
    start_zenoh,
    stop_zenoh,
)
from formation.errors import RunError
from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]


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
    port_base: int | None = None  # zenoh: concurrent run k uses router port port_base + k
    run_timeout_s: float | None = None  # zenoh: per-run limit; None = 120 s + 0.1 s per tick


@dataclass(frozen=True)
class SweepResult:
    """What one invocation did: runs in the grid, already present, run now; elapsed seconds."""

    total: int
    skipped: int
    ran: int
    elapsed_s: float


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
            key = RunKey(config.backend, point, duration, seed)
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
    """Treat SIGTERM like Ctrl-C while the sweep runs (so children are stopped, results kept)."""
    def handler(_signum: int, _frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_sweep(config: SweepConfig, advance: Callable[[int, int], None] | None = None) -> SweepResult:
    """Run what is missing of the sweep into ``config.out``; ``advance(done, total)`` after each run."""
    start = time.perf_counter()
    with ResultStore(config.out, config.spec) as store, _sigterm_as_interrupt():
        tasks, total = build_tasks(config, store.done)
        skipped = total - len(tasks)
        finished = [skipped]

        def record(outcome: RunOutcome) -> None:
            store.add(outcome.key, outcome.cells, outcome.wall_time_s)
            finished[0] += 1
            if advance is not None:
                advance(finished[0], total)

        if advance is not None:
            advance(skipped, total)
        if config.backend == "reference":
            _run_reference(tasks, config.jobs, record)
        else:
            _run_zenoh(tasks, config, record)
    return SweepResult(total, skipped, finished[0] - skipped, time.perf_counter() - start)


def _run_reference(tasks: list[RunTask], jobs: int, record: Callable[[RunOutcome], None]) -> None:
    if not tasks:
        return
    if jobs == 1:
        for task in tasks:
            record(run_reference(task))
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=context, initializer=init_worker)
    futures: list[Future[RunOutcome]] = []
    recorded: set[int] = set()
    try:
        futures = [pool.submit(run_reference, task) for task in tasks]
        for future in as_completed(futures):
            record(future.result())
            recorded.add(id(future))
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)  # the runs in progress finish (< 1 s each)
        for future in futures:
            if id(future) not in recorded and future.done() and not future.cancelled() and future.exception() is None:
                record(future.result())
        raise
    finally:
        pool.shutdown(wait=True)


def _run_zenoh(tasks: list[RunTask], config: SweepConfig, record: Callable[[RunOutcome], None]) -> None:
    """Up to ``jobs`` concurrent ``formation run`` children, polled from this (the main) thread."""
    work = config.out / "zenoh-runs"
    work.mkdir(exist_ok=True)
    queue = deque(tasks)
    ports: deque[int | None] = deque(
        [config.port_base + k for k in range(config.jobs)] if config.port_base is not None else [None] * config.jobs)
    running: list[ZenohRun] = []
    failures: list[str] = []
    try:
        while queue or running:
            while queue and ports:
                task = queue.popleft()
                ticks = task.spec.run.ticks
                timeout = config.run_timeout_s if config.run_timeout_s is not None else 120.0 + 0.1 * ticks
                running.append(start_zenoh(task, work, ports.popleft(), timeout))
            for run in list(running):
                if run.proc.poll() is None and time.monotonic() > run.deadline:
                    stop_zenoh([run])
                    failures.append(f"zenoh run {describe(run.task.key)} timed out after "
                                    f"{run.deadline - run.started:.0f} s (kept {run.directory})")
                    running.remove(run)
                    ports.append(run.port)
                    continue
                if run.proc.poll() is None:
                    continue
                running.remove(run)
                ports.append(run.port)
                try:
                    record(finish_zenoh(run))
                except RunError as err:
                    failures.append(str(err))
            time.sleep(0.05)
    except BaseException:
        stop_zenoh(running)
        for run in running:  # interrupted: nothing to keep
            shutil.rmtree(run.directory, ignore_errors=True)
        raise
    finally:
        with contextlib.suppress(OSError):
            work.rmdir()  # only if empty: failed runs are kept there
    if failures:
        more = f" ({len(failures) - 1} more)" if len(failures) > 1 else ""
        raise RunError(f"{len(failures)} of {len(tasks)} zenoh runs failed; first: {failures[0]}{more}")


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
