"""``formation sweep``: robustness sweeps over noise, delay, loss, compass error, gain and dt."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formation.errors import UsageError

if TYPE_CHECKING:
    from experiments.engines import Engine

_EPILOG = (
    "Axes take comma-separated values; an axis not given keeps the spec's value (gain factor 1, no compass "
    "error). The grid is their cartesian product, run for seeds S..S+N-1 (S = the spec's run.seed). "
    "Re-running a command skips the runs already in DIR/results.csv, whichever machine or cluster ran them; "
    "several commands may add to one DIR (same spec), and the report covers every row. Without a scheduler the "
    "runs go to a local Dask cluster of --jobs worker processes, or a process pool for a small sweep "
    "(--jobs 1: this process). See docs/sweeps.md."
)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sweep", help="run a parameter sweep (noise, delay, loss, compass error, gain, dt) and write a report",
        description="Run SPEC at every point of the grid of the given axes, for every seed, in parallel here or "
                    "on a Dask cluster; append one row per run to DIR/results.csv (resumable; wall times and "
                    "workers in DIR/timings.csv) and write "
                    "DIR/report.md with figures, comparing the measurements with the theory (delayed-loop "
                    "stability, noise slope, compass-error rotation).",
        epilog=_EPILOG)
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--noise", metavar="LIST", help="measurement noise std-devs in m, e.g. 0,0.01,0.05")
    p.add_argument("--delay", metavar="LIST", help="neighbour-data delays in ticks, e.g. 0,2,5,10")
    p.add_argument("--loss", metavar="LIST", help="loss probabilities, e.g. 0,0.1,0.3")
    p.add_argument("--misalign-deg", metavar="LIST",
                   help="compass error in degrees of the agents with a compass under the law (the paper's: the "
                        "orientation agents; displacement, bearing: every agent), e.g. 0,2,5 (allow_misaligned)")
    p.add_argument("--misalign-pattern", metavar="LIST",
                   help="alternating (+,-,+,... in ascending id order; default) and/or uniform (all +)")
    p.add_argument("--gain", metavar="LIST", help="factors applied to both control gains, e.g. 1,1.4,1.5")
    p.add_argument("--law", metavar="LIST",
                   help="control laws to compare, e.g. sun2017,displacement,bearing (formation laws; default: the "
                        "spec's); the report compares them")
    p.add_argument("--dynamics", metavar="LIST",
                   help="robot models to compare, e.g. single-integrator,unicycle,double-integrator (formation "
                        "dynamics; default: the spec's; another model runs with its default parameters)")
    p.add_argument("--dt", metavar="LIST", help="control periods in s, e.g. 0.01,0.014 (the duration is kept)")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="runs per point, seeds S..S+N-1 (default 1)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="override run.duration of every run (default: the spec's)")
    p.add_argument("--backend", choices=("batched", "reference", "zenoh"), default="batched",
                   help="batched: the reference simulator with the runs that share a graph, tick count, law and "
                        "robot model stacked on one batch axis, in chunks (default; one Dask task per chunk; the "
                        "same results.csv as reference, byte for byte); reference: one run at a time; zenoh: the "
                        "distributed Zenoh emulation, in each worker")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="local worker processes (default: the CPU count for batched and reference, 1 for zenoh); "
                        "1 runs everything in this process; not with --scheduler")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask cluster whose scheduler is at ADDRESS (e.g. tcp://10.0.0.1:8786; default: "
                        "$DASK_SCHEDULER_ADDRESS, else this machine), one task per chunk of batched runs (per run for "
                        "--backend reference or zenoh)")
    p.add_argument("--port-base", type=int, metavar="PORT",
                   help="zenoh, local: the run of worker k uses router port PORT+k (default: each run picks a free "
                        "port)")
    p.add_argument("--run-timeout", type=float, metavar="SECONDS",
                   help="zenoh: give up on a run after this long (default 120 s + 0.1 s per tick)")
    p.add_argument("--no-report", action="store_true", help="only run; do not write report.md and figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no final line")
    p.set_defaults(handler=cmd_sweep)


def scheduler_address(args: argparse.Namespace) -> str | None:
    """``--scheduler``, else ``$DASK_SCHEDULER_ADDRESS`` (empty = unset), else None (this machine)."""
    from experiments.engines import SCHEDULER_ENV

    return args.scheduler or os.environ.get(SCHEDULER_ENV) or None


def _check_args(args: argparse.Namespace) -> None:
    if args.seeds < 1:
        raise UsageError(f"--seeds: expected an integer >= 1, got {args.seeds}")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: expected an integer >= 1, got {args.jobs}")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration: expected a number of seconds > 0, got {args.duration:g}")
    if args.run_timeout is not None and not args.run_timeout > 0:
        raise UsageError(f"--run-timeout: expected a number of seconds > 0, got {args.run_timeout:g}")
    if args.port_base is not None and not 1 <= args.port_base <= 65535:
        raise UsageError(f"--port-base: expected a port in [1, 65535], got {args.port_base}")
    if args.backend == "zenoh":
        import importlib.util

        if importlib.util.find_spec("coordinator.commands") is None:
            raise UsageError("--backend zenoh: the distributed runner (`formation run`) is not installed")
    if args.backend != "zenoh" and (args.port_base is not None or args.run_timeout is not None):
        flag = "--port-base" if args.port_base is not None else "--run-timeout"
        raise UsageError(f"{flag}: only for --backend zenoh")
    address = scheduler_address(args)
    if address is not None:
        from experiments.engines import SCHEDULER_ENV, check_address

        given = "--scheduler" if args.scheduler else f"${SCHEDULER_ENV}"
        if args.jobs is not None:
            raise UsageError(f"--jobs: not with a Dask scheduler ({given} {address}): the cluster's workers run "
                             "the runs")
        if args.port_base is not None:
            raise UsageError(f"--port-base: not with a Dask scheduler ({given} {address}): each run picks a port "
                             "that is free on its worker")
        check_address(address)


def cmd_sweep(args: argparse.Namespace, make_engine: Callable[..., Engine] | None = None) -> int:
    """``formation sweep``; ``make_engine(address, jobs, quiet=...)`` replaces
    :func:`experiments.engines.open_engine` (``bench/sweep.py`` times another engine with it)."""
    from experiments.blas import single_threaded_blas

    single_threaded_blas()
    _check_args(args)
    from experiments.grid import parse_axes
    from formation.analysis import load_checked_spec
    from formation.outputs import prepare_out_dir

    spec, analysis = load_checked_spec(args.spec)
    axes = parse_axes(spec, noise=args.noise, delay=args.delay, loss=args.loss, misalign_deg=args.misalign_deg,
                      misalign_pattern=args.misalign_pattern, gain=args.gain, dt=args.dt, law=args.law,
                      dynamics=args.dynamics)
    address = scheduler_address(args)
    jobs = args.jobs if args.jobs is not None else ((os.cpu_count() or 1) if args.backend != "zenoh" else 1)
    if args.port_base is not None and args.port_base + jobs - 1 > 65535:
        raise UsageError(f"--port-base: ports {args.port_base}..{args.port_base + jobs - 1} exceed 65535")
    seeds = tuple(range(spec.run.seed, spec.run.seed + args.seeds))
    from experiments.engines import open_engine
    from experiments.sweep import SweepConfig, check_points, progress_bar, run_sweep

    make_engine = make_engine or open_engine

    config = SweepConfig(spec=spec, target=analysis.target, axes=axes, seeds=seeds, duration=args.duration,
                         backend=args.backend, jobs=jobs, out=Path(args.out), quiet=args.quiet,
                         port_base=args.port_base, run_timeout_s=args.run_timeout)
    check_points(config)  # every point is a valid run: fail before the directory is touched
    with make_engine(address, jobs, quiet=args.quiet) as engine:  # a scheduler is reached before DIR is touched
        out = prepare_out_dir(args.out)
        advance, close = progress_bar(f"sweep {spec.name} ({args.backend})", enabled=not args.quiet)
        try:
            result = run_sweep(config, engine, advance)
        finally:
            close()
        where = engine.describe()
    report_path = None
    if not args.no_report:
        from experiments.report import write_report

        report_path = write_report(out, spec, analysis, invocation=result, where=where)
    if not args.quiet:
        n = len(result.workers)
        took_part = f" ({n} worker{'s' if n != 1 else ''} took part)" if n > 1 else ""
        line = (f"sweep {spec.name}: {result.total} runs ({result.skipped} already done, {result.ran} run now) "
                f"in {result.elapsed_s:.1f} s {where}{took_part} -> {out / 'results.csv'}")
        if report_path is not None:
            line += f", {report_path}"
        print(line)
    return 0
