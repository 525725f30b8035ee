#!/usr/bin/env python3
"""Real time at dt = 0.01 s against its floor, the minimal push pattern, in interleaved pairs.

Usage (one command; the defaults are the issue's "must show" set)::

    python bench/realtime.py [--agents 20,10,4] [--hogs 0,2] [--pairs 5] [--seconds 15] [--rectangle-seconds 30]
                             [--own-router] [--router-in-coordinator] [--overloaded 40] [--json FILE]

For every size and load (``--hogs``: that many busy loops at the same priority beside the run;
4 agents is the paper's rectangle, which runs under the hogs; more is the ring of
``bench/formations.py``, agent i sensing i +- 1 and i +- 2), ``--pairs`` times, one after the other:

* ``pattern``: ``bench/realtime_pattern.py`` on the spec's own graph, the router in the
  coordinator's process (``--own-router`` adds a second pattern run with the router in its own
  process): the floor, what this machine can do with Zenoh and the same timing rules;
* ``emulator``: ``formation run SPEC --mode realtime --no-record --quiet`` (``--router-in-coordinator``
  adds a second run with that flag: no router process).

Each gives the stale-command fraction (integrations that used a command older than the tick) and
the lost-reading fraction (readings with nothing new at the sampling instant); the emulator also
whether it diverged or converged, its command lag, start-up and whether it held real time
(``timing.realtime_held``). Per size it reports min / median / max over the pairs and the
issue's criteria: in each pair, emulator stale <= max(1.5 x pattern, pattern + 2 points); the
medians within max(1.5 x, + 1 point); no run diverged. ``--overloaded N`` (0: none) ends with
one run of N agents, which must print ``real time not held:`` and say ``realtime_held: false``.

The machine's state comes with every run: the share of CPU time a hypervisor stole
(``/proc/stat``) and the load average. ``--json FILE`` writes the document (:mod:`record`);
``markdown(doc)`` renders it for docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import record
from formations import spec_file
from lockstep import graph_file, int_list

from coordinator.steal import cpu_time, stolen_since

ROOT = Path(__file__).resolve().parent.parent
DT = 0.01


def spec_for(n: int, ticks: int, tmp: Path) -> Path:
    """The rectangle (4 agents) or the ring of ``n`` agents, ``ticks`` periods of :data:`DT`."""
    return spec_file(n, ticks, tmp, "ring", DT)


def emulator(spec: Path, out: Path, *extra: str) -> dict[str, Any]:
    before = cpu_time()
    done = subprocess.run([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--mode",
                           "realtime", "--no-record", "--quiet", *extra], capture_output=True, text=True,
                          timeout=1800, check=False)
    steal = stolen_since(before)
    path = out / "summary.json"
    if not path.exists():
        raise RuntimeError(f"formation run failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    s: dict[str, Any] = json.loads(path.read_text())
    t = s["timing"]
    lines = done.stderr.strip().splitlines()
    return {"stale": t["stale_command_fraction"], "lost": t["lost_reading_fraction"],
            "stale_commands": t["stale_commands"], "integrations": t["integrations"],
            "held": t["realtime_held"], "not_held_line": bool(lines) and lines[-1].startswith("real time not held:"),
            "diverged": s["status"] == "error" and "diverged" in (s["error"] or ""),
            "diverged_at": s["ticks"] if s["status"] == "error" else None,
            "converged": bool(s["converged"]), "command_lag_periods": t["command_lag_periods"],
            "command_latency_ms": s["command_latency_ms"], "startup_s": s["startup_s"],
            "overruns": sum((a or {}).get("overruns", 0) for a in s["agents"].values()),
            "superseded_truths": sum((a or {}).get("superseded_truths", 0) for a in s["agents"].values()),
            "exit_code": done.returncode, "steal": steal, "load": os.getloadavg()[0]}


def pattern(graph: Path, ticks: int, router: str) -> dict[str, Any]:
    before = cpu_time()
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "realtime_pattern.py"), "--graph", str(graph),
                           "--ticks", str(ticks), "--dt", str(DT), "--router", router],
                          capture_output=True, text=True, timeout=1800, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"realtime_pattern failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    r: dict[str, Any] = json.loads(lines[-1])
    return {"stale": r["stale_command_fraction"], "lost": r["lost_reading_fraction"],
            "command_latency_ms": r["command_latency_ms"], "startup_s": r["startup_s"],
            "steal": stolen_since(before), "load": os.getloadavg()[0]}


def hogs(count: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]


def within(emulator_value: float, pattern_value: float, factor: float, points: float) -> bool:
    """The issue's criterion: ``emulator <= max(factor x pattern, pattern + points)`` (fractions)."""
    return emulator_value <= max(factor * pattern_value, pattern_value + points)


def judge(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The criteria over the pairs of one size and load (fractions; the pattern with its router in
    the coordinator's process is the floor)."""
    pairs = [(x["emulator"], x["pattern"]) for x in runs]
    both = ("stale", "lost")
    each = {key: sum(within(e[key], p[key], 1.5, 0.02) for e, p in pairs) for key in both}
    med = {key: within(statistics.median(e[key] for e, _ in pairs), statistics.median(p[key] for _, p in pairs),
                       1.5, 0.01) for key in both}
    return {"pairs": len(pairs), "each_within": each, "median_within": med,
            "diverged": sum(e["diverged"] for e, _ in pairs), "converged": sum(e["converged"] for e, _ in pairs),
            "held": sum(e["held"] for e, _ in pairs)}


def run_case(n: int, load: int, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    ticks = round((args.rectangle_seconds if n == 4 else args.seconds) / DT)
    spec = spec_for(n, ticks, tmp)
    graph = graph_file(spec)
    runs: list[dict[str, Any]] = []
    for r in range(args.pairs):
        busy = hogs(load)
        try:
            run = {"pattern": pattern(graph, ticks, "coordinator")}
            if args.own_router:
                run["pattern_own_router"] = pattern(graph, ticks, "own")
            run["emulator"] = emulator(spec, tmp / f"out-{n}-{load}-{r}")
            if args.router_in_coordinator:
                run["emulator_router_in_coordinator"] = emulator(spec, tmp / f"out-{n}-{load}-{r}-rc",
                                                                 "--router-in-coordinator")
        finally:
            for h in busy:
                h.kill()
                h.wait()
        runs.append(run)
        e, p = run["emulator"], run["pattern"]
        own = run.get("pattern_own_router")
        print(f"  n={n:3d} hogs={load} pair {r + 1}: emulator stale {100 * e['stale']:6.2f} % lost "
              f"{100 * e['lost']:6.2f} %{' DIVERGED at tick ' + str(e['diverged_at']) if e['diverged'] else ''}"
              f"   pattern stale {100 * p['stale']:6.2f} % lost {100 * p['lost']:6.2f} %"
              + (f"   (own router {100 * own['stale']:.2f} / {100 * own['lost']:.2f} %)" if own else "")
              + (f"   (emulator, router in the coordinator: {100 * rc['stale']:.2f} / {100 * rc['lost']:.2f} %)"
                 if (rc := run.get("emulator_router_in_coordinator")) else "")
              + f"   start-up {e['startup_s']:.2f} s   load {e['load']:.1f}   steal {record_steal(e['steal'])}",
              flush=True)
    return {"agents": n, "hogs": load, "ticks": ticks, "runs": runs, "judged": judge(runs)}


def record_steal(fraction: float | None) -> str:
    return "n/a" if fraction is None else f"{100 * fraction:.1f} %"


def overloaded(n: int, seconds: float, tmp: Path) -> dict[str, Any]:
    ticks = round(seconds / DT)
    e = emulator(spec_for(n, ticks, tmp), tmp / f"out-overloaded-{n}")
    print(f"  overloaded: {n} agents: realtime_held {e['held']}, 'real time not held:' line "
          f"{'printed' if e['not_held_line'] else 'MISSING'}; stale {100 * e['stale']:.1f} %", flush=True)
    return {"agents": n, "ticks": ticks, "run": e}


def pct(values: list[float]) -> str:
    return record.spread([100 * v for v in values], "{:.2f}")


def report(results: dict[str, Any]) -> str:
    """The tables of a results document, as markdown (also what the script prints)."""
    lines = ["| agents | hogs | emulator stale % | pattern stale % | emulator lost % | pattern lost % | "
             "pairs within (stale, lost) | medians within | diverged | converged | start-up s | load average |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in results["cases"]:
        runs, j = case["runs"], case["judged"]
        e = [x["emulator"] for x in runs]
        p = [x["pattern"] for x in runs]
        name = "4 (rectangle)" if case["agents"] == 4 else f"{case['agents']} (ring)"
        lines.append(
            f"| {name} | {case['hogs']} | {pct([x['stale'] for x in e])} | {pct([x['stale'] for x in p])} | "
            f"{pct([x['lost'] for x in e])} | {pct([x['lost'] for x in p])} | "
            f"{j['each_within']['stale']}, {j['each_within']['lost']} of {j['pairs']} | "
            f"{'yes' if j['median_within']['stale'] else 'no'}, {'yes' if j['median_within']['lost'] else 'no'} | "
            f"{j['diverged']} | {j['converged']} | {record.spread([x['startup_s'] for x in e], '{:.2f}')} | "
            f"{record.spread([x['load'] for x in e], '{:.1f}')} |")
    for key, title in (("pattern_own_router", "The pattern with the router in its own process"),
                       ("emulator_router_in_coordinator", "The emulator with the router in the coordinator's "
                                                          "process (`formation run --router-in-coordinator`)")):
        other = [(c, [x[key] for x in c["runs"] if key in x]) for c in results["cases"]]
        if any(runs for _, runs in other):
            lines += ["", f"{title} (stale % / lost %):", ""]
            lines += [f"* {c['agents']} agents, {c['hogs']} hogs: {pct([x['stale'] for x in r])} / "
                      f"{pct([x['lost'] for x in r])}" for c, r in other if r]
    over = results.get("overloaded")
    if over:
        e = over["run"]
        lines += ["", f"Overloaded ({over['agents']} agents): `realtime_held` {str(e['held']).lower()}, the "
                      f"`real time not held:` line {'printed' if e['not_held_line'] else 'missing'}, "
                      f"{100 * e['stale']:.1f} % stale commands."]
    return "\n".join(lines)


def markdown(doc: dict[str, Any]) -> str:
    """The section of docs/performance.md for a ``bench/realtime.py`` document."""
    title = ("Real time: where the router runs (`bench/realtime.py --router-in-coordinator`)"
             if "--router-in-coordinator" in doc["command"] else "Real time against its floor (`bench/realtime.py`)")
    return (f"## {title}\n\n"
            "Stale commands and lost readings at dt = 0.01 s, min / median / max over interleaved pairs: the "
            "minimal push pattern (`bench/realtime_pattern.py`, the router in the coordinator's process) and "
            "then the emulator. *Within*: emulator <= max(1.5 x pattern, pattern + 2 points) in a pair; for "
            "the medians + 1 point. Where the pattern itself is far above 1 %, the machine had no room for "
            "either and the criteria say little (see the load average).\n\n" + report(doc["results"]))


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--agents", default="20,10,4", help="sizes: 4 is the rectangle, 5 or more the ring")
    parser.add_argument("--hogs", default="0,2", help="loads: busy loops beside the run (default 0,2)")
    parser.add_argument("--pairs", type=int, default=5, help="interleaved pairs per size and load (default 5)")
    parser.add_argument("--seconds", type=float, default=15.0, help="wall (= simulated) seconds per run of a ring")
    parser.add_argument("--rectangle-seconds", type=float, default=30.0,
                        help="seconds per run of the rectangle (default 30: the reference converges by then)")
    parser.add_argument("--own-router", action="store_true", help="also the pattern with its router in its own process")
    parser.add_argument("--router-in-coordinator", action="store_true",
                        help="also the emulator with its router in the coordinator's process (formation run "
                             "--router-in-coordinator)")
    parser.add_argument("--overloaded", type=int, default=40, metavar="N",
                        help="end with one real-time run of N agents (default 40; 0: none)")
    parser.add_argument("--all-loads", action="store_true",
                        help="every size under every load (default: the rings idle, the rectangle under each load)")
    parser.add_argument("--json", metavar="FILE", help="write the results document (bench/record.py)")
    args = parser.parse_args()
    sizes = int_list(parser, "--agents", args.agents, 4)
    if any(n != 4 and n < 5 for n in sizes):
        parser.error(f"--agents: expected 4 (the rectangle) or at least 5 (the ring), got {args.agents!r}")
    loads = int_list(parser, "--hogs", args.hogs, 0)
    if args.pairs < 1:
        parser.error(f"--pairs: expected an integer >= 1, got {args.pairs}")
    if not args.seconds > 1.0:
        parser.error(f"--seconds: expected a number > 1, got {args.seconds:g}")
    if not args.rectangle_seconds > 1.0:
        parser.error(f"--rectangle-seconds: expected a number > 1, got {args.rectangle_seconds:g}")
    if args.overloaded and args.overloaded < 5:
        parser.error(f"--overloaded: expected 0 or at least 5 agents, got {args.overloaded}")
    results: dict[str, Any] = {"dt": DT, "seconds": args.seconds, "cases": []}
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp_dir:
        tmp = Path(tmp_dir)
        for n in sizes:
            for load in loads if n == 4 or args.all_loads else [0]:
                results["cases"].append(run_case(n, load, args, tmp))
        if args.overloaded:
            results["overloaded"] = overloaded(args.overloaded, min(args.seconds, 5.0), tmp)
    print()
    print(f"machine: {record.cpu_model()}, {os.cpu_count()} cores; {time.monotonic() - started:.0f} s; "
          f"load average {os.getloadavg()[0]:.1f} at the end")
    print(report(results))
    if args.json:
        record.write(args.json, "realtime", results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
