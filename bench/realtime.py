#!/usr/bin/env python3
"""Real time at dt = 0.01: how many commands miss the coordinator's instant, how many readings are lost.

Usage::

    python bench/realtime.py [--agents 4,10,20] [--repeat 3] [--seconds 10] [--hogs 0,2] [--json FILE]

For every size and load (``--hogs``: that many busy-looping processes beside the run), in the same
run and interleaved (the machine drifts), best and median of ``--repeat`` runs:

* ``emulator``: ``formation run SPEC --mode realtime --no-record``: the stale-command fraction
  (``timing.stale_command_fraction``: commands that missed the coordinator's integration instant,
  applied one period late), the lost-reading fraction (``timing.lost_reading_fraction``: readings
  with nothing new at the agent's sampling instant, held), message latency and reading ages, and
  how far from the target it ends compared with the reference simulator on the same spec;
* ``pattern``: ``bench/zenoh_pattern.py --design push --realtime 0.01`` on the spec's graph: the
  bare pattern (no numpy, no validation) run against the wall clock with the same rules (the
  coordinator integrates every dt with each agent's newest command; an agent samples when its
  neighbours' positions are in or half a period after its truth arrived).

Where the period goes (emulator runs): CPU per tick of each kind of process (ms), the time the
processes spent runnable but waiting for a core (run-queue wait per tick, ``/proc/<pid>/schedstat``),
and the number of runnable processes (``procs_running`` of ``/proc/stat``, sampled every 20 ms);
and, for every run, the share of the machine's CPU time a hypervisor stole (``steal`` of
``/proc/stat``): on a shared VM it swings from 0 to 40 % within an hour, and the figures with it.
Specs: the paper's rectangle for 4 agents, triangulated strips (``bench/formations.py``) otherwise.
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
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from lockstep import (  # noqa: E402
    graph_file,
    int_list,
    positive,
    spec_for,
    stolen,
    stolen_range,
)
from record import cpu_model, machine  # noqa: E402

from coordinator.steal import cpu_time, stolen_since  # noqa: E402
from formation.analysis import analyse  # noqa: E402
from formation.metrics import target_errors  # noqa: E402
from formation.model import compile_model  # noqa: E402
from formation.plugins import load_spec  # noqa: E402
from formation.reference import simulate  # noqa: E402

DT = 0.01
HZ = os.sysconf("SC_CLK_TCK")


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(x) for t in os.listdir(f"/proc/{p}/task")
                    for x in Path(f"/proc/{p}/task/{t}/children").read_text().split()]
        except OSError:
            continue
        out += kids
        todo += kids
    return out


def role(pid: int) -> str | None:
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for name in (b"router", b"coordinator", b"recorder"):
        if name in args:
            return name.decode()
    return "agent" if b"agent" in args or b"--id" in args else None


def cpu_and_wait(pid: int) -> tuple[float, float]:
    """(CPU s, run-queue wait s) of a process so far."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rfind(")") + 2:].split()
        cpu = (int(fields[11]) + int(fields[12])) / HZ
        wait = sum(int(Path(f"/proc/{pid}/task/{t}/schedstat").read_text().split()[1])
                   for t in os.listdir(f"/proc/{pid}/task")) * 1e-9
    except (OSError, IndexError):
        return 0.0, 0.0
    return cpu, wait


def procs_running() -> int:
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("procs_running"):
            return int(line.split()[1])
    return 0


#: Watch: the run's processes are read every this many 20 ms samples of the runnable count. Reading
#: every thread of every process every 20 ms cost this watcher 1.97 ms of CPU per tick of a 10-agent
#: run (0.31 ms now), taken from the run it watched; the bare pattern, not watched, had it to itself.
PROCESS_EVERY = 25


class Watch:
    """Samples the children of ``pid``: the runnable count every 20 ms, each process's CPU and
    run-queue wait every 0.5 s (:data:`PROCESS_EVERY`).

    The rates are taken over the middle half of the run's wall time, so start-up (interpreter,
    imports, session, discovery: about 0.3 s of CPU per process) and the end are left out. Counted
    in, as this script did before, they added about 0.2 ms per tick to each agent of a 1 000-tick
    run.
    """

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.samples: dict[int, list[tuple[float, float, float]]] = {}  # pid -> (time, cpu s, wait s)
        self.roles: dict[int, str] = {}
        self.running: list[tuple[float, int]] = []
        self.own_cpu_rate = 0.0  # this watcher's own CPU, s per s
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        turn = 0
        started, cpu0 = time.monotonic(), time.thread_time()
        while not self.done.wait(0.02):
            self.own_cpu_rate = (time.thread_time() - cpu0) / max(time.monotonic() - started, 1e-9)
            now = time.monotonic()
            self.running.append((now, procs_running()))
            turn += 1
            if turn % PROCESS_EVERY:
                continue
            for pid in descendants(self.pid):
                r = self.roles.get(pid) or role(pid)
                if r is not None:
                    self.roles[pid] = r
                    cpu, wait = cpu_and_wait(pid)
                    self.samples.setdefault(pid, []).append((now, cpu, wait))

    def stop(self) -> dict[str, Any]:
        """CPU per role and the summed run-queue wait, in s per s of wall time over the middle half
        (``cpu_rate``, ``runqueue_wait_rate``), and each role's CPU s over the processes' lives (``cpu_s``)."""
        self.done.set()
        self.thread.join()
        cpu_s: dict[str, float] = {}
        for pid, series in self.samples.items():
            cpu_s[self.roles[pid]] = cpu_s.get(self.roles[pid], 0.0) + series[-1][1]
        times = [t for series in self.samples.values() for t, _, _ in series]
        if not times:
            return {"cpu_rate": {}, "count": {}, "runqueue_wait_rate": 0.0, "procs_running_mean": 0.0,
                    "procs_running_max": 0, "cpu_s": cpu_s, "watch_cpu_rate": self.own_cpu_rate}
        first, last = min(times), max(times)
        lo, hi = first + 0.25 * (last - first), first + 0.75 * (last - first)
        cpu_rate: dict[str, float] = {}
        count: dict[str, int] = {}
        wait_rate = 0.0
        for pid, series in self.samples.items():
            mid = [x for x in series if lo <= x[0] <= hi]
            if len(mid) < 2 or mid[-1][0] <= mid[0][0]:
                continue
            span = mid[-1][0] - mid[0][0]
            r = self.roles[pid]
            cpu_rate[r] = cpu_rate.get(r, 0.0) + (mid[-1][1] - mid[0][1]) / span
            count[r] = count.get(r, 0) + 1
            wait_rate += (mid[-1][2] - mid[0][2]) / span
        running = [n for t, n in self.running if lo <= t <= hi] or [0]
        return {"cpu_rate": cpu_rate, "count": count, "runqueue_wait_rate": wait_rate,
                "procs_running_mean": statistics.mean(running), "procs_running_max": max(running), "cpu_s": cpu_s,
                "watch_cpu_rate": self.own_cpu_rate}


def emulator(spec: Path, out: Path) -> dict[str, Any]:
    before = cpu_time()
    proc = subprocess.Popen([sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--mode",
                             "realtime", "--no-record", "--quiet"], stderr=subprocess.PIPE, text=True)
    watch = Watch(proc.pid)
    _, err = proc.communicate(timeout=1800)
    where = watch.stop()
    steal = stolen_since(before)
    if proc.returncode != 0:
        raise RuntimeError(f"formation run failed ({proc.returncode}): {err.strip()[-400:]}")
    s: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return {"stale": s["timing"]["stale_command_fraction"], "lost": s["timing"]["lost_reading_fraction"],
            "latency_ms": s["latency_ms"], "reading_age_ms": s["timing"]["reading_age_ms"],
            "final_target_error": s["final_target_error"],
            "cpu_ms_per_tick": {r: 1e3 * DT * v for r, v in where["cpu_rate"].items()},
            "processes": where["count"],
            "runqueue_wait_ms_per_tick": 1e3 * DT * where["runqueue_wait_rate"],
            "watch_cpu_ms_per_tick": 1e3 * DT * where["watch_cpu_rate"],
            "procs_running": (where["procs_running_mean"], where["procs_running_max"]), "steal": steal}


def pattern(n: int, ticks: int, graph: Path) -> dict[str, Any]:
    before = cpu_time()
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "zenoh_pattern.py"), "--agents", str(n), "--ticks",
                           str(ticks), "--design", "push", "--realtime", str(DT), "--graph", str(graph)],
                          capture_output=True, text=True, timeout=1800, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"zenoh_pattern failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    r: dict[str, Any] = json.loads(lines[-1])
    return {"stale": r["stale_command_fraction"], "lost": r["lost_reading_fraction"],
            "latency_ms": r["command_latency_ms"], "steal": stolen_since(before)}


def hogs(count: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--agents", default="4,10,20")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated (= wall) seconds per run")
    parser.add_argument("--hogs", default="0,2", help="loads to run under: busy-looping processes beside the run")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args()
    sizes = int_list(parser, "--agents", args.agents, 3)  # (the strip has at least 3 agents)
    loads = int_list(parser, "--hogs", args.hogs, 0)
    positive(parser, "--repeat", args.repeat)
    positive(parser, "--seconds", args.seconds, DT)
    ticks = round(args.seconds / DT)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp_dir:
        tmp = Path(tmp_dir)
        for n in sizes:
            spec = spec_for(n, ticks, tmp)
            graph = graph_file(spec)
            model = compile_model(load_spec(spec))
            ref_error = float(target_errors(model, analyse(model.spec).target, simulate(model).p[-1:])[0])
            for load in loads:
                runs: list[dict[str, Any]] = []
                for r in range(args.repeat):
                    busy = hogs(load)
                    try:
                        emu = emulator(spec, tmp / f"out-{n}-{load}-{r}")
                        pat = pattern(n, ticks, graph)
                    finally:
                        for h in busy:
                            h.kill()
                            h.wait()
                    runs.append({"emulator": emu, "pattern": pat})
                    print(f"  n={n:2d} hogs={load} run {r + 1}: emulator stale {100 * emu['stale']:6.2f} % "
                          f"lost {100 * emu['lost']:6.2f} %   pattern stale {100 * pat['stale']:6.2f} % "
                          f"lost {100 * pat['lost']:6.2f} %   final |p-p*| {emu['final_target_error']:.2e} "
                          f"(reference {ref_error:.2e})   steal {stolen(emu['steal'])} / {stolen(pat['steal'])}",
                          flush=True)
                results[f"{n}/{load}"] = {"agents": n, "hogs": load, "reference_final_target_error": ref_error,
                                          "runs": runs}
    print()
    steals = [x[kind]["steal"] for entry in results.values() for x in entry["runs"] for kind in ("emulator", "pattern")]
    print(f"machine: {cpu_model()}, {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"dt = {DT} s, {ticks} ticks per run, {args.repeat} interleaved runs: best / median")
    print(f"CPU time stolen by the hypervisor during the runs: {stolen_range(steals)} "
          "(0 on bare metal; a run with more than a few % says more about its neighbours than about it)")
    print(f"{'agents':>6} {'hogs':>4} | {'emu stale %':>13} {'emu lost %':>13} | {'push stale %':>13} "
          f"{'push lost %':>13} | {'emu latency ms p50/p99':>22} {'reading age p50/p99':>20} | "
          f"{'final |p-p*| emu / ref':>24}")
    for entry in results.values():
        runs = entry["runs"]

        def cell(kind: str, key: str, runs: list[dict[str, Any]] = runs) -> str:
            values = [100 * x[kind][key] for x in runs]
            return f"{min(values):5.2f} / {statistics.median(values):5.2f}"

        lat = runs[0]["emulator"]["latency_ms"]
        age = runs[0]["emulator"]["reading_age_ms"]
        finals = [x["emulator"]["final_target_error"] for x in runs]
        print(f"{entry['agents']:>6} {entry['hogs']:>4} | {cell('emulator', 'stale'):>13} "
              f"{cell('emulator', 'lost'):>13} | {cell('pattern', 'stale'):>13} {cell('pattern', 'lost'):>13} | "
              f"{lat['median']:>9.2f} / {lat['p99']:>8.2f} {age['median']:>9.2f} / {age['p99']:>7.2f} | "
              f"{statistics.median(finals):>10.2e} / {entry['reference_final_target_error']:.2e}")
    print()
    print("where the period goes (emulator, median run, over the middle half of the run): CPU ms per tick by role "
          "(per process in brackets), run-queue wait ms per tick (all processes), runnable processes mean / max")
    for entry in results.values():
        runs = entry["runs"]
        med = sorted(runs, key=lambda x: x["emulator"]["stale"])[len(runs) // 2]["emulator"]
        cpu = ", ".join(f"{r} {v:.2f} ({v / med['processes'][r]:.2f})"
                        for r, v in sorted(med["cpu_ms_per_tick"].items()))
        if not cpu:  # each process is read every 0.5 s: its middle half held fewer than two readings
            print(f"{entry['agents']:>6} agents, {entry['hogs']} hogs: cpu n/a (the run is too short for two "
                  f"readings of each process in its middle half; --seconds 5 or more); stolen {stolen(med['steal'])}")
            continue
        mean, peak = med["procs_running"]
        total = sum(med["cpu_ms_per_tick"].values())
        print(f"{entry['agents']:>6} agents, {entry['hogs']} hogs: cpu {cpu} (sum {total:.2f} of "
              f"{1e3 * DT * (os.cpu_count() or 1):.0f} available); run-queue wait "
              f"{med['runqueue_wait_ms_per_tick']:.2f}; runnable {mean:.1f} / {peak}; this watcher "
              f"{med['watch_cpu_ms_per_tick']:.2f}; stolen {stolen(med['steal'])}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
