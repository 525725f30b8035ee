#!/usr/bin/env python3
"""What recording costs a distributed run: lockstep ticks/s with and without, and each process's memory.

Usage::

    python bench/recording_overhead.py [--spec specs/rectangle_2d.toml] [--ticks 3000] [--reps 3] [--json FILE]

Runs ``formation run SPEC`` with recording (the run's recorder writes ``recording.rrd`` from the
agents' telemetry and the coordinator's world batches) and with ``--no-record``, interleaved
(A B A B ...: the machine drifts), and reports ticks/s of the coordinator's tick loop (best and
median) and their ratio. During every recorded run it samples the resident memory of each child
process from ``/proc`` and reports the peak per role (agents, coordinator, recorder, router).
``--json FILE`` writes the figures through ``bench/record.py`` (with the rerun-sdk version).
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
import threading
from pathlib import Path
from typing import Any

from watch import descendants, role

from recording.recorder import resident_mb

ROOT = Path(__file__).resolve().parent.parent


def run(spec: Path, out: Path, record: bool) -> tuple[float, dict[str, float]]:
    """ticks/s of one run, and the peak RSS (MB) per role of its children (only when ``record``)."""
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--quiet"]
    if not record:
        cmd.append("--no-record")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    peaks: dict[str, float] = {}
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.2):
            for pid in descendants(proc.pid):
                kind = role(pid)
                if kind is not None:  # (resident_mb is NaN for a process gone meanwhile: max keeps the peak)
                    peaks[kind] = max(peaks.get(kind, 0.0), resident_mb(pid))

    thread = threading.Thread(target=sample, daemon=True)
    if record:
        thread.start()
    _, err = proc.communicate(timeout=1800)
    done.set()
    if proc.returncode != 0:
        raise RuntimeError(f"formation run failed ({proc.returncode}): {err.strip()[-400:]}")
    summary = json.loads((out / "summary.json").read_text())
    if record and summary["recording"]["status"] != "complete":
        raise RuntimeError(f"the recording is not complete: {summary['recording']}")
    return float(summary["ticks_per_s"]), peaks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--spec", type=Path, default=ROOT / "specs" / "rectangle_2d.toml")
    parser.add_argument("--ticks", type=int, default=3000, help="ticks per run (default 3000)")
    parser.add_argument("--reps", type=int, default=3, help="interleaved pairs of runs (default 3)")
    parser.add_argument("--json", metavar="FILE", help="write the results (bench/record.py) to FILE")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-recording-") as tmp_dir:
        tmp = Path(tmp_dir)
        text = args.spec.read_text()
        dt = float(re.search(r"(?m)^dt\s*=\s*([0-9.eE+-]+)", text).group(1))  # type: ignore[union-attr]
        spec = tmp / "spec.toml"
        spec.write_text(re.sub(r"(?m)^duration\s*=.*$", f"duration = {args.ticks * dt!r}", text))
        rates: dict[bool, list[float]] = {True: [], False: []}
        peaks: dict[str, float] = {}
        for r in range(args.reps):
            for record in ((True, False) if r % 2 == 0 else (False, True)):
                rate, peak = run(spec, tmp / f"out-{r}-{record}", record)
                rates[record].append(rate)
                for kind, mb in peak.items():
                    peaks[kind] = max(peaks.get(kind, 0.0), mb)
                print(f"  run {r + 1} {'with   ' if record else 'without'} recording: {rate:7.1f} ticks/s "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
    on, off = rates[True], rates[False]
    print()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{args.spec.name}, {args.ticks} ticks, {args.reps} interleaved pairs")
    print(f"ticks/s with recording: best {max(on):.1f}, median {statistics.median(on):.1f}")
    print(f"ticks/s without:        best {max(off):.1f}, median {statistics.median(off):.1f}")
    median_ratio = statistics.median(on) / statistics.median(off)
    print(f"ratio with / without:   best {max(on) / max(off):.2f}, median {median_ratio:.2f}")
    print("peak RSS with recording (MB): " + ", ".join(f"{role} {mb:.0f}" for role, mb in sorted(peaks.items())))
    if args.json:
        import record as bench_record  # (bench/record.py; `record` is the loop's flag above)

        bench_record.write(args.json, "recording_overhead", {
            "spec": args.spec.name, "ticks": args.ticks, "with_recording": on, "without": off,
            "ratio_best": max(on) / max(off), "ratio_median": median_ratio, "peak_rss_mb": peaks})
    return 0


def markdown(doc: dict[str, Any]) -> str:
    """docs/performance.md's section for a ``--json`` document."""
    import record

    r = doc["results"]
    lines = ["## Recording overhead", "",
             f"Lockstep `formation run` of `{r['spec']}`, {r['ticks']} ticks, with and without recording "
             "(interleaved); ticks/s of the coordinator's tick loop.", "",
             "| | ticks/s |", "|---|---|",
             f"| with recording | {record.spread(r['with_recording'], '{:.1f}')} |",
             f"| without | {record.spread(r['without'], '{:.1f}')} |",
             f"| ratio (best, median) | {r['ratio_best']:.2f}, {r['ratio_median']:.2f} |", "",
             "Peak RSS with recording (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["peak_rss_mb"].items()))]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
