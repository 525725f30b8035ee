#!/usr/bin/env python3
"""Lockstep throughput of the distributed emulator against the reference and the bare Zenoh pattern.

Usage::

    python bench/lockstep.py [--agents 4,10,20] [--repeat 2] [--scale 1.0] [--json FILE]

For every size, in the same run and interleaved (so a change of machine load hits all of them):

* ``reference``: :func:`formation.reference.simulate` on the spec (in-process, loop only);
* ``emulator``: ``formation run SPEC --no-record --quiet`` (a router, the coordinator and one
  OS process per agent); ticks/s of the coordinator's tick loop from ``summary.json``;
* ``pattern``: ``bench/zenoh_pattern.py --agents N`` (the bare query-and-reply pattern of the
  same shape: per tick the coordinator puts N truths, each agent queries 2-3 neighbours and
  puts a command; no numpy, no validation), ticks/s of its timed ticks.

Specs: 4 agents is the paper's rectangle (``specs/rectangle_2d.toml``, 5 edges); 10 and 20
agents are triangulated strips (``bench/formations.py``, minimally rigid, 2n - 3 edges). A
rigid 2-D formation needs 2n - 3 edges, i.e. 4n - 6 neighbour queries per tick, while the
pattern's ring-plus-chord graph has 3n: so the table also compares neighbour queries per
second, which is the fair measure when the graphs differ.

The profile tables split one tick (microseconds per tick, mean over agents for the agent
columns; wall-clock time unless named cpu): the coordinator's truth encode+put, its wait for
the commands (the whole round trip), the integration, the bookkeeping, and the CPU time of its
main thread; an agent's wait for its neighbour replies (query round trips, including waiting
for the neighbour's own truth), its compute (sensor + control law), its command encode+put, the
time its responder thread spends answering queries, and the CPU time of both threads.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from formations import strip_spec  # noqa: E402

from formation.model import compile_model  # noqa: E402
from formation.reference import simulate  # noqa: E402
from formation.spec import load_spec  # noqa: E402

#: Ticks per run for 4 agents; larger formations run proportionally fewer (--scale multiplies).
BASE_TICKS = 2000


def spec_for(n: int, ticks: int, tmp: Path) -> Path:
    """The benchmark spec with ``n`` agents and ``ticks`` periods."""
    path = tmp / f"bench_{n}.toml"
    if n == 4:
        text = (ROOT / "specs" / "rectangle_2d.toml").read_text()
        text = re.sub(r"(?m)^duration = .*$", f"duration = {ticks * 0.01!r}", text)
    else:
        text = strip_spec(n, ticks)
    path.write_text(text)
    return path


def queries_per_tick(spec: Path) -> int:
    """Neighbour queries per tick: every agent asks each of its neighbours once (2 per edge)."""
    return 2 * len(load_spec(spec).edges)


def reference_ticks_per_s(spec: Path) -> float:
    traj = simulate(compile_model(load_spec(spec)))
    return traj.ticks / traj.wall_time_s


def emulator(spec: Path, out: Path) -> dict[str, Any]:
    done = subprocess.run([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--no-record",
                           "--quiet"], capture_output=True, text=True, timeout=1800, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"formation run failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    data: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return data


def pattern(n: int, ticks: int) -> dict[str, Any]:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "zenoh_pattern.py"), "--agents", str(n),
                           "--ticks", str(ticks)], capture_output=True, text=True, timeout=1800, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"zenoh_pattern failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    data: dict[str, Any] = json.loads(lines[-1])
    return data


def pattern_queries_per_tick(n: int) -> int:
    """The pattern's graph: ring neighbours i-1, i+1 plus the chord i + n//2 (bench/zenoh_pattern.py)."""
    total = 0
    for i in range(n):
        s = {(i - 1) % n, (i + 1) % n}
        if n >= 4:
            s.add((i + n // 2) % n)
        s.discard(i)
        total += len(s)
    return total


def profile(summary: dict[str, Any]) -> dict[str, float]:
    prof = summary["profile_us_per_tick"]
    agents = [v for k, v in prof.items() if k.startswith("agent-") and v]
    out = {f"coord_{k}": float(v) for k, v in prof["coordinator"].items()}
    for key in ("wait_neighbours", "compute", "publish", "serve_queries", "cpu_main_thread", "cpu_responder_thread"):
        out[f"agent_{key}"] = sum(float(a[key]) for a in agents) / max(len(agents), 1)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="4,10,20", help="comma-separated formation sizes (default 4,10,20)")
    parser.add_argument("--repeat", type=int, default=2, help="interleaved repetitions; the best is kept")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply the number of ticks per run")
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args()
    sizes = [int(x) for x in args.agents.split(",")]
    results: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp_dir:
        tmp = Path(tmp_dir)
        for n in sizes:
            ticks = max(100, round(args.scale * BASE_TICKS * 4 / n))
            spec = spec_for(n, ticks, tmp)
            best: dict[str, Any] = {"ticks": ticks, "reference": 0.0, "emulator": 0.0, "pattern": 0.0, "runs": []}
            for r in range(args.repeat):
                ref = reference_ticks_per_s(spec)
                pat = pattern(n, ticks)
                emu = emulator(spec, tmp / f"out_{n}_{r}")
                print(f"  n={n:2d} run {r + 1}: reference {ref:9.0f}  emulator {emu['ticks_per_s']:6.1f}  "
                      f"pattern {pat['ticks_per_s']:6.1f} ticks/s   (load {os.getloadavg()[0]:.1f})", flush=True)
                best["runs"].append({"reference": ref, "emulator": float(emu["ticks_per_s"]),
                                     "pattern": float(pat["ticks_per_s"])})
                best["reference"] = max(best["reference"], ref)
                best["pattern"] = max(best["pattern"], float(pat["ticks_per_s"]))
                if emu["ticks_per_s"] > best["emulator"]:
                    best["emulator"] = float(emu["ticks_per_s"])
                    best["profile"] = profile(emu)
            best["queries_per_tick"] = queries_per_tick(spec)
            best["pattern_queries_per_tick"] = pattern_queries_per_tick(n)
            results[n] = best

    print()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f} at the end; best of {args.repeat} (and the median of the "
          f"interleaved runs' ratios)")
    head = (f"{'agents':>6} {'ticks':>6} {'reference':>10} {'emulator':>9} {'pattern':>8} {'emu/pat':>8} "
            f"{'q/tick emu':>10} {'q/tick pat':>10} {'emu/pat (queries/s)':>20} {'ref/emu':>8} "
            f"{'median run emu/pat':>19}")
    print(head)
    for n, b in results.items():
        ratio = b["emulator"] / b["pattern"]
        q_ratio = ratio * b["queries_per_tick"] / b["pattern_queries_per_tick"]
        b["median_run_ratio"] = statistics.median(r["emulator"] / r["pattern"] for r in b["runs"])
        print(f"{n:>6} {b['ticks']:>6} {b['reference']:>10.0f} {b['emulator']:>9.1f} {b['pattern']:>8.1f} "
              f"{ratio:>8.2f} {b['queries_per_tick']:>10} {b['pattern_queries_per_tick']:>10} {q_ratio:>20.2f} "
              f"{b['reference'] / b['emulator']:>8.0f} {b['median_run_ratio']:>19.2f}")
    print()
    print("where one emulator tick goes (microseconds per tick; agent columns are the mean over agents):")
    tables = [
        ["coord_publish_truth", "coord_wait_commands", "coord_integrate", "coord_record_and_checkpoint",
         "coord_cpu_main_thread"],
        ["agent_wait_neighbours", "agent_compute", "agent_publish", "agent_serve_queries", "agent_cpu_main_thread",
         "agent_cpu_responder_thread"],
    ]
    for keys in tables:
        print(f"{'agents':>6} " + " ".join(f"{k.replace('coord_', 'c.').replace('agent_', 'a.'):>22}" for k in keys))
        for n, b in results.items():
            prof = b.get("profile", {})
            print(f"{n:>6} " + " ".join(f"{prof.get(k, float('nan')):>22.0f}" for k in keys))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": {"cores": os.cpu_count(), "python": platform.python_version(),
                                                           "time": time.strftime("%Y-%m-%d %H:%M")},
                                               "results": {str(k): v for k, v in results.items()}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
