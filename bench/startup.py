#!/usr/bin/env python3
"""Start-up of a distributed run: the coordinator's start to tick 0, every agent up (``startup_s``).

Usage::

    python bench/startup.py [--agents 20,100] [--repeat 5] [--json FILE]

Each run is ``formation run SPEC --no-record --quiet`` of a short lockstep run (50 ticks) of the
triangulated strip (``bench/formations.py``); the sizes are interleaved round by round. It reports
min / median / max of ``summary.json``'s ``startup_s`` per size, and the load average at each run
(other processes on the machine slow the start-up as much as the run's own). The issue's targets:
100 agents within 5 s, 20 within 1.5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import record
from formations import strip_spec

TICKS = 50
TARGET_S = {20: 1.5, 100: 5.0}


def startup(n: int, tmp: Path, r: int) -> dict[str, Any]:
    spec = tmp / f"strip_{n}.toml"
    if not spec.exists():
        spec.write_text(strip_spec(n, TICKS))
    out = tmp / f"out_{n}_{r}"
    load = os.getloadavg()[0]
    done = subprocess.run([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--no-record",
                           "--quiet"], capture_output=True, text=True, timeout=900, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"formation run failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"startup_s": float(s["startup_s"]), "load_before": load, "load_after": os.getloadavg()[0]}


def markdown(doc: dict[str, Any]) -> str:
    """The section of docs/performance.md for a ``bench/startup.py`` document."""
    lines = ["## Start-up (`bench/startup.py`)", "",
             "`startup_s` of `formation run` (the coordinator's start to tick 0, every agent up), min / median / "
             "max, with the load average before the runs.", "",
             "| agents | start-up s | target s | load average |", "|---|---|---|---|"]
    for n, runs in doc["results"]["runs"].items():
        target = TARGET_S.get(int(n))
        lines.append(f"| {n} | {record.spread([x['startup_s'] for x in runs], '{:.2f}')} | "
                     f"{'' if target is None else target} | "
                     f"{record.spread([x['load_before'] for x in runs], '{:.1f}')} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--agents", default="20,100", help="comma-separated sizes, at least 3 (default 20,100)")
    parser.add_argument("--repeat", type=int, default=5, help="runs per size, interleaved (default 5)")
    parser.add_argument("--json", metavar="FILE", help="write the results document (bench/record.py)")
    args = parser.parse_args()
    try:
        sizes = [int(x) for x in args.agents.split(",")]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 3:
        parser.error(f"--agents: expected comma-separated integers >= 3, got {args.agents!r}")
    if args.repeat < 1:
        parser.error(f"--repeat: expected an integer >= 1, got {args.repeat}")
    runs: dict[str, list[dict[str, Any]]] = {str(n): [] for n in sizes}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp_dir:
        tmp = Path(tmp_dir)
        for r in range(args.repeat):
            for n in sizes:
                x = startup(n, tmp, r)
                runs[str(n)].append(x)
                print(f"  n={n:3d} run {r + 1}: startup {x['startup_s']:.2f} s (load {x['load_before']:.1f})",
                      flush=True)
    results = {"ticks": TICKS, "runs": runs}
    print(markdown({"results": results}))
    if args.json:
        record.write(args.json, "startup", results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
