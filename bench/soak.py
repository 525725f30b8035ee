#!/usr/bin/env python3
"""Soak: a long real-time run of 10 agents; does the memory of every process stay flat?

Usage::

    python bench/soak.py [--minutes 30] [--agents 10] [--no-record] [--every 5] [--limit-mb 5] [--json FILE]

Runs ``formation run SPEC --mode realtime`` (recording on, as a user runs it, unless
``--no-record``) on the triangulated strip of ``bench/formations.py`` with ``--agents`` agents,
dt = 0.01 s, for ``--minutes`` of simulated (= wall-clock) time. Every ``--every`` seconds it
reads the resident memory (``VmRSS`` of ``/proc/<pid>/status``) of every process of the run: the
router, the coordinator, the recorder and each agent. The run's time starts at its first
``trajectory.npz`` (tick 0, written before the run starts).

At the end it prints, per kind of process, the RSS after the warm-up (the first ``--warmup-s``,
default 10 % of the run, at most 60 s), the RSS at the end (the last sample before the last tick)
and the growth in between (MB; for the agents the one that grew most), with the slope of a line
fitted to the samples after the warm-up (MB per hour), then whether an agent was lost (the
summary's ``status`` and ``lost_agents``) and the real-time figures of ``summary.json``: the
stale-command and lost-reading fractions and the reading-age percentiles.

Exit code: 0 if every process grew by less than ``--limit-mb`` (5 MB; the recorder
``--recorder-limit-mb``, 30 MB) and the run completed with no agent lost (and its recording
complete), 1 otherwise (so the script is a check), 2 for bad usage, 130 on Ctrl-C. Whatever
happens (the end, a failure, Ctrl-C or SIGTERM of this script) the run's processes are stopped
and checked to be gone: the run gets a SIGTERM (it stops in order, as on Ctrl-C), then SIGKILL after a
grace period, and any process of it still there is killed; a SIGKILL of this script reaches the
run through ``PR_SET_PDEATHSIG``.

What a process keeps by design: the coordinator appends its trajectory to ``trajectory.stream``
every 0.25 s and holds only those rows (a bounded buffer), so its whole growth is checked; the
agents and the coordinator keep at most ``MAX_SAMPLES`` timing samples of each statistic, a
uniform sample of the whole run (``protocol/samples.py``: at most 0.8 MB each, 2.4 MB for an
agent). The recorder is checked against ``--recorder-limit-mb`` (30 MB): the Rerun SDK keeps an
entry of the file's manifest for every chunk written until the file is closed, so the recorder
writes the recording in segments (``recording/segments.py``) and holds at most a segment's
manifest. With recording on, the run must end with its recording ``complete``, and every segment
must pass ``rerun rrd verify``.
``--strict`` checks the whole growth of every process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from lockstep import spec_for
from record import write
from watch import descendants, role

from formation.errors import RunError
from recording.recorder import resident_mb
from recording.segments import segments_of
from recording.verify import verify_recording
from recording.viewer import stop
from transport.processes import die_with_parent, wait_gone

ROOT = Path(__file__).resolve().parent.parent

DT = 0.01
#: After the SIGTERM, how long the run gets to stop in order before it is killed (s).
STOP_GRACE_S = 30.0
#: Kinds of process, in the order of the table.
KINDS = ("router", "coordinator", "recorder", "agent")


def process_name(pid: int) -> str | None:
    """``router``, ``coordinator``, ``recorder`` or ``agent-<id>`` for a process of a run (None otherwise)."""
    kind = role(pid)
    if kind != "agent":
        return kind
    try:
        name = Path(f"/proc/{pid}/comm").read_text().strip()
        args = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return None
    if name.startswith("agent-"):  # forked by `formation agents` (the parent's command line): its name says
        return name
    return f"agent-{args[args.index('--id') + 1]}" if "--id" in args[:-1] else None


@dataclass
class Series:
    """RSS samples of one process: (seconds since the run's tick 0, MB)."""

    pid: int
    samples: list[tuple[float, float]] = field(default_factory=list)

    def at_or_after(self, t: float) -> tuple[float, float] | None:
        return next((s for s in self.samples if s[0] >= t), None)

    def last_before(self, t: float) -> tuple[float, float] | None:
        before = [s for s in self.samples if s[0] <= t]
        return before[-1] if before else None

    def slope_mb_per_h(self, t0: float, t1: float) -> float | None:
        pts = [s for s in self.samples if t0 <= s[0] <= t1]
        if len(pts) < 3:
            return None
        ts, ms = [p[0] for p in pts], [p[1] for p in pts]
        return 3600.0 * statistics.linear_regression(ts, ms).slope


def _interrupt(_signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block a SIGTERM of this script is a Ctrl-C (the same clean-up)."""
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def stop_run(proc: subprocess.Popen[bytes], pids: set[int]) -> list[int]:
    """SIGTERM to the run (it stops its children in order, as on Ctrl-C), SIGKILL after
    :data:`STOP_GRACE_S`; then each of ``pids`` (its processes) still alive 5 s later is killed.
    Returns the pids that had to be killed."""
    stop(proc, STOP_GRACE_S)
    left = wait_gone(list(pids), 5.0)  # (after a SIGKILL the children get SIGTERM from the run's death)
    for p in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    return left


def soak(spec: Path, out: Path, record: bool, every: float, duration: float, verbose: bool) -> dict[str, Any]:
    """Run the soak; returns the series, the run's exit code and its summary (None if there is none)."""
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--mode", "realtime", "--quiet"]
    cmd += [] if record else ["--no-record"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, process_group=0, preexec_fn=die_with_parent)
    series: dict[str, Series] = {}
    seen: set[int] = set()
    t0: float | None = None
    next_sample = 0.0
    interrupted = False
    try:
        while proc.poll() is None:
            now = time.monotonic()
            if t0 is None and (out / "trajectory.npz").exists():
                t0 = now  # the first checkpoint follows tick 0
                next_sample = now
            if now >= next_sample:
                for pid in descendants(proc.pid):
                    name = process_name(pid)
                    if name is None:
                        continue
                    seen.add(pid)
                    mb = resident_mb(pid)
                    if not math.isnan(mb) and t0 is not None:
                        s = series.setdefault(name, Series(pid))
                        if s.pid == pid:
                            s.samples.append((now - t0, mb))
                if t0 is not None:
                    next_sample += every
                    if verbose:
                        total = sum(s.samples[-1][1] for s in series.values() if s.samples)
                        print(f"  t = {now - t0:7.1f} s of {duration:.0f}: {len(series)} processes, "
                              f"{total:.1f} MB in all", flush=True)
            time.sleep(0.1 if t0 is None else min(0.5, max(0.0, next_sample - time.monotonic())))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # (a second Ctrl-C must not cut the clean-up short)
        try:
            killed = stop_run(proc, seen)
        finally:
            signal.signal(signal.SIGINT, previous)
    summary = None
    with contextlib.suppress(OSError, ValueError):
        summary = json.loads((out / "summary.json").read_text())
    return {"series": series, "exit_code": proc.returncode, "summary": summary, "killed": killed,
            "interrupted": interrupted, "started": t0 is not None}


#: Why the recorder has a limit of its own (without --strict).
RECORDER_UPSTREAM = "the file's manifest, up to a segment's worth: recording/segments.py"


def verified(path: Path) -> bool:
    """Whether ``rerun rrd verify`` passes on ``path``."""
    try:
        verify_recording(path)
    except RunError:
        return False
    return True


def report(result: dict[str, Any], duration: float, warmup: float, n: int, limit: float,
           strict: bool = False, recorder_limit: float = 30.0, record: bool = True) -> tuple[dict[str, Any], bool]:
    """The table (printed) and its JSON; whether the soak passed."""
    series: dict[str, Series] = result["series"]
    end = max((s.samples[-1][0] for s in series.values() if s.samples), default=0.0)
    end = min(end, duration)
    rows: dict[str, Any] = {}
    for name, s in series.items():
        a, b = s.at_or_after(warmup), s.last_before(end)
        if a is None or b is None or b[0] <= a[0]:
            rows[name] = {"pid": s.pid, "start_mb": None, "end_mb": None, "growth_mb": None, "slope_mb_per_h": None}
            continue
        rows[name] = {"pid": s.pid, "start_s": a[0], "start_mb": a[1], "end_s": b[0], "end_mb": b[1],
                      "growth_mb": b[1] - a[1], "slope_mb_per_h": s.slope_mb_per_h(a[0], b[0])}
    print(f"\nRSS (VmRSS) after a {warmup:.0f} s warm-up and at the end ({end:.0f} s), MB:")
    print(f"{'process':<12} {'count':>5} {'start':>8} {'end':>8} {'growth':>8} {'MB/h':>8}   worst")
    ok = True
    kinds: dict[str, Any] = {}
    for kind in KINDS:
        names = [m for m in rows if m == kind or m.startswith(f"{kind}-")]
        have = [m for m in names if rows[m]["growth_mb"] is not None]
        if not names:
            if kind == "recorder" and not record:
                continue
            print(f"{kind:<12} {0:>5} {'(no such process found)':>26}")
            ok = False  # (a process the soak cannot see is not a process that stayed flat)
            continue
        if not have:
            print(f"{kind:<12} {len(names):>5} {'(too few samples)':>26}")
            ok = False
            continue
        worst = max(have, key=lambda m: rows[m]["growth_mb"])
        start = statistics.median(rows[m]["start_mb"] for m in have)
        stop = statistics.median(rows[m]["end_mb"] for m in have)
        growth = rows[worst]["growth_mb"]
        slope = rows[worst]["slope_mb_per_h"]
        kinds[kind] = {"count": len(names), "start_mb_median": start, "end_mb_median": stop,
                       "growth_mb_max": growth, "worst": worst, "slope_mb_per_h_of_worst": slope}
        note = worst if kind == "agent" else ""
        checked, allowed = growth, limit
        if kind == "coordinator":
            note = "(the trajectory streams to disk: a bounded buffer)"
        if kind == "recorder" and not strict:
            allowed = recorder_limit
            note = f"(limit {recorder_limit:g} MB: {RECORDER_UPSTREAM})"
        kinds[kind]["checked_growth_mb"] = checked
        kinds[kind]["limit_mb"] = allowed
        ok &= checked < allowed
        slope_text = f"{slope:8.2f}" if slope is not None else f"{'-':>8}"
        print(f"{kind:<12} {len(names):>5} {start:8.1f} {stop:8.1f} {growth:8.2f} {slope_text}   {note}")
    s = result["summary"]
    doc: dict[str, Any] = {"processes": rows, "kinds": kinds, "exit_code": result["exit_code"],
                           "killed_after_the_run": result["killed"], "interrupted": result["interrupted"]}
    if s is None:
        print("\nno summary.json: the run did not finish")
        return doc, False
    timing = s.get("timing") or {}
    ages = timing.get("reading_age_ms") or {}
    lost = s.get("lost_agents") or {}
    doc["run"] = {"status": s.get("status"), "lost_agents": lost, "ticks": s.get("ticks"),
                  "stale_command_fraction": timing.get("stale_command_fraction"),
                  "lost_reading_fraction": timing.get("lost_reading_fraction"), "reading_age_ms": ages,
                  "recording": (s.get("recording") or {}).get("status"),
                  "recorder_rss_mb": (s.get("recording") or {}).get("recorder_rss_mb")}
    ok &= s.get("status") == "completed" and not lost
    if record:
        ok &= doc["run"]["recording"] == "complete"
        segments = result["segments"]
        doc["run"]["segments"] = segments
        ok &= bool(segments) and all(seg["verified"] for seg in segments)
    print(f"\nrun: status {s.get('status')}, {s.get('ticks')} ticks, lost agents: {lost or 'none'}, "
          f"recording {doc['run']['recording']}")
    if record:
        size = sum(seg["mb"] for seg in result["segments"])
        bad = [seg["file"] for seg in result["segments"] if not seg["verified"]]
        print(f"recording: {len(result['segments'])} segments, {size:.1f} MB, "
              f"{'each verified' if not bad else 'NOT verified: ' + ', '.join(bad)}")
    if timing:
        print(f"stale commands {100 * (timing['stale_command_fraction'] or 0):.3f} %, lost readings "
              f"{100 * (timing['lost_reading_fraction'] or 0):.3f} %; "
              f"reading age ms: median {ages.get('median', 0):.2f}, "
              f"p90 {ages.get('p90', 0):.2f}, p99 {ages.get('p99', 0):.2f}, max {ages.get('max', 0):.2f}")
    if result["killed"]:
        print(f"processes still there after the run, killed: {result['killed']}")
        ok = False
    return doc, ok


def markdown(doc: dict[str, Any]) -> str:
    """The section of docs/performance.md for a results document of this script (:mod:`record`)."""
    r = doc["results"]
    run = r.get("run") or {}
    lines = ["## Long runs (`bench/soak.py`)", "",
             f"{r['agents']} agents (the triangulated strip) in real time at dt = {DT} s for {r['minutes']:g} minutes, "
             f"recording {'on' if r['record'] else 'off'}; resident memory (VmRSS) every {r['every_s']:g} s, after a "
             f"{r['warmup_s']:.0f} s warm-up and at the end of the run:", "",
             "| process | count | start MB (median) | end MB (median) | largest growth MB | its slope MB/h "
             "| limit MB |",
             "|---|---|---|---|---|---|---|"]
    for kind in KINDS:
        k = r["kinds"].get(kind)
        if k is None:
            if kind != "recorder" or r["record"]:
                lines.append(f"| {kind} | not sampled | | | | | |")
            continue
        slope = k.get("slope_mb_per_h_of_worst")
        lines.append(f"| {kind} | {k['count']} | {k['start_mb_median']:.1f} | {k['end_mb_median']:.1f} | "
                     f"{k['growth_mb_max']:.2f} | {'-' if slope is None else f'{slope:.2f}'} | {k['limit_mb']:g} |")
    lines.append("")
    segments = run.get("segments") or []
    if segments:
        size = sum(seg["mb"] for seg in segments)
        verified = "each verified" if all(seg["verified"] for seg in segments) else "NOT all verified"
        lines.append(f"The recording: status {run.get('recording')}, {len(segments)} segments, {size:.0f} MB "
                     f"({verified} by `rerun rrd verify`).")
    ages = run.get("reading_age_ms") or {}
    stale, lost = run.get("stale_command_fraction"), run.get("lost_reading_fraction")
    if stale is not None and lost is not None:
        lines.append(f"The run: {run.get('status')}, {run.get('ticks')} ticks, lost agents: "
                     f"{run.get('lost_agents') or 'none'}; stale commands {100 * stale:.3f} %, lost readings "
                     f"{100 * lost:.3f} %, reading age median {ages.get('median', 0):.2f} ms, p99 "
                     f"{ages.get('p99', 0):.2f} ms.")
    if r.get("note"):
        lines.append(r["note"])
    load = r.get("load_average")
    verdict = "yes" if r["passed"] else "no"
    at_end = f" (load average at the end {load[0]:.1f})." if load else "."
    lines.append(f"Passed (the processes sampled, the run and its recording): {verdict}{at_end}")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--minutes", type=float, default=30.0, help="length of the run (simulated = wall time)")
    parser.add_argument("--agents", type=int, default=10, help="agents of the strip formation (>= 3)")
    parser.add_argument("--no-record", action="store_true", help="run without the recorder (formation run --no-record)")
    parser.add_argument("--every", type=float, default=5.0, help="seconds between two RSS samples")
    parser.add_argument("--warmup-s", type=float, default=None,
                        help="seconds of the run before the start sample (default: 10 %% of the run, at most 60)")
    parser.add_argument("--limit-mb", type=float, default=5.0, help="largest growth of a process that passes")
    parser.add_argument("--recorder-limit-mb", type=float, default=30.0,
                        help="largest growth of the recorder that passes (default 30: rerun-io/rerun#12623)")
    parser.add_argument("--strict", action="store_true",
                        help="check the recorder against --limit-mb too")
    parser.add_argument("--json", metavar="FILE", help="also write the results (with every sample) to FILE")
    parser.add_argument("--verbose", action="store_true", help="a line per sample")
    args = parser.parse_args()
    for flag, value, low in (("--minutes", args.minutes, 0.1), ("--every", args.every, 0.1)):
        if not value >= low:
            parser.error(f"{flag}: expected a number >= {low}, got {value}")
    if args.agents < 3:
        parser.error(f"--agents: expected at least 3 agents, got {args.agents}")
    duration = 60.0 * args.minutes
    warmup = min(60.0, 0.1 * duration) if args.warmup_s is None else args.warmup_s
    if not 0 <= warmup < duration:
        parser.error(f"--warmup-s: expected seconds in [0, {duration:g}), got {warmup}")
    with sigterm_as_interrupt(), tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp_dir:
        tmp = Path(tmp_dir)
        spec = spec_for(args.agents, round(duration / DT), tmp)
        print(f"soak: {args.agents} agents, real time at dt = {DT} s for {duration:.0f} s, recording "
              f"{'off' if args.no_record else 'on'}, RSS every {args.every:g} s", flush=True)
        result = soak(spec, tmp / "out", not args.no_record, args.every, duration, args.verbose)
        result["segments"] = [{"file": seg.name, "mb": seg.stat().st_size / 1e6, "verified": verified(seg)}
                              for seg in segments_of(tmp / "out" / "recording.rrd")]
    doc, ok = report(result, duration, warmup, args.agents, args.limit_mb, args.strict, args.recorder_limit_mb,
                     not args.no_record)
    doc.update({"agents": args.agents, "minutes": args.minutes, "record": not args.no_record, "every_s": args.every,
                "warmup_s": warmup, "limit_mb": args.limit_mb, "passed": ok,
                "series": {name: s.samples for name, s in result["series"].items()},
                "load_average": os.getloadavg()})
    if args.json:
        write(args.json, "soak", doc)
    if result["interrupted"]:
        print("soak: interrupted; the run's processes are stopped", file=sys.stderr)
        return 130
    print(f"\nsoak: {'passed' if ok else 'FAILED'} (growth limit {args.limit_mb:g} MB, no agent lost)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
