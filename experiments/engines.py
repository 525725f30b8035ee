"""Where a sweep's runs execute: this process, or a Dask cluster (``formation sweep --jobs N
[--scheduler ADDRESS]``).

Every engine has one interface: :meth:`Engine.outcomes` takes the runs and a job (a picklable
callable ``job(task, stop) -> RunOutcome``, :mod:`experiments.runner`) and yields each run's
:class:`~experiments.runner.RunOutcome`, or a :class:`RunFailure`, as the runs finish, in any
order. The sweep records what it yields (one code path for the results whatever the engine).

- :class:`InlineEngine` (``--jobs 1`` and no scheduler): the runs one after the other in this
  process.
- :class:`DaskEngine`: one Dask task per job (a run, or a chunk of batched runs), on a
  ``LocalCluster`` of ``--jobs`` single-threaded worker processes started for the sweep, or on the running cluster whose
  scheduler is at ``--scheduler`` / ``DASK_SCHEDULER_ADDRESS``. Task keys carry a token of the
  sweep, so two sweeps on one cluster never share a result.
- :class:`PoolEngine`: a ``ProcessPoolExecutor`` (spawn) of ``--jobs`` processes, the sweep's
  engine before Dask. It starts about 0.6 s sooner than a local cluster (``bench/sweep.py``), so
  :class:`LocalEngine`, the default without a scheduler, gives it the small reference sweeps
  (:data:`POOL_MAX_TICKS_PER_WORKER`) and the local cluster everything else.

Faults (Dask): a worker that dies during a run has its runs rescheduled on another worker (Dask's
own retry; a run whose workers all died, ``distributed.scheduler.allowed-failures`` + 1 of them,
is a failure); a scheduler that cannot be reached within :data:`CONNECT_TIMEOUT_S`, or that goes
away during the sweep, is a :class:`RunError` (exit 4) and the runs recorded so far stay. When
the sweep stops early (Ctrl-C, a lost scheduler), :meth:`DaskEngine.close` sets the sweep's stop
event (zenoh jobs stop their runs, :func:`experiments.workers.stop_requested`), cancels what is
left and shuts the local cluster down; its workers die with this process in any case (Dask ties
them to their parent). In the pool a dead worker breaks the pool: a :class:`RunError` (exit 4),
the finished runs kept (the pool only gets sweeps of a few seconds per worker).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from experiments.results import RunKey
from experiments.runner import RunOutcome, RunTask, describe
from formation.errors import RunError, UsageError, stderr_line
from transport.processes import die_with_parent

#: The environment variable Dask itself reads for a scheduler's address.
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
#: How long to try to reach a scheduler before giving up (s): a reachable one answers in
#: milliseconds; Dask retries a refused connection until this passes.
CONNECT_TIMEOUT_S = 5.0
#: How long closing the client and the local cluster may take (s).
CLOSE_TIMEOUT_S = 10.0
#: How long a stopped sweep waits for its zenoh runs to stop their processes (s): they notice the
#: stop event within :data:`experiments.runner.STOP_POLL_S` and give ``formation run`` up to 25 s.
STOP_WAIT_S = 30.0
#: The preload module of the local cluster's workers (its ``dask_setup`` ignores Ctrl-C).
WORKER_PRELOAD = "experiments.workers"
#: A local sweep of short runs (a job with ``short_runs``) with at most this many ticks to run
#: per worker goes to the process pool: about 12 s of reference runs per worker (~40 us per
#: tick, measurement included), against which the local cluster's 0.6 s longer start is 5 %.
POOL_MAX_TICKS_PER_WORKER = 300_000

Job = Callable[[RunTask, str | None], RunOutcome]


@dataclass(frozen=True)
class RunFailure:
    """A run that did not give a result (the zenoh backend's failed or timed-out runs)."""

    key: RunKey
    message: str


class Engine:
    """What runs a sweep's tasks (see the module docstring); a context manager: :meth:`open` on
    entry, :meth:`close` on exit, whatever happened."""

    def open(self) -> None:
        """Acquire what the engine needs up front (fails before the sweep touches its directory)."""

    def stop(self) -> None:
        """Stop whatever still runs (nothing after a complete :meth:`outcomes`)."""

    def close(self) -> None:
        """:meth:`stop`, and release everything."""
        self.stop()

    def outcomes(self, tasks: Sequence[RunTask], job: Job) -> Iterator[RunOutcome | RunFailure]:
        """Run every task; yield each outcome or failure as it finishes."""
        raise NotImplementedError

    def drain(self) -> Iterator[RunOutcome]:
        """After an interrupt of :meth:`outcomes`: stop the runs, then yield those that finished
        but were not yielded yet (so that nothing finished is lost)."""
        return iter(())

    def describe(self) -> str:
        """Where the runs went, for the final line and the report (``"in this process"``, ...)."""
        raise NotImplementedError

    def __enter__(self) -> Engine:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class InlineEngine(Engine):
    """The runs one after the other in this process (``--jobs 1``)."""

    def outcomes(self, tasks: Sequence[RunTask], job: Job) -> Iterator[RunOutcome | RunFailure]:
        for task in tasks:
            try:
                yield job(task, None)
            except RunError as err:
                yield RunFailure(task.key, str(err))

    def describe(self) -> str:
        return "in this process"


def quiet_dask_logging() -> None:
    """Keep Dask's log lines off the terminal: every fault the sweep handles becomes its own
    one-line message (Dask logs a lost scheduler as tracebacks, at ERROR). The variable, set
    before Dask is imported, also reaches the local cluster's worker processes; Dask gives some
    loggers their own level (``distributed.client``), so each is set here too."""
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "critical")
    import distributed  # noqa: F401 - configures its loggers on import

    for name in [n for n in logging.root.manager.loggerDict if n == "distributed" or n.startswith("distributed.")]:
        logging.getLogger(name).setLevel(logging.CRITICAL)


def check_address(address: str) -> str:
    """``address`` if Dask can parse it as a scheduler's ``[SCHEME://]HOST:PORT``; :class:`UsageError`
    otherwise (an unknown scheme, no port, ...)."""
    quiet_dask_logging()
    from distributed.comm.addressing import get_address_host_port, normalize_address

    try:
        get_address_host_port(normalize_address(address))
    except ValueError as err:
        raise UsageError(f"--scheduler: expected a Dask scheduler address like tcp://HOST:8786, "
                         f"got {address!r} ({err})") from None
    return address


class DaskEngine(Engine):
    """The runs as Dask tasks on a local cluster of ``jobs`` workers (``address`` None) or on the
    cluster whose scheduler is at ``address``. Use as a context manager; :meth:`open` connects
    (a local cluster is started on the first :meth:`outcomes` instead, when the runs are known)."""

    def __init__(self, address: str | None, jobs: int, *, quiet: bool = False) -> None:
        self.address = address
        self.jobs = jobs
        self.quiet = quiet
        self.token = uuid.uuid4().hex[:12]
        self.stop_event = f"formation-sweep-stop-{self.token}"
        self._client: Any = None
        self._cluster: Any = None
        self._futures: list[Any] = []
        self._yielded: set[str] = set()
        self._runs_watch_stop = False
        self._lost = False
        self._workers_started = 0

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Connect to the scheduler at ``address`` (:class:`RunError` if it cannot be reached)."""
        if self.address is None or self._client is not None:
            return
        quiet_dask_logging()
        from distributed import Client

        try:
            self._client = Client(self.address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as err:
            raise RunError(f"--scheduler: cannot reach the Dask scheduler at {self.address} within "
                           f"{CONNECT_TIMEOUT_S:g} s ({err})") from None
        if not self.quiet and not self._client.scheduler_info().get("workers"):
            stderr_line(f"formation sweep: the Dask scheduler at {self.address} has no workers yet; the runs "
                        "wait for them")

    def _start_local(self, workers: int) -> None:
        quiet_dask_logging()
        from distributed import Client, LocalCluster

        self._cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
            silence_logs=logging.CRITICAL, preload=[WORKER_PRELOAD])
        self._workers_started = workers
        self._client = Client(self._cluster, set_as_default=False)

    def stop(self) -> None:
        """Stop what is still running: the stop event is set; runs of a job without ``short_runs``
        (zenoh) watch it, so they are waited for, up to :data:`STOP_WAIT_S`, until they have
        stopped their processes (on whichever machine); then everything left is cancelled."""
        client = self._client
        pending = [f for f in self._futures if not f.done()]
        if client is None or not pending or self._lost:
            return
        from distributed import Event, wait

        with contextlib.suppress(Exception):  # the scheduler is gone meanwhile: nothing to stop there
            Event(self.stop_event, client=client).set()
            if self._runs_watch_stop:  # until each has ended (results and errors alike)
                with client.as_current():
                    wait(pending, timeout=STOP_WAIT_S)
            client.cancel(pending)

    def close(self) -> None:
        """:meth:`stop`, then close the client and the local cluster."""
        self.stop()
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if client is not None:
            with contextlib.suppress(Exception):  # a lost scheduler: nothing to close cleanly
                client.close(timeout=CLOSE_TIMEOUT_S)
        if cluster is not None:
            cluster.close(timeout=CLOSE_TIMEOUT_S)
        self._futures = []

    # ------------------------------------------------------------------ running

    def outcomes(self, tasks: Sequence[RunTask], job: Job) -> Iterator[RunOutcome | RunFailure]:
        if not tasks:
            return
        if self._client is None:
            if self.address is None:
                self._start_local(min(self.jobs, len(tasks)))
            else:
                self.open()
        from distributed import as_completed

        self._runs_watch_stop = not getattr(job, "short_runs", False)
        keys = [f"formation-run-{self.token}-{k}" for k in range(len(tasks))]
        by_key = dict(zip(keys, tasks, strict=True))
        try:
            self._futures = self._client.map(job, tasks, key=keys, stop=self.stop_event, pure=False)
            for future in as_completed(self._futures, loop=self._client.loop):
                self._yielded.add(future.key)
                yield self._outcome(future, by_key[future.key])
        except (OSError, TimeoutError) as err:  # the comm to the scheduler (CommClosedError is an OSError)
            raise self._lost_error(err) from None

    def drain(self) -> Iterator[RunOutcome]:
        """The runs that finished but were not yielded (fetched within :data:`CLOSE_TIMEOUT_S`); the
        others are stopped by :meth:`close`."""
        done = [f for f in self._futures if f.key not in self._yielded and f.status == "finished"]
        if not done or self._lost or self._client is None:
            return
        self._yielded.update(f.key for f in done)
        with contextlib.suppress(Exception):  # whatever cannot be fetched now is simply not kept
            outcomes: list[RunOutcome] = self._client.gather(done, errors="skip", timeout=CLOSE_TIMEOUT_S)
            yield from outcomes

    def _outcome(self, future: Any, task: RunTask) -> RunOutcome | RunFailure:
        from distributed import KilledWorker

        try:
            outcome: RunOutcome = future.result()
            return outcome
        except RunError as err:
            return RunFailure(task.key, str(err))
        except KilledWorker:
            return RunFailure(task.key, f"run {describe(task.key)}: every worker that ran it died; Dask gave up "
                                        "(distributed.scheduler.allowed-failures)")
        except Exception as err:
            if future.status == "error":  # the run itself raised: a bug, with its traceback
                raise
            raise self._lost_error(err) from None  # cancelled by Dask or not fetched: the scheduler is gone

    def _lost_error(self, err: BaseException) -> RunError:
        self._lost = True
        where = f"at {self.address}" if self.address is not None else "of the local cluster"
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        return RunError(f"lost the connection to the Dask scheduler {where} ({reason}); the runs that finished "
                        "are kept")

    def describe(self) -> str:
        if self.address is None:
            n = self._workers_started or self.jobs
            return f"on a local Dask cluster of {n} worker{'s' if n != 1 else ''}"
        return f"on the Dask cluster at {self.address}"


def _init_pool_process() -> None:
    """Pool worker initialiser: Ctrl-C is the parent's business (it shuts the pool down), and the
    process dies with the sweep (killed outright, the sweep cannot shut the pool down; the pool's
    processes would otherwise wait for work forever)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()


class PoolEngine(Engine):
    """The runs in a ``ProcessPoolExecutor`` (spawn context) of ``jobs`` processes.

    Interrupted, the pool finishes the runs it is in (short ones: see :class:`LocalEngine`) and
    those are yielded no more; a worker that dies breaks the pool (:class:`RunError`)."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self._pool: ProcessPoolExecutor | None = None
        self._futures: list[Future[RunOutcome]] = []
        self._yielded: set[Future[RunOutcome]] = set()

    def outcomes(self, tasks: Sequence[RunTask], job: Job) -> Iterator[RunOutcome | RunFailure]:
        if not tasks:
            return
        context = multiprocessing.get_context("spawn")
        self._pool = ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)), mp_context=context,
                                         initializer=_init_pool_process)
        self._futures = [self._pool.submit(job, task, None) for task in tasks]
        by_future = dict(zip(self._futures, tasks, strict=True))
        try:
            for future in as_completed(self._futures):
                self._yielded.add(future)
                try:
                    yield future.result()
                except RunError as err:
                    yield RunFailure(by_future[future].key, str(err))
        except BrokenProcessPool:
            raise RunError("a worker process of the sweep's pool died; the runs that finished are kept (run the "
                           "command again to do the rest)") from None

    def drain(self) -> Iterator[RunOutcome]:
        """Let the runs in progress finish (short ones), cancel the rest; yield what finished."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        for future in self._futures:
            if future not in self._yielded and future.done() and not future.cancelled() and future.exception() is None:
                self._yielded.add(future)
                yield future.result()

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def describe(self) -> str:
        return f"in a pool of {self.jobs} local processes"


class LocalEngine(Engine):
    """This machine's default for ``--jobs`` > 1: the process pool for a small sweep of short runs
    (at most :data:`POOL_MAX_TICKS_PER_WORKER` ticks per worker), a local Dask cluster otherwise."""

    def __init__(self, jobs: int, *, quiet: bool = False) -> None:
        self.jobs = jobs
        self.quiet = quiet
        self.chosen: Engine | None = None

    def outcomes(self, tasks: Sequence[RunTask], job: Job) -> Iterator[RunOutcome | RunFailure]:
        if not tasks:
            return
        workers = min(self.jobs, len(tasks))
        small = sum(t.total_ticks for t in tasks) <= POOL_MAX_TICKS_PER_WORKER * workers
        if getattr(job, "short_runs", False) and small:
            self.chosen = PoolEngine(self.jobs)
        else:
            self.chosen = DaskEngine(None, self.jobs, quiet=self.quiet)
        yield from self.chosen.outcomes(tasks, job)

    def drain(self) -> Iterator[RunOutcome]:
        if self.chosen is not None:
            yield from self.chosen.drain()

    def stop(self) -> None:
        if self.chosen is not None:
            self.chosen.stop()

    def close(self) -> None:
        if self.chosen is not None:
            self.chosen.close()

    def describe(self) -> str:
        if self.chosen is None:
            return "on this machine"
        return self.chosen.describe()


def open_engine(address: str | None, jobs: int, *, quiet: bool = False) -> Engine:
    """The engine for ``--scheduler`` / ``--jobs``: the Dask cluster at a scheduler address, this
    process for ``--jobs 1`` (nothing to distribute, no process to start), else
    :class:`LocalEngine`."""
    if address is not None:
        return DaskEngine(address, jobs, quiet=quiet)
    if jobs == 1:
        return InlineEngine()
    return LocalEngine(jobs, quiet=quiet)
