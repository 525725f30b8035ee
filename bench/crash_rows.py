#!/usr/bin/env python3
"""How much of a run a SIGKILLed coordinator loses: the rows on disk against the kill's instant.

Usage::

    python bench/crash_rows.py [--after 20] [--repeat 3] [--json FILE]

Starts ``formation router`` and a long lockstep ``formation run --connect ... --no-record`` of
the paper's rectangle, follows the truth feed of agent 1 (a Zenoh subscriber in this process:
when each tick's truth was seen), and ``--after`` seconds into the run SIGKILLs the coordinator.
``formation run`` then turns what the coordinator had appended to ``trajectory.stream`` into
``trajectory.npz``. Reported per repetition: the ticks the run reached (the last truth seen), the
rows on disk, and ``lost_s``, the time between the truth of the first tick *not* on disk and the
kill (0 when every tick seen is on disk): the part of the run the crash lost, which the
coordinator's appends every 0.25 s (``coordinator.outputs.FLUSH_S``) bound by about 0.35 s on an
idle machine (an append, plus at most one housekeeping period of 0.1 s). ``equal_prefix``: the
rows equal the reference simulator's first rows bit for bit.

Exit code 0 when every repetition lost at most 0.5 s and its rows equal the reference, 1
otherwise. Processes: the run gets SIGTERM at the end (it stops its children), the router too.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import record

from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from recording.viewer import stop
from transport.keys import KeySpace
from transport.processes import children, die_with_parent, free_port

SPEC = record.ROOT / "specs" / "rectangle_2d.toml"
PORTS = (26000, 26399)
LIMIT_S = 0.5


def coordinator_of(run: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid in children(run):
            try:
                args = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"coordinator" in args:
                return pid
        time.sleep(0.05)
    raise TimeoutError("no coordinator process")


def once(tmp: Path, after_s: float, rep: int) -> dict[str, Any]:
    import zenoh

    from transport.session import client_options, open_session

    doc = SPEC.read_text().replace("duration = 60.0", "duration = 100000.0")  # far longer than the bench waits
    spec = tmp / f"long{rep}.toml"
    spec.write_text(doc)
    out = tmp / f"out{rep}"
    endpoint = f"tcp/127.0.0.1:{free_port(within=PORTS)}"
    run_id = f"crash-{rep}-{int(time.time())}"
    router = subprocess.Popen([sys.executable, "-m", "formation", "router", "--listen", endpoint, "--quiet"],
                              preexec_fn=die_with_parent)
    seen: dict[int, float] = {}
    lock = threading.Lock()
    try:
        time.sleep(1.0)  # (the router binds its port; the session below retries until it does)
        with open_session(client_options([endpoint], None)) as session:
            def on_truth(sample: zenoh.Sample) -> None:
                tick = int.from_bytes(sample.payload.to_bytes()[8:12], "little")  # (docs/protocol.md: truth record)
                with lock:
                    seen.setdefault(tick, time.monotonic())

            session.declare_subscriber(KeySpace(run_id).truth(1), on_truth)
            run = subprocess.Popen([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out),
                                    "--connect", endpoint, "--run-id", run_id, "--no-record", "--quiet"],
                                   stderr=subprocess.PIPE, text=True, preexec_fn=die_with_parent)
            try:
                coordinator = coordinator_of(run.pid)
                while True:
                    with lock:
                        started = seen.get(0)
                    if started is not None:
                        break
                    if run.poll() is not None:
                        raise RuntimeError(f"the run exited with {run.returncode} before tick 0")
                    time.sleep(0.01)
                time.sleep(max(0.0, started + after_s - time.monotonic()))
                signal_at = time.monotonic()
                os.kill(coordinator, signal.SIGKILL)
                run.communicate(timeout=120)
            finally:
                stop(run)
    finally:
        stop(router)
    with np.load(out / "trajectory.npz") as f:
        p = f["p"]
    rows = int(p.shape[0])
    with lock:
        last_seen = max(seen)
        first_missing = seen.get(rows)  # tick `rows` is the first one not on disk
    lost = 0.0 if first_missing is None else max(0.0, signal_at - first_missing)
    ref = simulate(compile_model(load_spec(spec)), ticks=rows - 1)
    equal = bool(ref.p.shape == p.shape and np.array_equal(ref.p, p))
    return {"after_s": after_s, "ticks_seen": last_seen, "rows": rows, "lost_s": lost, "equal_prefix": equal}


def markdown(doc: dict[str, Any]) -> str:
    runs = doc["results"]["runs"]
    lines = ["## Crash: rows a SIGKILLed coordinator leaves", "",
             "A lockstep run of the rectangle, its coordinator SIGKILLed after "
             f"{runs[0]['after_s']:g} s; `lost_s`: from the truth of the first tick not on disk to the kill "
             f"(limit {LIMIT_S} s).", "",
             "| ticks seen | rows on disk | lost (s) | equal to the reference |", "|---|---|---|---|"]
    lines += [f"| {r['ticks_seen']} | {r['rows']} | {r['lost_s']:.3f} | {'yes' if r['equal_prefix'] else 'no'} |"
              for r in runs]
    lines += ["", f"lost_s min / median / max: {record.spread([r['lost_s'] for r in runs], '{:.3f}')}"]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--after", type=float, default=20.0, help="seconds into the run before the kill (default 20)")
    parser.add_argument("--repeat", type=int, default=3, help="repetitions (default 3)")
    parser.add_argument("--json", metavar="FILE", help="write the results (bench/record.py) to FILE")
    args = parser.parse_args()
    if not args.after > 0:
        parser.error(f"--after: expected a number > 0, got {args.after:g}")
    if args.repeat < 1:
        parser.error(f"--repeat: expected an integer >= 1, got {args.repeat}")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeat):
            r = once(Path(tmp), args.after, rep)
            print(f"run {rep + 1}: {r['ticks_seen']} ticks seen, {r['rows']} rows on disk, lost {r['lost_s']:.3f} s, "
                  f"equal to the reference: {r['equal_prefix']}", flush=True)
            runs.append(r)
    if args.json:
        record.write(args.json, "crash_rows", {"runs": runs, "limit_s": LIMIT_S})
    return 0 if all(r["lost_s"] <= LIMIT_S and r["equal_prefix"] for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
