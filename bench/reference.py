"""Benchmark of the reference simulator (``formation simulate``).

Usage: ``python bench/reference.py [--agents 4,100,1000] [--ticks 10000]``

For each size it writes a triangulated-strip spec (bench/formations.py), runs the whole
``formation simulate`` command in a subprocess (parsing, analysis, simulation, outputs) and reports
its wall time together with the simulation loop's own ticks/s from summary.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from formations import strip_spec


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="4,100,1000", help="comma-separated formation sizes")
    parser.add_argument("--ticks", type=int, default=10_000, help="control periods per run")
    args = parser.parse_args()
    print(f"{'agents':>7} {'ticks':>7} {'command s':>10} {'loop s':>8} {'ticks/s':>9} {'agent-ticks/s':>14}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in args.agents.split(",")):
            spec = Path(tmp) / f"strip_{n}.toml"
            spec.write_text(strip_spec(n, args.ticks))
            out = Path(tmp) / f"out_{n}"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "formation", "simulate", str(spec), "--out", str(out),
                            "--quiet", "--no-record", "--stride", "100"], check=True)
            wall = time.perf_counter() - t0
            s = json.loads((out / "summary.json").read_text())
            rows.append({"agents": n, "ticks": s["ticks"], "command_s": wall, "loop_s": s["wall_time_s"],
                         "ticks_per_s": s["ticks_per_s"], "converged": s["converged"]})
            print(f"{n:>7} {s['ticks']:>7} {wall:>10.2f} {s['wall_time_s']:>8.2f} {s['ticks_per_s']:>9.0f} "
                  f"{n * s['ticks_per_s']:>14.3g}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
