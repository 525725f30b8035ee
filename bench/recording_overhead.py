"""What Rerun logging costs (issue: logging may slow the lockstep loop by at most 10 %).

Usage: ``python bench/recording_overhead.py [--reps 3] [--ticks 2000] [--skip-run]``

1. ``recorders``: the per-tick cost of the recorders alone, in-process: ``WorldRecorder.tick``
   (the coordinator's call) and ``AgentRecorder.sense`` (each agent's call) fed a precomputed
   trajectory, wall and CPU time per tick (CPU time includes the SDK's background threads).
2. ``reference``: ``formation simulate``'s loop vs writing its recording afterwards
   (:func:`recording.reference.record_trajectory`, which also replays every agent's view); the
   simulation loop itself is never slowed, the recording is extra time of the command.
3. ``run``: ``formation run`` in lockstep with and without ``--no-record``, alternated, comparing
   the coordinator loop's ticks/s from summary.json (the number the 10 % budget is about).

The machine is shared: every figure is the median of ``--reps`` repetitions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from formation.analysis import analyse  # noqa: E402
from formation.reference import simulate  # noqa: E402
from formation.spec import load_spec  # noqa: E402


def _spec_with_ticks(base: Path, ticks: int, out: Path) -> Path:
    text = base.read_text()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith("duration")]
    idx = next(k for k, ln in enumerate(lines) if ln.strip() == "[run]")
    dt = load_spec(base).run.dt
    lines.insert(idx + 1, f"duration = {ticks * dt!r}")
    out.write_text("\n".join(lines) + "\n")
    return out


def bench_recorders(spec_path: Path, ticks: int, reps: int, tmp: Path) -> dict[str, Any]:
    """Per-tick wall/CPU microseconds of WorldRecorder.tick and AgentRecorder.sense."""
    from recording.agent import AgentRecorder
    from recording.world import WorldRecorder

    spec = load_spec(spec_path)
    analysis = analyse(spec)
    model = analysis.model
    p = simulate(model, ticks=ticks).p
    dt = spec.run.dt
    v = np.diff(p, axis=0) / dt
    agent = int(model.ids[0])
    i = model.index_of(agent)
    nb = model.neighbourhood(agent).ids
    cols = [model.index_of(j) for j in nb]
    z = np.einsum("tkd,de->tke", p[:, cols] - p[:, i : i + 1], model.frames[i])
    delivered = np.ones(len(nb), dtype=bool)
    world_us, world_cpu, agent_us, agent_cpu = [], [], [], []
    for r in range(reps):
        rid = str(uuid.uuid4())
        rec = WorldRecorder(spec, analysis, tmp / f"w{r}", rid, "lockstep")
        w0, c0 = time.perf_counter(), time.process_time()
        for k in range(ticks):
            rec.tick(k, k * dt, p[k], v[k])
        rec.close()
        world_us.append((time.perf_counter() - w0) / ticks * 1e6)
        world_cpu.append((time.process_time() - c0) / ticks * 1e6)
        arec = AgentRecorder(spec, agent, tmp / f"a{r}", rid)
        w0, c0 = time.perf_counter(), time.process_time()
        for k in range(ticks):
            arec.sense(k, k * dt, z[k], nb, delivered, v[k, i])
        arec.close()
        agent_us.append((time.perf_counter() - w0) / ticks * 1e6)
        agent_cpu.append((time.process_time() - c0) / ticks * 1e6)
    return {"spec": spec.name, "ticks": ticks,
            "world_us_per_tick": statistics.median(world_us), "world_cpu_us_per_tick": statistics.median(world_cpu),
            "agent_us_per_tick": statistics.median(agent_us), "agent_cpu_us_per_tick": statistics.median(agent_cpu)}


def bench_reference(spec_path: Path, reps: int, tmp: Path) -> dict[str, Any]:
    """The reference loop (full spec length) vs writing its recording afterwards."""
    from recording.reference import record_trajectory

    spec = load_spec(spec_path)
    analysis = analyse(spec)
    loop, record = [], []
    for r in range(reps):
        traj = simulate(analysis.model)
        loop.append(traj.wall_time_s)
        out = tmp / f"ref{r}"
        out.mkdir(parents=True)
        t0 = time.perf_counter()
        record_trajectory(spec, analysis, traj, out)
        record.append(time.perf_counter() - t0)
    lo, rec = statistics.median(loop), statistics.median(record)
    return {"spec": spec.name, "ticks": spec.run.ticks, "loop_s": lo, "record_s": rec,
            "record_us_per_tick": rec / spec.run.ticks * 1e6, "record_over_loop": rec / lo}


def _run(spec: Path, out: Path, record: bool) -> float:
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--quiet"]
    if not record:
        cmd.append("--no-record")
    subprocess.run(cmd, check=True, cwd=ROOT, timeout=900)
    s = json.loads((out / "summary.json").read_text())
    return float(s["ticks_per_s"])


def recorder_costs(rrd: Path) -> dict[str, float]:
    """The recorders' own in-loop time per tick (us), from the DEBUG lines of the merged text log."""
    import rerun as rr

    reader = rr.chunk.RrdReader(rrd)
    costs: dict[str, float] = {}
    for chunk in reader.stream(store=reader.recordings()[0]):
        if str(chunk.entity_path) != "/log":
            continue
        rb = chunk.to_record_batch()
        if "TextLog:text" not in rb.schema.names:
            continue
        for row in rb.column("TextLog:text").to_pylist():
            text = row[0] if row else ""
            if "recording cost: " in text:
                who = text.split(" recording cost")[0] if text.startswith("agent ") else "coordinator"
                costs[who] = float(text.split("recording cost: ")[1].split(" us")[0])
    return costs


def bench_run(spec_path: Path, ticks: int, reps: int, tmp: Path) -> dict[str, Any]:
    """``formation run`` lockstep ticks/s with and without recording (alternated), and the recorders' own cost."""
    tmp.mkdir(parents=True, exist_ok=True)
    spec = _spec_with_ticks(spec_path, ticks, tmp / "run_spec.toml")
    with_rec, without, coordinator, agents = [], [], [], []
    for r in range(reps):
        without.append(_run(spec, tmp / f"norec{r}", record=False))
        with_rec.append(_run(spec, tmp / f"rec{r}", record=True))
        costs = recorder_costs(tmp / f"rec{r}" / "recording.rrd")
        coordinator.append(costs.pop("coordinator"))
        agents.append(max(costs.values()))
    a, b = statistics.median(without), statistics.median(with_rec)
    tick_us = 1e6 / b
    c_us, a_us = statistics.median(coordinator), statistics.median(agents)
    return {"spec": load_spec(spec_path).name, "ticks": ticks, "ticks_per_s_no_record": a,
            "ticks_per_s_record": b, "slowdown": a / b - 1.0, "samples_no_record": without, "samples_record": with_rec,
            "coordinator_recorder_us_per_tick": c_us, "agent_recorder_us_per_tick_max": a_us,
            "in_loop_share": (c_us + a_us) / tick_us}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=2000, help="ticks of the recorder and run benchmarks")
    ap.add_argument("--skip-run", action="store_true", help="skip the formation run comparison")
    args = ap.parse_args()
    specs = [ROOT / "specs" / "rectangle_2d.toml", ROOT / "specs" / "tetrahedron_3d.toml"]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        results["recorders"] = [bench_recorders(s, args.ticks, args.reps, tmp / f"rc{k}") for k, s in enumerate(specs)]
        for row in results["recorders"]:
            print(f"recorders  {row['spec']:<16} world {row['world_us_per_tick']:7.1f} us/tick "
                  f"(cpu {row['world_cpu_us_per_tick']:7.1f})   agent {row['agent_us_per_tick']:6.1f} us/tick "
                  f"(cpu {row['agent_cpu_us_per_tick']:6.1f})", flush=True)
        results["reference"] = [bench_reference(s, args.reps, tmp / f"rf{k}") for k, s in enumerate(specs)]
        for row in results["reference"]:
            print(f"reference  {row['spec']:<16} loop {row['loop_s']:6.3f} s, recording {row['record_s']:6.3f} s "
                  f"({row['record_us_per_tick']:.0f} us/tick, {row['record_over_loop']:.1f}x the loop)", flush=True)
        if not args.skip_run:
            results["run"] = [bench_run(specs[0], args.ticks, args.reps, tmp / "run")]
            for row in results["run"]:
                print(f"run        {row['spec']:<16} lockstep {row['ticks_per_s_no_record']:.1f} ticks/s without, "
                      f"{row['ticks_per_s_record']:.1f} with recording: slowdown {100 * row['slowdown']:+.1f} % "
                      f"(samples {[round(x) for x in row['samples_no_record']]} vs "
                      f"{[round(x) for x in row['samples_record']]})", flush=True)
                print(f"           in the loop: coordinator recorder "
                      f"{row['coordinator_recorder_us_per_tick']:.1f} us/tick"
                      f" + slowest agent recorder {row['agent_recorder_us_per_tick_max']:.1f} us/tick = "
                      f"{100 * row['in_loop_share']:.1f} % of a {1e6 / row['ticks_per_s_record']:.0f} us tick",
                      flush=True)
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
