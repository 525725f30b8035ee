"""The ``summary.json`` contract as a typed record, and its JSON Schema.

Every backend writes a :class:`Summary` (:func:`formation.metrics.summarise`); a distributed run
(``backend = "zenoh"``) adds the fields of :class:`DistributedSummary`, and a real-time one those
of :class:`RealtimeSummary`. The records are :class:`~typing.TypedDict` s, so a summary stays the
plain JSON object it always was (readers index it by name) while mypy checks every builder and
reader against one definition. :func:`schema` is the JSON Schema of the file, generated from these
records (``docs/summary.schema.json`` is its committed copy; a test keeps the two equal), and
:func:`check` validates a decoded summary against the records (the suite checks every summary it
writes).

Units: lengths in metres, times in seconds unless a name says ``_ms``, rates in 1/s, angles in
degrees. Arrays are lists in ascending agent id order (``ids``); per-agent tables are keyed by
the agent id as a string (``"3"``), per-process tables by the process name (``"coordinator"``,
``"agent-3"``). A fraction is in [0, 1] or ``null`` when its denominator, named beside it, is 0.
"""

from __future__ import annotations

import json
from typing import Any, Literal, NotRequired, TypedDict, get_type_hints

import msgspec

#: Which implementation produced a run.
Backend = Literal["reference", "zenoh"]
#: How a distributed run ended (``completed``: every tick integrated).
RunStatus = Literal["completed", "agent-lost", "error", "interrupted"]
#: The processes of a distributed run, by role (their names in per-process tables are
#: ``"coordinator"``, ``"recorder"``, ``"router"`` and ``"agent-<id>"``).
Role = Literal["router", "coordinator", "recorder", "agent"]


class Percentiles(TypedDict):
    """A series' distribution (its unit in the field's name): ``count`` and ``max`` over every value,
    ``median``/``p99`` (and ``p90`` where given) over a uniform sample of at most 100 000 values."""

    median: float | None
    p99: float | None
    max: float | None
    count: int
    p90: NotRequired[float | None]


class Summary(TypedDict):
    """What every backend writes (see the README's "Outputs")."""

    spec: str
    backend: Backend
    law: str
    dynamics: str
    dimension: int
    ids: list[int]
    dt: float
    ticks: int
    initial_positions: list[list[float]]  # (n, d) m
    final_positions: list[list[float]]  # (n, d) m
    target_positions: list[list[float]]  # (n, d) m: the point of the target set nearest the final state
    centroid_initial: list[float]  # (d,) m
    centroid_final: list[float]  # (d,) m
    max_distance_error: float  # m
    distance_errors: list[float]  # (m,) m, per edge in spec order
    orientation_error_deg: list[float]  # (mo,) deg, per orientation edge
    final_target_error: float  # |p - p*| at the end, m
    predicted_rate: float | None  # continuous, 1/s
    predicted_rate_discrete: float | None  # sampled at dt, 1/s
    measured_rate: float | None  # log-slope of |p - p*| over the tail; null if not converged
    converged: bool
    converged_to_reflection: bool
    wall_time_s: float
    ticks_per_s: float | None
    lost_readings: NotRequired[dict[str, int | None]]  # per agent: readings held (loss with hold)
    spec_path: NotRequired[str | None]


class Process(TypedDict):
    pid: int
    ppid: int
    host: str


class RecordingTable(TypedDict):
    """What became of the recording: ``status`` is ``none`` (no recorder), ``complete``,
    ``incomplete``, ``no answer`` or ``recorder lost at tick K``."""

    status: str
    world_batches_sent: int
    telemetry_batches_sent: dict[str, int | None]
    path: NotRequired[str]
    world_batches_recorded: NotRequired[int]
    telemetry_batches_recorded: NotRequired[dict[str, int]]
    batches_missing: NotRequired[int]
    garbage_dropped: NotRequired[int]
    recorder_rss_mb: NotRequired[float | None]


class DistributedSummary(Summary):
    """A distributed run's additions (``backend = "zenoh"``)."""

    mode: Literal["lockstep", "realtime"]
    run_id: str
    completed: bool
    status: RunStatus
    error: str | None
    on_agent_loss: Literal["abort", "freeze"]
    lost_agents: dict[str, int]  # agent id -> the tick it was lost at
    rejected_messages: dict[str, int | None]  # per process: malformed or unauthorised messages dropped
    processes: dict[str, Process | None]
    native: bool  # always false (there are no compiled modules; kept for old readers)
    startup_s: float | None  # the coordinator process's start to tick 0, every process up
    cpu_steal_fraction: float | None  # of the coordinator host's CPU time, over the tick loop
    truth_resends: int
    ignored_messages: int
    query_retries: dict[str, int | None]  # per agent: recovery queries (lockstep)
    recovered_samples: dict[str, int | None]  # per agent: neighbours' samples that came back by a recovery query
    profile_us_per_tick: dict[str, dict[str, float]]
    recording: RecordingTable
    recording_parts: list[str]  # always empty (one recorder writes recording.rrd; kept for old readers)


class AgentTiming(TypedDict):
    """One agent's real-time figures; a fraction's denominator is the count beside it."""

    truth_latency_ms: Percentiles
    reading_age_ms: Percentiles
    sample_wait_ms: Percentiles
    stale_readings: int
    lost_readings: int
    readings: int  # the denominator of lost_reading_fraction
    lost_reading_fraction: float | None  # lost_readings / readings
    overruns: int  # ticks whose sampling instant never came (a newer truth superseded them)
    superseded_truths: int  # truths that came after a newer one: decoded, not worked on
    stale_commands: int
    integrations: int  # the denominator of stale_command_fraction: the agent's integrations carried out
    stale_command_fraction: float | None  # stale_commands / integrations


class CommandLag(TypedDict):
    """The age of the commands integrated, in control periods (0: the tick's own command)."""

    median: float
    p99: float
    max: float
    median_stale: float  # the median of the ages of at least one period


class Timing(TypedDict):
    """The run's real-time figures over every agent, and the verdict on them."""

    stale_command_fraction: float | None  # stale_commands / integrations
    stale_commands: int
    integrations: int  # the agents' integrations carried out (not frozen)
    lost_reading_fraction: float | None  # lost_readings / readings
    lost_readings: int
    readings: int
    command_lag_periods: CommandLag
    reading_age_ms: Percentiles
    processes: int  # the run's processes on the coordinator's host
    cores: int  # that host's cores
    realtime_held: bool  # whether at most 1 % of the commands were stale and of the readings lost
    realtime_verdict: str  # one sentence saying so, with the fractions, the processes and the cores


class Jitter(TypedDict):
    median: float | None
    p99: float | None
    max: float | None


class Latency(TypedDict):
    median: float | None
    p99: float | None


class RealtimeTables(TypedDict):
    """A real-time run's additions (``mode = "realtime"``)."""

    latency_ms: Latency
    loop_jitter_ms: Jitter
    command_latency_ms: Percentiles
    coordinator_loop_jitter_ms: Percentiles
    timing: Timing
    agents: dict[str, AgentTiming | None]


class RealtimeSummary(DistributedSummary, RealtimeTables):
    """What a real-time distributed run writes."""


def record_of(summary: dict[str, Any]) -> type[Summary]:
    """The record a decoded summary claims to be (by its ``backend`` and ``mode``)."""
    if summary.get("backend") != "zenoh":
        return Summary
    return RealtimeSummary if summary.get("mode") == "realtime" else DistributedSummary


def check(summary: dict[str, Any]) -> None:
    """Validate a decoded ``summary.json`` against its record: every field there, of its type, and
    no field the record does not name (:class:`msgspec.ValidationError` naming the path otherwise).
    Fractions are checked to lie in [0, 1]."""
    kind = record_of(summary)
    msgspec.convert(summary, kind, strict=True)
    unknown = sorted(set(summary) - set(get_type_hints(kind)))
    if unknown:
        raise msgspec.ValidationError(f"Object contains unknown field `{unknown[0]}` - at `$` ({kind.__name__})")
    fractions = [("cpu_steal_fraction", summary.get("cpu_steal_fraction"))]
    timing = summary.get("timing") or {}
    fractions += [(f"timing.{k}", timing.get(k)) for k in ("stale_command_fraction", "lost_reading_fraction")]
    for agent, table in (summary.get("agents") or {}).items():
        for k in ("stale_command_fraction", "lost_reading_fraction"):
            fractions.append((f"agents.{agent}.{k}", (table or {}).get(k)))
    for path, value in fractions:
        if value is not None and not 0.0 <= value <= 1.0:
            raise msgspec.ValidationError(f"Expected a fraction in [0, 1], got {value} - at `$.{path}`")


def schema() -> dict[str, Any]:
    """The JSON Schema of ``summary.json``: one of the three records."""
    (summary, distributed, realtime), components = msgspec.json.schema_components(
        (Summary, DistributedSummary, RealtimeSummary))
    doc: dict[str, Any] = {"anyOf": [summary, distributed, realtime], "$defs": components}
    doc["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    doc["title"] = "summary.json of a formation run"
    return doc


def schema_text() -> str:
    """:func:`schema` as the text of ``docs/summary.schema.json``."""
    return json.dumps(schema(), indent=2, sort_keys=True) + "\n"
