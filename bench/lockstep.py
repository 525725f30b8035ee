#!/usr/bin/env python3
"""Lockstep throughput of the distributed emulator against the reference and the bare Zenoh pattern.

Usage::

    python bench/lockstep.py [--agents 4,10,20] [--repeat 3] [--scale 1.0] [--no-query] [--advanced]
                             [--json FILE]

For every size, in the same run and interleaved (so a change of machine load hits all of them):

* ``reference``: :func:`formation.reference.simulate` on the spec (in-process, loop only);
* ``emulator``: ``formation run SPEC --no-record --quiet`` (a router, the coordinator and one
  OS process per agent); ticks/s of the coordinator's tick loop from ``summary.json``;
* ``push``: ``bench/zenoh_pattern.py --design push --graph G`` on the spec's own graph (the bare
  pattern the emulator implements: per tick the coordinator puts each agent its truth, each
  agent puts its position once, its neighbours subscribe, and each agent puts its command once
  all its neighbours' positions are in; no numpy, no validation), ticks/s of its timed ticks;
* ``query``: ``bench/zenoh_pattern.py --design channels --graph G``: the bare query-and-reply
  pattern of the previous runtime (each agent queries each neighbour every tick), same graph.
* ``advanced`` (``--advanced``): the push pattern on ``zenoh.ext``'s AdvancedPublisher (a cache
  of 8 samples, miss detection with a heartbeat, publisher detection) and AdvancedSubscriber
  (history of late publishers, recovery): what the emulator would get from Zenoh's own
  history and recovery instead of its own subscriber history and recovery queries.

Specs: 4 agents is the paper's rectangle (``specs/rectangle_2d.toml``, 5 edges); 10, 20 and 100
agents are triangulated strips (``bench/formations.py``, minimally rigid, 2n - 3 edges). The
patterns run on exactly the spec's graph, so ticks/s compare directly.

The table gives best-of (median) ticks/s per kind, the emulator's ratio to the push pattern (of
the best runs, and the median of the per-run ratios), its agent-ticks/s (n x ticks/s: the
scaling figure) and its start-up (``summary.json`` ``startup_s``: the coordinator's start to
tick 0, i.e. the slowest process's start-up, median of the runs). Each round prints the share of
the machine's CPU time a hypervisor stole during it (:mod:`coordinator.steal`); the machine line
gives its range: on a shared VM, a run of this script with 10 % stolen reached about half the
median ticks/s of one with about 1 % (README, Performance).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from formations import spec_file
from record import cpu_model, spread, write

from coordinator.steal import cpu_time, stolen_since
from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate

ROOT = Path(__file__).resolve().parent.parent

#: Ticks per run for 4 agents; larger formations run proportionally fewer (--scale multiplies).
BASE_TICKS = 2000


def spec_for(n: int, ticks: int, tmp: Path) -> Path:
    """The benchmark spec with ``n`` agents and ``ticks`` periods: the rectangle, or the strip."""
    return spec_file(n, ticks, tmp, "strip")


def queries_per_tick(spec: Path) -> int:
    """Neighbour queries per tick: every agent asks each of its neighbours once (2 per edge)."""
    return 2 * len(load_spec(spec).edges)


def reference_ticks_per_s(spec: Path) -> float:
    traj = simulate(compile_model(load_spec(spec)))
    return traj.ticks / traj.wall_time_s


def emulator(spec: Path, out: Path) -> dict[str, Any]:
    """``formation run`` on ``spec`` (no recording)."""
    done = subprocess.run([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--no-record",
                           "--quiet"], capture_output=True, text=True, timeout=1800, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"formation run failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    data: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return data


def graph_file(spec: Path) -> Path:
    """The spec's neighbour lists (0-based, ascending id order) as JSON, for the bare patterns' ``--graph``."""
    model = compile_model(load_spec(spec))
    lists = [[int(j) for j in model.slot_index[i][model.slot_valid[i]]] for i in range(model.n)]
    path = spec.with_suffix(".graph.json")
    path.write_text(json.dumps(lists))
    return path


def pattern(n: int, ticks: int, design: str, graph: Path) -> dict[str, Any]:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "zenoh_pattern.py"), "--agents", str(n),
                           "--ticks", str(ticks), "--design", design, "--graph", str(graph)],
                          capture_output=True, text=True, timeout=1800, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"zenoh_pattern failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    data: dict[str, Any] = json.loads(lines[-1])
    return data


def int_list(parser: argparse.ArgumentParser, flag: str, text: str, low: int) -> list[int]:
    """``text`` as comma-separated integers of at least ``low``; else a one-line error naming ``flag``
    (``parser.error``: usage, the message, exit 2)."""
    try:
        values = [int(x) for x in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < low:
        parser.error(f"{flag}: expected comma-separated integers >= {low}, got {text!r}")
    return values


def positive(parser: argparse.ArgumentParser, flag: str, value: float, low: float = 0.0) -> None:
    """A one-line error (exit 2) unless ``value`` > ``low``."""
    if not value > low:
        parser.error(f"{flag}: expected a number > {low:g}, got {value:g}")


def stolen(fraction: float | None) -> str:
    """A share of CPU time stolen (:func:`coordinator.steal.stolen_since`) as a percentage, or "n/a"
    where ``/proc/stat`` could not be read (not 0: unknown is not none)."""
    return "n/a" if fraction is None else f"{100 * fraction:.1f} %"


def stolen_range(fractions: list[float | None]) -> str:
    """The range of the known shares in ``fractions`` as percentages ("n/a" if none is known)."""
    known = [x for x in fractions if x is not None]
    return f"{100 * min(known):.1f}-{100 * max(known):.1f} %" if known else "n/a"


def profile(summary: dict[str, Any]) -> dict[str, float]:
    prof = summary["profile_us_per_tick"]
    return {f"coord_{k}": float(v) for k, v in prof["coordinator"].items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="4,10,20", help="comma-separated formation sizes (default 4,10,20)")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved repetitions (default 3)")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply the number of ticks per run")
    parser.add_argument("--no-query", action="store_true", help="skip the query pattern")
    parser.add_argument("--advanced", action="store_true",
                        help="also the push pattern on zenoh.ext's AdvancedPublisher/AdvancedSubscriber")
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args()
    sizes = int_list(parser, "--agents", args.agents, 3)  # (the strip has at least 3 agents)
    positive(parser, "--repeat", args.repeat)
    positive(parser, "--scale", args.scale)
    kinds = ["reference", "emulator", "push"] + ([] if args.no_query else ["query"])
    kinds += ["advanced"] if args.advanced else []
    results: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp_dir:
        tmp = Path(tmp_dir)
        for n in sizes:
            ticks = max(100, round(args.scale * BASE_TICKS * 4 / n))
            spec = spec_for(n, ticks, tmp)
            graph = graph_file(spec)
            runs: list[dict[str, Any]] = []
            best_profile: dict[str, float] = {}
            for r in range(args.repeat):
                before = cpu_time()
                run: dict[str, Any] = {"reference": reference_ticks_per_s(spec)}
                run["push"] = float(pattern(n, ticks, "push", graph)["ticks_per_s"])
                emu = emulator(spec, tmp / f"out_{n}_{r}")
                run["emulator"] = float(emu["ticks_per_s"])
                run["startup_s"] = float(emu["startup_s"])
                if "query" in kinds:
                    run["query"] = float(pattern(n, ticks, "channels", graph)["ticks_per_s"])
                if "advanced" in kinds:
                    run["advanced"] = float(pattern(n, ticks, "push-advanced", graph)["ticks_per_s"])
                run["steal"] = stolen_since(before)
                if run["emulator"] >= max((x["emulator"] for x in runs), default=0.0):
                    best_profile = profile(emu)
                runs.append(run)
                print(f"  n={n:3d} run {r + 1}: " + "  ".join(f"{k} {run[k]:8.1f}" for k in kinds if k in run)
                      + f"  ticks/s, start-up {run['startup_s']:.1f} s   (load {os.getloadavg()[0]:.1f}, "
                      f"steal {stolen(run['steal'])})", flush=True)
            results[n] = {"ticks": ticks, "runs": runs, "profile": best_profile,
                          "best": {k: max(x[k] for x in runs) for k in kinds},
                          "median": {k: statistics.median(x[k] for x in runs) for k in kinds},
                          "median_run_ratio": statistics.median(x["emulator"] / x["push"] for x in runs),
                          "startup_s": statistics.median(x["startup_s"] for x in runs)}

    print()
    steals = [x["steal"] for b in results.values() for x in b["runs"]]
    print(f"machine: {cpu_model()}, {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f} at the end; best of {args.repeat} interleaved runs "
          f"(median in brackets); CPU time stolen by the hypervisor {stolen_range(steals)}")
    head = f"{'agents':>6} {'ticks':>6} " + " ".join(f"{k:>18}" for k in kinds)
    print(head + f" {'emu/push best':>14} {'emu/push median run':>20} {'agent-ticks/s':>14} {'start-up s':>11}")
    for n, b in results.items():
        cells = " ".join(f"{b['best'][k]:>9.1f} ({b['median'][k]:>6.1f})" for k in kinds)
        print(f"{n:>6} {b['ticks']:>6} {cells} {b['best']['emulator'] / b['best']['push']:>14.2f} "
              f"{b['median_run_ratio']:>20.2f} {n * b['best']['emulator']:>14.0f} {b['startup_s']:>11.1f}")
        if "advanced" in kinds:
            ratios = [x["advanced"] / x["push"] for x in b["runs"]]
            print(f"{'':>6} advanced / plain push: best {b['best']['advanced'] / b['best']['push']:.2f}, "
                  f"median run {statistics.median(ratios):.2f}")
    if args.json:
        write(args.json, "lockstep", {str(k): v for k, v in results.items()})
    return 0


def markdown(doc: dict[str, Any]) -> str:
    """The lockstep section of docs/performance.md: per formation size, the distribution over the
    interleaved runs of the emulator's and the push pattern's ticks/s and of their ratio."""
    rows = ["## Lockstep throughput", "",
            "`formation run` in lockstep (a router, the coordinator and one process per agent) against the bare push "
            "pattern of `bench/zenoh_pattern.py` on the same graph, interleaved; ticks/s of the tick loop, "
            "min / median / max over the runs.", "",
            "| agents | ticks | emulator ticks/s | push pattern ticks/s | emulator / push, per run | agent-ticks/s "
            "(median) | start-up s |",
            "|---|---|---|---|---|---|---|"]
    for n, b in doc["results"].items():
        runs = b["runs"]
        emu = [r["emulator"] for r in runs]
        rows.append(f"| {n} | {b['ticks']} | {spread(emu, '{:.1f}')} | {spread([r['push'] for r in runs], '{:.1f}')} | "
                    f"{spread([r['emulator'] / r['push'] for r in runs], '{:.2f}')} | "
                    f"{int(n) * statistics.median(emu):.0f} | {spread([r['startup_s'] for r in runs], '{:.2f}')} |")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
