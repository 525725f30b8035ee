#!/usr/bin/env python3
"""Flood: what a client putting garbage on every key of a real-time run at its maximum rate does to it.

Usage::

    python bench/flood.py [--spec specs/rectangle_2d.toml] [--flood-s 30] [--repeat 1] [--no-record] [--json FILE]

Three kinds of ``formation run SPEC --mode realtime`` (recording on unless ``--no-record``),
interleaved (A B C A B C ... with ``--repeat``, the machine drifts):

* ``quiet``: nobody else on the bus;
* ``flood``: a run without ``--secure``; ``--lead-s`` after its tick 0 (its first
  ``trajectory.npz`` checkpoint) a separate Zenoh client (``transport/flood.py``) puts garbage
  on every key the agents, the coordinator and the recorder listen to, and queries their
  queryables with garbage, as fast as it can for ``--flood-s`` seconds;
* ``secure``: the same flood against a ``--secure`` run; the client has no credentials, or an
  agent's user name with a wrong password (in turn), so the router refuses it: it keeps trying
  to connect, as fast as it can, for the same time.

Each run lasts ``--lead-s + --flood-s + --settle-s`` (the spec's duration is replaced), so the
flood ends before the run does. For each run: completed or not (the summary's ``status``, the
exit code), the stale-command and lost-reading fractions (``timing`` of ``summary.json``), the
messages rejected by the coordinator and the agents (``rejected_messages``) and by the recorder
(``recording.garbage_dropped``), the recording's status, what the flood did (puts per second,
connection attempts refused) and where the CPU went (seconds, by kind of process of the run, and
the flooding client's). For ``secure`` it also gives the difference of its stale-command fraction
from the quiet run of the same round, in percentage points. On one machine the flooding client
takes its CPU from the run; a client on another host would only load the router.

The default spec is the paper's rectangle. Its ``dt * lambda_max`` is 1.36 at dt = 0.01 (``formation
check``: stable for dt < 0.01475 s), and a sampled gradient loop whose commands come one period
late is unstable above 1, so a run whose commands go late in bursts (a flood, or the load of other
processes on the machine) can diverge (exit 4, "NOT completed"); ``--spec`` takes another.

Exit code: 0, or 1 if garbage reached a ``--secure`` run (a rejection counted, or the client got a
session). Ctrl-C stops the run in progress and its processes (exit 130).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from soak import sigterm_as_interrupt, stop_run
from watch import Watch, descendants

from coordinator.launcher import new_run_id
from formation.errors import SpecError
from formation.outputs import atomic_write_bytes
from formation.plugins import load_spec
from formation.spec_toml import dump_spec
from transport.flood import Flood, FloodReport
from transport.keys import KeySpace
from transport.processes import die_with_parent, router_port

ROOT = Path(__file__).resolve().parent.parent

KINDS = ("quiet", "flood", "secure")
#: Longest wait for a run's tick 0 (s): it only bounds a run that never starts.
START_TIMEOUT_S = 120.0


def spec_copy(spec: Path, seconds: float, tmp: Path) -> Path:
    """``spec`` with ``run.duration = seconds``, in ``tmp``."""
    loaded = load_spec(spec)
    path = tmp / spec.name
    path.write_text(dump_spec(loaded.with_overrides(run=replace(loaded.run, duration=seconds))))
    return path


def one_run(kind: str, spec: Path, out: Path, ids: list[int], *, record: bool, lead_s: float,
            flood_s: float) -> dict[str, Any]:
    """One run of ``kind``; its figures."""
    port = router_port()
    run_id = new_run_id()
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--mode", "realtime", "--quiet",
           "--port", str(port), "--run-id", run_id]
    cmd += [] if record else ["--no-record"]
    cmd += ["--secure"] if kind == "secure" else []
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, process_group=0,
                            preexec_fn=die_with_parent)
    flood: FloodReport | None = None
    pids: set[int] = set()
    watch = Watch(proc.pid)  # CPU of the run's processes, by role
    flooder_cpu = 0.0
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (out / "trajectory.npz").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        pids.update(descendants(proc.pid))
        if kind != "quiet" and proc.poll() is None:
            time.sleep(lead_s)
            logins = [None] if kind == "flood" else [None, ("agent-1", "not-the-password")]
            cpu0 = sum(os.times()[:2])
            flooder = Flood(f"tcp/127.0.0.1:{port}", KeySpace(run_id), ids, logins=logins).start()
            try:
                end = time.monotonic() + flood_s
                while time.monotonic() < end and proc.poll() is None:
                    time.sleep(0.1)
            finally:
                flood = flooder.stop()
                flooder_cpu = sum(os.times()[:2]) - cpu0  # (this process: the flood thread and its Zenoh session)
        _, err = proc.communicate()
    finally:
        stop_run(proc, pids)
        where = watch.stop()
    s: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        s = json.loads((out / "summary.json").read_text())
    timing = s.get("timing") or {}
    rejected = s.get("rejected_messages") or {}
    recording = s.get("recording") or {}
    return {
        "kind": kind, "exit_code": proc.returncode, "status": s.get("status"), "error": s.get("error"),
        "stderr": err.decode(errors="replace").strip().splitlines()[-1:] if err else [],
        "completed": s.get("status") == "completed" and proc.returncode == 0,
        "lost_agents": s.get("lost_agents"), "ticks": s.get("ticks"),
        "stale_command_fraction": timing.get("stale_command_fraction"),
        "lost_reading_fraction": timing.get("lost_reading_fraction"),
        "reading_age_ms": timing.get("reading_age_ms"), "latency_ms": s.get("latency_ms"),
        "rejected_messages": rejected,
        "rejected_total": sum(v for v in rejected.values() if isinstance(v, int)),
        "recorder_garbage": recording.get("garbage_dropped"), "recording": recording.get("status"),
        "max_distance_error": s.get("max_distance_error"), "converged": s.get("converged"),
        "cpu_s": where["cpu_s"],
        "flood": None if flood is None else {"puts": flood.puts, "queries": flood.queries,
                                             "puts_per_s": flood.puts_per_s, "attempts": flood.attempts,
                                             "refused": flood.refused, "connected": flood.connected,
                                             "seconds": flood.seconds, "cpu_s": flooder_cpu},
    }


def pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:6.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--spec", default=str(ROOT / "specs" / "rectangle_2d.toml"))
    parser.add_argument("--flood-s", type=float, default=30.0, help="seconds of flood in each flooded run")
    parser.add_argument("--lead-s", type=float, default=5.0, help="seconds of run before the flood starts")
    parser.add_argument("--settle-s", type=float, default=10.0, help="seconds of run after the flood")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of (quiet, flood, secure)")
    parser.add_argument("--no-record", action="store_true", help="runs without the recorder")
    parser.add_argument("--json", metavar="FILE", help="also write every run's figures to FILE")
    args = parser.parse_args()
    for flag, value in (("--flood-s", args.flood_s), ("--lead-s", args.lead_s), ("--settle-s", args.settle_s)):
        if not value > 0:
            parser.error(f"{flag}: expected seconds > 0, got {value}")
    if args.repeat < 1:
        parser.error(f"--repeat: expected at least 1, got {args.repeat}")
    spec_path = Path(args.spec)
    try:
        ids = [a.id for a in load_spec(spec_path).agents]
    except SpecError as err:
        parser.exit(2, f"flood: error: {err}\n")
    seconds = args.lead_s + args.flood_s + args.settle_s
    runs: list[dict[str, Any]] = []
    try:
        with sigterm_as_interrupt(), tempfile.TemporaryDirectory(prefix="bench-flood-") as tmp_dir:
            tmp = Path(tmp_dir)
            spec = spec_copy(spec_path, seconds, tmp)
            print(f"flood: {spec_path.name}, real time, {seconds:g} s per run ({args.lead_s:g} s, then "
                  f"{args.flood_s:g} s of flood, then {args.settle_s:g} s), recording "
                  f"{'off' if args.no_record else 'on'}, {args.repeat} round(s)", flush=True)
            for r in range(args.repeat):
                for kind in KINDS:
                    run = one_run(kind, spec, tmp / f"{kind}-{r}", ids, record=not args.no_record,
                                  lead_s=args.lead_s, flood_s=args.flood_s)
                    run["round"] = r
                    runs.append(run)
                    f = run["flood"]
                    said = "" if f is None else (f" flood: {f['puts_per_s']:.0f} puts/s, {f['queries']} queries, "
                                                 f"{f['refused']}/{f['attempts']} connection attempts refused, "
                                                 f"{f['cpu_s']:.1f} s CPU")
                    cpu = ", ".join(f"{r} {v:.1f}" for r, v in sorted(run["cpu_s"].items()))
                    print(f"  round {r + 1} {kind:<6}: {'completed' if run['completed'] else 'NOT completed'} "
                          f"(exit {run['exit_code']}, {run['status']}), stale {pct(run['stale_command_fraction'])} %, "
                          f"lost {pct(run['lost_reading_fraction'])} %, rejected {run['rejected_total']} + recorder "
                          f"{run['recorder_garbage']};{said}; run CPU s: {cpu}", flush=True)
    except KeyboardInterrupt:
        print("flood: interrupted; the run in progress is stopped", file=sys.stderr)
        return 130
    print()
    print(f"{'run':<7} {'completed':>9} | {'stale % best / median':>22} | {'lost % best / median':>21} | "
          f"{'rejected (median)':>17} {'recorder':>9} | {'flood puts/s':>12}")
    for kind in KINDS:
        mine = [x for x in runs if x["kind"] == kind]

        def cell(key: str, mine: list[dict[str, Any]] = mine) -> str:
            values = [100 * x[key] for x in mine if x[key] is not None]
            return f"{min(values):6.2f} / {statistics.median(values):6.2f}" if values else "-"

        rej = statistics.median(x["rejected_total"] for x in mine)
        garbage = [x["recorder_garbage"] for x in mine if x["recorder_garbage"] is not None]
        rate = [x["flood"]["puts_per_s"] for x in mine if x["flood"] is not None]
        done = sum(x["completed"] for x in mine)
        recorder = statistics.median(garbage) if garbage else "-"
        print(f"{kind:<7} {done:>4} of {len(mine):<2} | {cell('stale_command_fraction'):>22} "
              f"| {cell('lost_reading_fraction'):>21} | {rej:>17.0f} {recorder:>9} "
              f"| {statistics.median(rate) if rate else 0:>12.0f}")
    diffs = [100 * (c["stale_command_fraction"] - a["stale_command_fraction"])
             for a, c in zip([x for x in runs if x["kind"] == "quiet"], [x for x in runs if x["kind"] == "secure"],
                             strict=True)
             if a["stale_command_fraction"] is not None and c["stale_command_fraction"] is not None]
    if diffs:
        print(f"\nsecure - quiet, stale commands: {', '.join(f'{d:+.2f}' for d in diffs)} percentage points "
              f"(median {statistics.median(diffs):+.2f})")
    breached = [x for x in runs if x["kind"] == "secure" and (x["rejected_total"] or x["recorder_garbage"]
                                                              or (x["flood"] or {}).get("connected"))]
    if breached:
        print(f"flood: garbage reached {len(breached)} --secure run(s)", file=sys.stderr)
    if args.json:
        doc = {"spec": str(spec_path), "flood_s": args.flood_s, "lead_s": args.lead_s, "settle_s": args.settle_s,
               "record": not args.no_record, "runs": runs, "secure_minus_quiet_stale_pp": diffs,
               "machine": {"cores": os.cpu_count(), "time": time.strftime("%Y-%m-%d %H:%M"),
                           "load_average": os.getloadavg()}}
        atomic_write_bytes(Path(args.json), json.dumps(doc, indent=2).encode())
    return 1 if breached else 0


if __name__ == "__main__":
    sys.exit(main())
