"""Time a 100-run reference sweep of the paper's rectangle and check it is deterministic.

    /work/venv/bin/python bench/sweep.py [--jobs N] [--out DIR]

Runs ``formation sweep specs/rectangle_2d.toml --noise 0,0.01,0.02,0.05,0.1 --delay 0,2,5,10
--seeds 5 --no-report`` (5 x 4 x 5 = 100 runs of the spec's full 60 s = 6000 ticks) twice into
two fresh directories, prints the wall time of each and whether the two ``results.csv`` files are
byte-identical (exit 1 if not).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GRID = ["--noise", "0,0.01,0.02,0.05,0.1", "--delay", "0,2,5,10", "--seeds", "5", "--no-report", "--quiet"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, help="parent directory of the two sweeps (default: a temporary one)")
    args = parser.parse_args()
    parent = args.out or Path(tempfile.mkdtemp(prefix="sweep-bench-"))
    files = []
    for name in ("first", "second"):
        out = parent / name
        cmd = [sys.executable, "-m", "formation", "sweep", str(ROOT / "specs" / "rectangle_2d.toml"), *GRID,
               "--jobs", str(args.jobs), "--out", str(out)]
        start = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT)
        elapsed = time.perf_counter() - start
        rows = (out / "results.csv").read_text().count("\n") - 1
        print(f"{name}: {rows} runs in {elapsed:.1f} s with {args.jobs} jobs (the whole command)")
        files.append((out / "results.csv").read_bytes())
    same = files[0] == files[1]
    print(f"results.csv identical: {same}  ({parent})")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
