"""Time reference sweeps of the paper's rectangle on a local 2-worker Dask cluster against the
local process pool (the sweep's engine before Dask), interleaved, and check that every
``results.csv`` is byte-identical.

    .venv/bin/python bench/sweep.py [--seeds 10] [--duration S] [--jobs 2] [--rounds 3] [--out DIR]

Each round runs, in alternating order, the whole command ``formation sweep specs/rectangle_2d.toml
--noise 0,0.01,0.02,0.05,0.1 --delay 0,2,5,10 --seeds N --jobs J --no-report --quiet`` (20 points
x N seeds; N = 10: 200 runs of the spec's full 60 s = 6000 ticks) into a fresh directory, in a
fresh interpreter, with the local engine forced to one of

- ``cluster``: :class:`~experiments.engines.DaskEngine`, a ``LocalCluster`` of J single-threaded
  worker processes (what ``formation sweep`` uses for this 200-run sweep);
- ``pool``: :class:`~experiments.engines.PoolEngine`, a ``ProcessPoolExecutor`` (spawn context)
  of J processes (what it uses for small sweeps).

Prints every time, best-of and median per engine and their ratios (cluster / pool); exit 1 if the
``results.csv`` files differ. ``--seeds 1 --duration 5`` is a small sweep (20 short runs), where
the engines' start-up costs dominate.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from experiments.engines import DaskEngine, Engine, PoolEngine

ROOT = Path(__file__).resolve().parent.parent

GRID = ["--noise", "0,0.01,0.02,0.05,0.1", "--delay", "0,2,5,10", "--no-report", "--quiet"]
ENGINES = ("cluster", "pool")


def engine_command(engine: str, argv: list[str]) -> int:
    """``formation sweep ARGV`` with the local engine forced to ``engine`` (``cluster`` or ``pool``;
    run in a fresh interpreter by :func:`main`)."""
    from experiments.commands import cmd_sweep
    from formation.cli import build_parser

    args = build_parser().parse_args(["sweep", *argv])

    def make_engine(_address: str | None, jobs: int, **_: Any) -> Engine:
        return DaskEngine(None, jobs, quiet=True) if engine == "cluster" else PoolEngine(jobs)

    return cmd_sweep(args, make_engine)


def sweep_argv(args: argparse.Namespace, out: Path) -> list[str]:
    argv = [str(ROOT / "specs" / "rectangle_2d.toml"), *GRID, "--seeds", str(args.seeds), "--jobs", str(args.jobs),
            "--out", str(out)]
    if args.duration is not None:
        argv += ["--duration", str(args.duration)]
    return argv


def time_one(engine: str, argv: list[str]) -> float:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--engine-command", engine, *argv]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return time.perf_counter() - start


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "--engine-command":
        return engine_command(sys.argv[2], sys.argv[3:])
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds per point (20 points; default 10: 200 runs)")
    parser.add_argument("--duration", type=float, help="run duration in s (default: the spec's 60 s)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes of either engine (default 2)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    parser.add_argument("--out", type=Path, help="parent directory of the sweeps (default: a temporary one)")
    args = parser.parse_args()
    parent = args.out or Path(tempfile.mkdtemp(prefix="sweep-bench-"))
    times: dict[str, list[float]] = {e: [] for e in ENGINES}
    files = []
    for k in range(args.rounds):
        for engine in (ENGINES if k % 2 == 0 else ENGINES[::-1]):
            out = parent / f"{engine}-{k}"
            elapsed = time_one(engine, sweep_argv(args, out))
            rows = (out / "results.csv").read_text().count("\n") - 1
            print(f"round {k} {engine:7s}: {rows} runs in {elapsed:6.2f} s with {args.jobs} workers (whole command)",
                  flush=True)
            times[engine].append(elapsed)
            files.append((out / "results.csv").read_bytes())
    for engine in ENGINES:
        print(f"{engine:7s}: best {min(times[engine]):6.2f} s, median {statistics.median(times[engine]):6.2f} s")
    best = min(times["cluster"]) / min(times["pool"])
    median = statistics.median(times["cluster"]) / statistics.median(times["pool"])
    print(f"cluster / pool: best {best:.3f}, median {median:.3f}")
    same = all(f == files[0] for f in files)
    print(f"results.csv identical across all {len(files)} sweeps: {same}  ({parent})")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
