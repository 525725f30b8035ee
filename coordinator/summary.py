"""The distributed run's additions to ``summary.json`` (beyond :func:`formation.metrics.summarise`)."""

from __future__ import annotations

import os
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from formation.metrics import summarise
from formation.summary import (
    AgentTiming,
    DistributedSummary,
    Percentiles,
    RealtimeSummary,
    RealtimeTables,
    RecordingTable,
)
from protocol.codec import Report
from protocol.coordinator import lag_summary
from protocol.samples import Samples, quantiles

if TYPE_CHECKING:
    from formation.analysis import Analysis
    from protocol.coordinator import CoordinatorCore


def percentiles(*series: Samples, also: Sequence[float] = ()) -> Percentiles:
    """``{"median", "p99", "max", "count"}`` of the values of ``series`` pooled (None entries when
    there are none), same unit, and a ``"p<q>"`` entry for each percentile ``q`` in ``also``:
    ``count`` and ``max`` over every value given, the percentiles over the kept ones
    (:func:`protocol.samples.quantiles`, all of them from one pass over the pool)."""
    count = sum(s.seen for s in series)
    found = quantiles(series, (50, 99, *also))
    table: dict[str, float | int | None]
    if found is None:
        table = {"median": None, "p99": None, "max": None, "count": 0}
        table.update((f"p{q:g}", None) for q in also)
    else:
        table = {"median": found[0], "p99": found[1], "max": max(s.peak for s in series), "count": count}
        table.update((f"p{q:g}", x) for q, x in zip(also, found[2:], strict=True))
    return cast(Percentiles, table)  # (the p<q> keys are computed; formation.summary.check validates them)


def agent_key(agent_id: int) -> str:
    """Name of an agent process in per-process tables (``"agent-3"``)."""
    return f"agent-{agent_id}"


def process_table(ids: Sequence[int], reports: dict[int, Report], me: dict[str, Any]) -> dict[str, Any]:
    """``{"coordinator": {pid, ppid, host}, "agent-1": {...} | None, ...}``."""
    out: dict[str, Any] = {"coordinator": me}
    for i in ids:
        r = reports.get(i)
        out[agent_key(i)] = None if r is None else {"pid": r.pid, "ppid": r.ppid, "host": r.host}
    return out


def _fraction(part: int, whole: int) -> float | None:
    return part / whole if whole else None


#: Real time is *held* when at most this share of the commands was stale and of the readings lost.
HELD_MAX = 0.01


def host_processes(reports: dict[int, Report], recorder: bool) -> int:
    """The run's processes on this (the coordinator's) host: the coordinator, the agents whose
    report names this host, the recorder when one took part (the router is not counted: it may be
    anywhere)."""
    here = socket.gethostname()
    return 1 + sum(1 for r in reports.values() if r.host == here) + int(recorder)


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def verdict(stale: int, integrations: int, lost: int, readings: int, completed: bool, processes: int,
            n_cores: int) -> tuple[bool, str]:
    """``(held, sentence)``: whether real time was held (at most :data:`HELD_MAX` of the commands
    stale and of the readings lost, over the ticks run: a run stopped early can have held it) and
    one sentence that says so; the not-held sentence begins ``real time not held:`` and names both
    fractions with their denominators, ``processes`` and ``n_cores``."""
    fs = stale / integrations if integrations else 0.0
    fl = lost / readings if readings else 0.0
    held = fs <= HELD_MAX and fl <= HELD_MAX
    figures = (f"{100 * fs:.1f} % of the commands were stale ({stale} of {integrations} integrations) and "
               f"{100 * fl:.1f} % of the readings lost ({lost} of {readings})")
    where = f"{processes} processes of the run on this host's {n_cores} cores"
    why = "" if completed else " (the run stopped early)"
    if held:
        return True, f"real time held: {figures}, within {100 * HELD_MAX:g} % each{why}, with {where}."
    return False, (f"real time not held: {figures}, above {100 * HELD_MAX:g} %{why}, with {where}; "
                   "fewer processes per core (or more hosts) give it room (docs/distributed.md).")


def realtime_tables(ids: Sequence[int], reports: dict[int, Report], command_latency_ms: Samples,
                    coordinator_jitter_ms: Samples, stale_commands: dict[int, int],
                    integrated: dict[int, int], command_lag: dict[int, int] | None = None,
                    completed: bool = True, processes: int = 1, n_cores: int = 1) -> RealtimeTables:
    """Real-time statistics: message latency, loop jitter, reading ages, stale and lost per agent.

    ``latency_ms`` pools the one-way latencies of every truth message (coordinator -> agent, as
    measured by the agents) and every command (agent -> coordinator); ``loop_jitter_ms`` is the
    lateness of the coordinator's integration instants. ``integrated[i]`` is the number of ticks
    agent ``i`` was integrated (not frozen): its stale-command fraction is ``stale_commands /
    integrated``. A reading is lost when no new sample of that neighbour had arrived by the
    agent's sampling instant (or emulated loss dropped it); its age is the time from the
    neighbour's put to the sampling instant (``delay.steps`` periods are part of it by design).
    ``command_lag``: age in periods -> integrations (:attr:`protocol.coordinator.CoordinatorStats.command_lag`);
    ``completed``, ``processes`` and ``n_cores`` go into the verdict (:func:`verdict`).
    """
    truth_all: list[Samples] = []
    ages_all: list[Samples] = []
    agents: dict[str, AgentTiming | None] = {}
    stale_total = ticks_total = lost_total = readings_total = 0
    for i in ids:
        r = reports.get(i)
        stale_total += stale_commands.get(i, 0)
        ticks_total += integrated.get(i, 0)
        if r is None:
            agents[str(i)] = None
            continue
        truth = Samples.from_report(r.stats, "truth_latency_ms")
        ages = Samples.from_report(r.stats, "reading_age_ms")
        truth_all.append(truth)
        ages_all.append(ages)
        readings = int(r.stats.get("readings", 0) or 0)
        lost_total += r.lost_readings
        readings_total += readings
        agents[str(i)] = {
            "truth_latency_ms": percentiles(truth),
            "reading_age_ms": percentiles(ages),
            "sample_wait_ms": percentiles(Samples.from_report(r.stats, "sample_wait_ms")),
            "stale_readings": int(r.stats.get("stale", 0) or 0),
            "lost_readings": r.lost_readings,
            "readings": readings,
            "lost_reading_fraction": _fraction(r.lost_readings, readings),
            "overruns": int(r.stats.get("overruns", 0) or 0),
            "superseded_truths": int(r.stats.get("superseded_truths", 0) or 0),
            "stale_commands": stale_commands.get(i, 0),
            "integrations": integrated.get(i, 0),  # the denominator of its stale-command fraction
            "stale_command_fraction": _fraction(stale_commands.get(i, 0), integrated.get(i, 0)),
        }
    lat = percentiles(*truth_all, command_latency_ms)
    jit = percentiles(coordinator_jitter_ms)
    held, sentence = verdict(stale_total, ticks_total, lost_total, readings_total, completed, processes, n_cores)
    return {
        "latency_ms": {"median": lat["median"], "p99": lat["p99"]},
        "loop_jitter_ms": {"median": jit["median"], "p99": jit["p99"], "max": jit["max"]},
        "command_latency_ms": percentiles(command_latency_ms),
        "coordinator_loop_jitter_ms": percentiles(coordinator_jitter_ms),
        "timing": {
            "stale_command_fraction": _fraction(stale_total, ticks_total),
            "stale_commands": stale_total,  # the fraction's numerator
            "integrations": ticks_total,  # its denominator: agents' integrations carried out (not frozen)
            "lost_reading_fraction": _fraction(lost_total, readings_total),
            "lost_readings": lost_total,  # the fraction's numerator
            "readings": readings_total,  # its denominator: readings taken by the agents that reported
            "command_lag_periods": lag_summary(command_lag or {}),
            "reading_age_ms": percentiles(*ages_all, also=(90,)),
            "processes": processes,
            "cores": n_cores,
            "realtime_held": held,
            "realtime_verdict": sentence,
        },
        "agents": agents,
    }


def recording_table(core: CoordinatorCore) -> RecordingTable:
    """What became of the run's recording: sent by the agents and the coordinator, and recorded.

    ``status``: ``"none"`` (no recorder), ``"complete"``, ``"incomplete"`` (batches were sent
    that the recorder never got: it could not keep up, or they were lost on the way),
    ``"recorder lost at tick K"`` or ``"no answer"`` (the recorder did not answer at the end).
    """
    sent = {str(i): (r.stats.get("telemetry_batches") if (r := core.reports.get(i)) else None) for i in core.ids}
    rec = core.recorded
    table: RecordingTable = {"status": core.recording_status, "world_batches_sent": core.world.batches,
                             "telemetry_batches_sent": sent}
    if rec is not None:
        table.update({"path": rec.path, "world_batches_recorded": rec.world_batches,
                      "telemetry_batches_recorded": {str(i): rec.telemetry_batches.get(i, 0) for i in core.ids},
                      "batches_missing": rec.missing, "garbage_dropped": rec.garbage, "recorder_rss_mb": rec.rss_mb})
    return table


def run_summary(core: CoordinatorCore, analysis: Analysis, run_id: str, wall: float,
                profile: dict[str, float], cpu_steal: float | None = None,
                trajectory: tuple[Any, Any] | None = None) -> DistributedSummary | RealtimeSummary:
    """``summary.json`` of a distributed run from the coordinator's state at the end.

    ``wall`` is the wall time of the tick loop (s); ``profile`` the coordinator's own timing
    (microseconds per tick, by name); ``cpu_steal`` the fraction (0..1) of the coordinator host's
    CPU time a hypervisor stole during the tick loop, None where it is not known (not Linux).
    ``trajectory``: the run's ``t`` (m,) s and ``p`` (m, n, d) m (``trajectory.npz``; default: the
    rows the core still holds, which is all of them when no shell took any).
    """
    a = analysis
    stop = core.stop
    base = summarise(
        core.model, a.target, *(trajectory or core.trajectory.arrays()), backend="zenoh",
        predicted_rate=a.rates.continuous, predicted_rate_discrete=a.rates.discrete, reflected=a.reflected,
        wall_time_s=wall, ticks=core.k,
    )
    c, ids, reports = core.stats, core.ids, core.reports

    def per_agent(value: Any) -> dict[str, Any]:
        return {str(i): (value(reports[i]) if i in reports else None) for i in ids}

    spec_source = core.spec.source
    summary = DistributedSummary(
        **base,
        spec_path=str(Path(spec_source).resolve()) if spec_source else None,
        mode=core.mode,
        run_id=run_id,
        completed=core.completed,
        status="completed" if stop is None else stop.status,
        error=None if stop is None else stop.message,
        on_agent_loss=core.spec.run.on_agent_loss,
        lost_agents={str(i): k for i, k in sorted(core.lost_at.items())},
        lost_readings=per_agent(lambda r: r.lost_readings),
        rejected_messages={"coordinator": c.rejected,
                           **{agent_key(i): (reports[i].rejected if i in reports else None) for i in ids}},
        processes=process_table(ids, reports, {"pid": os.getpid(), "ppid": os.getppid(),
                                               "host": socket.gethostname()}),
        native=False,  # (whether compiled per-tick modules ran: there are none; kept for old readers)
        startup_s=core.startup_s,  # the coordinator process's start to tick 0 (every process up)
        cpu_steal_fraction=cpu_steal,  # of the coordinator's host, over the tick loop (coordinator/steal.py)
        truth_resends=c.resends,
        ignored_messages=c.ignored,
        query_retries=per_agent(lambda r: r.stats.get("retries")),  # recovery queries (lockstep)
        recovered_samples=per_agent(lambda r: r.stats.get("recovered")),  # neighbours' samples they brought back
        profile_us_per_tick={"coordinator": profile},
        recording=recording_table(core),
        recording_parts=[],  # (one recorder writes recording.rrd: there are no per-process parts to merge)
    )
    if core.mode != "realtime":
        return summary
    tables = realtime_tables(ids, reports, c.command_latency_ms, c.loop_jitter_ms, c.stale_commands,
                             c.integrations, c.command_lag, core.completed,
                             host_processes(reports, core.recorder != "absent"), cores())
    return RealtimeSummary(**summary, **tables)
