"""The distributed run's additions to ``summary.json`` (beyond :func:`formation.metrics.summarise`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from transport.codec import Report


def percentiles(values: Sequence[float]) -> dict[str, float | int | None]:
    """``{"median", "p99", "max", "count"}`` of ``values`` (None entries when empty), same unit."""
    if not values:
        return {"median": None, "p99": None, "max": None, "count": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "count": int(a.size)}


def agent_key(agent_id: int) -> str:
    """Name of an agent process in per-process tables (``"agent-3"``)."""
    return f"agent-{agent_id}"


def report_lists(report: Report, name: str) -> list[float]:
    """A list of numbers from a report's stats (empty if absent or malformed)."""
    value = report.stats.get(name)
    if not isinstance(value, list):
        return []
    return [float(x) for x in value]


def process_table(ids: Sequence[int], reports: dict[int, Report], me: dict[str, Any]) -> dict[str, Any]:
    """``{"coordinator": {pid, ppid, host}, "agent-1": {...} | None, ...}``."""
    out: dict[str, Any] = {"coordinator": me}
    for i in ids:
        r = reports.get(i)
        out[agent_key(i)] = None if r is None else {"pid": r.pid, "ppid": r.ppid, "host": r.host}
    return out


def realtime_tables(ids: Sequence[int], reports: dict[int, Report], command_latency_ms: list[float],
                    coordinator_jitter_ms: list[float], stale_commands: dict[int, int]) -> dict[str, Any]:
    """Real-time statistics: message latency, loop jitter, stale and lost readings per agent.

    ``latency_ms`` pools the one-way latencies of every truth message (coordinator -> agent, as
    measured by the agents) and every command (agent -> coordinator); ``loop_jitter_ms`` pools
    the lateness of every loop iteration of every process against its schedule.
    """
    truth_all: list[float] = []
    jitter_all: list[float] = list(coordinator_jitter_ms)
    agents: dict[str, Any] = {}
    for i in ids:
        r = reports.get(i)
        if r is None:
            agents[str(i)] = None
            continue
        truth = report_lists(r, "truth_latency_ms")
        rtt = report_lists(r, "query_rtt_ms")
        jitter = report_lists(r, "loop_jitter_ms")
        truth_all += truth
        jitter_all += jitter
        agents[str(i)] = {
            "truth_latency_ms": percentiles(truth),
            "query_rtt_ms": percentiles(rtt),
            "loop_jitter_ms": percentiles(jitter),
            "stale_readings": int(r.stats.get("stale", 0) or 0),
            "lost_readings": r.lost_readings,
            "overruns": int(r.stats.get("overruns", 0) or 0),
            "stale_commands": stale_commands.get(i, 0),
        }
    lat = percentiles(truth_all + command_latency_ms)
    jit = percentiles(jitter_all)
    return {
        "latency_ms": {"median": lat["median"], "p99": lat["p99"]},
        "loop_jitter_ms": {"median": jit["median"], "p99": jit["p99"], "max": jit["max"]},
        "command_latency_ms": percentiles(command_latency_ms),
        "coordinator_loop_jitter_ms": percentiles(coordinator_jitter_ms),
        "agents": agents,
    }
