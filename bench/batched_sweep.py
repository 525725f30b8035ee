"""Batched sweeps and the core at 1000 agents (issue 25), every figure a whole command.

    .venv/bin/python bench/batched_sweep.py [--rounds 5] [--big-rounds 1] [--json FILE] [--skip-pool]

1. **The 200-run sweep**: ``formation sweep specs/rectangle_2d.toml --noise 0,0.01,0.02,0.05
   --seeds 50`` (200 runs of 60 s = 6000 ticks), ``--backend batched`` (the default) against
   ``--backend reference`` on the local process pool of 2 processes (``PoolEngine``, forced),
   interleaved, ``--rounds`` each, in fresh interpreters; every ``results.csv`` must be
   byte-identical (exit 1 otherwise).
2. **10 000 runs of the rectangle** (60 s each), batched, ``--big-rounds`` times: wall time and
   the peak of the summed resident memory of the sweep and all its worker processes (sampled
   from ``/proc`` every 0.1 s).
3. **1000 agents**: ``formation check`` of the triangulated strip and of the ring (agent i
   joined to i+1 and i+2, distances of the exact 1000-gon, start perturbed by 0.1 m), the
   analysis alone (``formation.analysis.analyse`` in this process), and the whole
   ``formation simulate --no-record --quiet`` of the strip for 10 000 ticks; and ``formation
   check`` of the 100-agent ring: accepted, with its rate. Interleaved, ``--rounds`` each.

Writes the figures through ``record.write`` (default ``bench/results/batched_sweep.json``);
``markdown(doc)`` renders them for docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import record
from formations import ring_spec, strip_spec

ROOT = record.ROOT
RECT = str(ROOT / "specs" / "rectangle_2d.toml")
SWEEP_200 = [RECT, "--noise", "0,0.01,0.02,0.05", "--seeds", "50", "--no-report", "--quiet", "--jobs", "2"]


def pool_command(argv: list[str]) -> int:
    """``formation sweep ARGV`` with the local engine forced to the process pool (a fresh interpreter)."""
    from experiments.commands import cmd_sweep
    from experiments.engines import Engine, PoolEngine
    from formation.cli import build_parser

    args = build_parser().parse_args(["sweep", *argv])

    def make_engine(_address: str | None, jobs: int, **_: Any) -> Engine:
        return PoolEngine(jobs)

    return cmd_sweep(args, make_engine)


def tree_rss(root: int) -> int:
    """Summed resident memory (bytes) of ``root`` and its descendants."""
    parents: dict[int, int] = {}
    rss: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        pid = int(entry.name)
        parents[pid] = int(fields.get("PPid", "0").strip() or 0)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    total, stack = 0, [root]
    seen = set()
    while stack:
        pid = stack.pop()
        if pid in seen:
            continue
        seen.add(pid)
        total += rss.get(pid, 0)
        stack += [c for c, p in parents.items() if p == pid]
    return total


def children_cpu() -> float:
    """CPU seconds (user + system) of the waited-for children of this process and theirs."""
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


LAST_CPU = [0.0]


def timed(cmd: list[str], sample_memory: bool = False) -> tuple[float, int, str]:
    """Wall time (s) of ``cmd``, its peak summed RSS (bytes; 0 unless sampled) and its stdout;
    its CPU seconds (with every process it waited for) in ``LAST_CPU[0]``."""
    cpu0 = children_cpu()
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    peak = [0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(0.1):
            peak[0] = max(peak[0], tree_rss(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    if sample_memory:
        sampler.start()
    out, err = proc.communicate()
    elapsed = time.perf_counter() - start
    LAST_CPU[0] = children_cpu() - cpu0
    stop.set()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}: {err.strip()[-400:]}")
    return elapsed, peak[0], out


def sweep_200(rounds: int, work: Path, skip_pool: bool) -> dict[str, Any]:
    times: dict[str, list[float]] = {"batched": [], "pool": []}
    identical = True
    for r in range(rounds):
        order = ("batched", "pool") if r % 2 == 0 else ("pool", "batched")
        files = {}
        for kind in order:
            if kind == "pool" and skip_pool:
                continue
            out = work / f"s200-{kind}-{r}"
            if kind == "batched":
                cmd = [sys.executable, "-m", "formation", "sweep", *SWEEP_200, "--out", str(out)]
            else:
                cmd = [sys.executable, str(Path(__file__).resolve()), "--pool-command", *SWEEP_200,
                       "--backend", "reference", "--out", str(out)]
            elapsed, _, _ = timed(cmd)
            times[kind].append(elapsed)
            files[kind] = (out / "results.csv").read_bytes()
            print(f"200-run sweep, {kind}: {elapsed:.2f} s", flush=True)
        if len(files) == 2 and files["batched"] != files["pool"]:
            identical = False
    return {"runs": 200, "ticks_per_run": 6000, "times_s": times, "identical_results": identical}


def sweep_10k(rounds: int, work: Path) -> dict[str, Any]:
    times, peaks, cpus = [], [], []
    for r in range(rounds):
        out = work / f"s10k-{r}"
        cmd = [sys.executable, "-m", "formation", "sweep", RECT, "--seeds", "10000", "--no-report", "--quiet",
               "--jobs", "2", "--out", str(out)]
        elapsed, peak, _ = timed(cmd, sample_memory=True)
        rows = len((out / "results.csv").read_text().splitlines()) - 1
        times.append(elapsed)
        peaks.append(peak / 2**30)
        cpus.append(LAST_CPU[0])
        print(f"10 000-run sweep: {elapsed:.1f} s, {LAST_CPU[0]:.1f} CPU s, peak RSS {peak / 2**30:.2f} GiB "
              f"({rows} rows)", flush=True)
    return {"runs": 10000, "ticks_per_run": 6000, "times_s": times, "peak_rss_gib": peaks, "cpu_s": cpus}


def analysis_time(path: Path) -> float:
    code = ("import time, sys; from formation.plugins import load_spec; from formation.analysis import analyse; "
            f"s = load_spec({str(path)!r}); t = time.perf_counter(); analyse(s); print(time.perf_counter() - t)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    return float(done.stdout.strip())


def core_1000(rounds: int, work: Path) -> dict[str, Any]:
    strip, ring, ring100 = work / "strip-1000.toml", work / "ring-1000.toml", work / "ring-100.toml"
    strip.write_text(strip_spec(1000, 10000))
    ring.write_text(ring_spec(1000, 10000))
    ring100.write_text(ring_spec(100, 10000))
    out: dict[str, list[float]] = {k: [] for k in ("check_strip_s", "check_ring_s", "analysis_strip_s",
                                                   "analysis_ring_s", "simulate_strip_s", "check_ring100_s")}
    facts: dict[str, Any] = {}
    for _ in range(rounds):
        for name, path in (("strip", strip), ("ring", ring), ("ring100", ring100)):
            elapsed, _, text = timed([sys.executable, "-m", "formation", "check", str(path), "--json"])
            out[f"check_{name}_s"].append(elapsed)
            doc = json.loads(text)
            facts[name] = {"agents": doc["agents"], "edges": doc["edges"], "generic_rank": doc["generic_rank"],
                           "infinitesimally_rigid": doc["infinitesimally_rigid"],
                           "residual_m": doc["target_residual"], "predicted_rate": doc["predicted_rate"],
                           "smallest_singular_value": doc["smallest_singular_value"], "soft": doc["soft"],
                           "stalled": doc["realisation_stalled"]}
            if name != "ring100":
                out[f"analysis_{name}_s"].append(analysis_time(path))
        elapsed, _, _ = timed([sys.executable, "-m", "formation", "simulate", str(strip), "--out",
                               str(work / "sim-strip"), "--no-record", "--quiet"])
        out["simulate_strip_s"].append(elapsed)
        summary = json.loads((work / "sim-strip" / "summary.json").read_text())
        facts["simulate_loop_s"] = summary["wall_time_s"]
        print(f"1000 agents: check strip {out['check_strip_s'][-1]:.2f} s, ring {out['check_ring_s'][-1]:.2f} s, "
              f"simulate {elapsed:.2f} s", flush=True)
    return {"times_s": out, "facts": facts}


def part_provenance(part: dict[str, Any]) -> list[str]:
    """The line naming where and when a part was measured, when it was not in the document's own
    run (``--only`` measures one part again and keeps the others)."""
    measured = part.get("measured")
    return [record.provenance(measured), ""] if measured else []


def markdown(doc: dict[str, Any]) -> str:
    r = doc["results"]
    lines = ["## Batched sweeps and 1000 agents (`bench/batched_sweep.py`)", ""]
    if r.get("note"):
        lines += [f"*{r['note']}*", ""]
    s = r.get("sweep_200")
    if s:
        t = s["times_s"]
        lines += ["200 runs of the rectangle (60 s, 6000 ticks each), whole `formation sweep` command, 2 workers:", "",
                  "| backend | wall time (s): min / median / max |", "|---|---|",
                  f"| batched (default) | {record.spread(t['batched'])} |",
                  f"| reference on the local pool | {record.spread(t['pool'])} |", ""]
        if t["batched"] and t["pool"]:
            ratio = min(t["pool"]) / min(t["batched"])
            paired = [p / b for p, b in zip(t["pool"], t["batched"], strict=False)]
            lines.append(f"Speed-up: best of each {ratio:.1f}x; per round (the two runs of a round back to back) "
                         f"{record.spread(paired, '{:.1f}')}x; results.csv byte-identical: "
                         f"{'yes' if s['identical_results'] else 'NO'}.")
            lines.append("")
        lines += part_provenance(s)
    b = r.get("sweep_10k")
    if b:
        cpu = f", CPU time (all processes) {record.spread(b['cpu_s'])} s" if b.get("cpu_s") else ""
        lines += [f"10 000 runs of the rectangle (60 s each), batched, 2 workers: wall time "
                  f"{record.spread(b['times_s'])} s{cpu}, peak summed RSS "
                  f"{record.spread(b['peak_rss_gib'], '{:.2f}')} GiB.", ""]
        lines += part_provenance(b)
    c = r.get("core_1000")
    if c:
        t = c["times_s"]
        lines += ["| 1000 agents | s: min / median / max |", "|---|---|"]
        names = {"check_strip_s": "`formation check` strip", "check_ring_s": "`formation check` ring (i ~ i+1, i+2)",
                 "analysis_strip_s": "analysis of the strip (in process)",
                 "analysis_ring_s": "analysis of the ring (in process)",
                 "simulate_strip_s": "`formation simulate` strip, 10 000 ticks, whole command",
                 "check_ring100_s": "`formation check` 100-agent ring"}
        lines += [f"| {names[k]} | {record.spread(v)} |" for k, v in t.items() if v]
        lines.append("")
        for name in ("ring100", "ring", "strip"):
            f = c["facts"].get(name)
            if f:
                lines.append(f"- {name}: {f['agents']} agents, rank {f['generic_rank']}, residual "
                             f"{f['residual_m']:.2g} m{' (stalled, soft)' if f['stalled'] else ''}, smallest "
                             f"singular value {f['smallest_singular_value']:.3g}, predicted rate "
                             f"{f['predicted_rate']:.3g} 1/s")
        lines.append("")
        lines += part_provenance(c)
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--pool-command":
        return pool_command(sys.argv[2:])
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds of parts 1 and 3 (default 5)")
    parser.add_argument("--big-rounds", type=int, default=1, help="rounds of the 10 000-run sweep (default 1)")
    parser.add_argument("--skip-pool", action="store_true", help="part 1 without the (slow) pool runs")
    parser.add_argument("--only", choices=("sweep", "big", "core"), help="run one part only")
    parser.add_argument("--note", help="a line printed above the figures (e.g. that the machine was shared)")
    parser.add_argument("--json", type=Path, default=record.RESULTS / "batched_sweep.json",
                        help="where to write the figures (default bench/results/batched_sweep.json)")
    args = parser.parse_args()
    for flag, value in (("--rounds", args.rounds), ("--big-rounds", args.big_rounds)):
        if value < 1:
            parser.error(f"{flag}: expected an integer >= 1, got {value}")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-batched-") as tmp:
        work = Path(tmp)
        if args.only in (None, "core"):
            results["core_1000"] = core_1000(args.rounds, work)
        if args.only in (None, "sweep"):
            results["sweep_200"] = sweep_200(args.rounds, work, args.skip_pool)
        if args.only in (None, "big"):
            results["sweep_10k"] = sweep_10k(args.big_rounds, work)
    if args.note:
        results["note"] = args.note
    if args.only is not None and args.json.exists():  # one part again: keep the others, with their provenance
        earlier = json.loads(args.json.read_text())
        kept = earlier.get("results", {})
        for part in kept.values():
            if isinstance(part, dict):
                part.setdefault("measured", {"machine": earlier["machine"], "command": earlier["command"]})
        for part in results.values():
            part["measured"] = {"machine": record.machine(), "command": record.command("batched_sweep")}
        results = {**kept, **results}
    path = record.write(args.json, "batched_sweep", results)
    print(markdown(json.loads(path.read_text())))
    ok = results.get("sweep_200", {}).get("identical_results", True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
