"""The agent's protocol core driven directly: no Zenoh, no processes, a fake clock.

Inputs are the wire payloads of docs/protocol.md (built with the codec's encoders); outputs are
checked against the protocol's rules and, for the numbers, against the reference simulator (an
independent, batched implementation of the same discrete-time semantics).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from formation.model import FormationModel, compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.spec import DelaySpec, LossSpec, Mode, RunSpec
from protocol import codec
from protocol.agent import (
    COORDINATOR_GRACE_S,
    END_LINGER_S,
    MAX_PENDING_QUERIES,
    RECOVER_AFTER_S,
    SAMPLE_WITHIN,
    AgentCore,
    Answer,
    Ask,
    Exit,
    Output,
    Publish,
)
from protocol.outage import ROUTER_OUTAGE_GRACE_S
from protocol.telemetry import TelemetryBuffer, decode_telemetry
from tests.conftest import SPECS

AGENT = 1  # the rectangle's agent 1: neighbours 2, 3, 4


def rectangle(**sections: Any) -> FormationModel:
    spec = load_spec(SPECS / "rectangle_2d.toml")
    return compile_model(spec.with_overrides(**sections) if sections else spec)


def core_of(model: FormationModel, **kw: Any) -> AgentCore:
    core = AgentCore(model, AGENT, started=0.0, wall_offset=1000.0, run_id="t", **kw)
    core.on_coordinator(True, True, 0.0)
    return core


def truth(model: FormationModel, k: int, p: Any, mode: Mode = "lockstep", sent: float = 1000.0,
          agent: int = AGENT, lost: tuple[int, ...] = ()) -> bytes:
    return codec.encode(codec.Truth(k, agent, tuple(float(x) for x in p), sent, lost, mode))


def position(j: int, k: int, p: Any, sent: float = 1000.0) -> bytes:
    return codec.encode(codec.Position(k, j, tuple(float(x) for x in p), sent))


def published(outs: list[Output], topic: str) -> list[bytes]:
    return [o.payload for o in outs if isinstance(o, Publish) and o.topic == topic]


def command_of(outs: list[Output], d: int = 2) -> codec.Command:
    (data,) = published(outs, "command")
    return codec.decode_command(data, d, AGENT)


def feed_tick(core: AgentCore, model: FormationModel, p: np.ndarray, k: int, now: float,
              skip: tuple[int, ...] = ()) -> list[Output]:
    """Truth of tick ``k`` then every neighbour's sample of ``k`` (but ``skip``); all outputs."""
    row = {int(a): r for r, a in enumerate(model.ids)}
    outs = core.on_truth(truth(model, k, p[row[AGENT]]), now)
    for slot, j in enumerate(core.neighbour_ids):
        if j not in skip:
            outs += core.on_position(slot, position(j, k, p[row[j]]), now)
    return outs


def test_lockstep_publishes_its_position_once_and_commands_when_every_neighbour_is_in() -> None:
    model = rectangle()
    core = core_of(model)
    ref = simulate(model, ticks=3)
    p0 = model.positions0
    outs = core.on_truth(truth(model, 0, p0[0]), 0.0)
    (pos,) = published(outs, "position")
    msg = codec.decode_position(pos, 2, AGENT)
    assert (msg.tick, msg.position) == (0, tuple(p0[0]))
    assert published(outs, "command") == []  # the neighbours are not in yet
    outs = []
    for slot, j in enumerate(core.neighbour_ids):
        assert published(outs, "command") == []
        outs = core.on_position(slot, position(j, 0, p0[j - 1]), 0.001)
    cmd = command_of(outs)
    # p(1) = p(0) + dt R u: the reference's first step of agent 1 (identity frame: an orientation agent)
    dt = model.spec.run.dt
    np.testing.assert_array_equal(p0[0] + dt * (model.frames[0] @ np.array(cmd.velocity)), ref.p[1][0])


def test_lost_sample_is_asked_for_after_a_short_wait_with_doubling_backoff() -> None:
    model = rectangle()
    core = core_of(model)
    outs = feed_tick(core, model, model.positions0, 0, 0.0, skip=(3,))
    assert published(outs, "command") == []
    assert core.next_deadline() == pytest.approx(RECOVER_AFTER_S)
    assert core.on_timer(RECOVER_AFTER_S - 1e-3, True) == []
    slot3 = core.neighbour_ids.index(3)
    assert core.on_timer(RECOVER_AFTER_S, True) == [Ask(slot3, 0)]
    assert core.on_timer(2 * RECOVER_AFTER_S + 0.01, True) == []  # backoff: the next wait is twice as long
    assert core.on_timer(3 * RECOVER_AFTER_S, True) == [Ask(slot3, 0)]
    outs = core.on_position(slot3, position(3, 0, model.positions0[2]), 0.7, recovered=True)
    assert len(published(outs, "command")) == 1
    assert core.stats.retries == 2
    assert core.stats.recovered == 1
    assert core.next_deadline() == math.inf


def test_duplicates_and_reordering() -> None:
    model = rectangle()
    core = core_of(model)
    ref = simulate(model, ticks=2)
    feed_tick(core, model, model.positions0, 0, 0.0)
    slot2 = core.neighbour_ids.index(2)
    # a duplicate sample changes nothing and sends nothing
    assert core.on_position(slot2, position(2, 0, model.positions0[1]), 0.01) == []
    # tick 1: the neighbours' samples arrive before this agent's own truth (reordering) ...
    p1 = ref.p[1]
    outs: list[Output] = []
    for slot, j in enumerate(core.neighbour_ids):
        outs += core.on_position(slot, position(j, 1, p1[j - 1]), 0.02)
    assert outs == []
    outs = core.on_truth(truth(model, 1, p1[0]), 0.03)  # ... so the command goes out with the position
    assert len(published(outs, "position")) == 1
    assert len(published(outs, "command")) == 1
    # the coordinator re-sends tick 1 (it missed the command): position and command again, the same bytes
    again = core.on_truth(truth(model, 1, p1[0]), 1.1)
    assert published(again, "command") == published(outs, "command")
    assert published(again, "position") == published(outs, "position")
    assert core.stats.rounds == 2


def test_delay_is_served_from_the_neighbours_history_without_waiting() -> None:
    tau = 2
    model = rectangle(delay=DelaySpec(tau))
    core = core_of(model)
    ref = simulate(model, ticks=4)
    for k in range(4):
        outs = feed_tick(core, model, ref.p[k], k, 0.01 * k, skip=(2, 3, 4) if k >= tau else ())
        # from tick tau on the samples of k - tau are already there: the command needs nothing new
        assert len(published(outs, "command")) == 1, k
    assert core.stats.retries == 0
    # and the command is the reference's: p(4) from p(3) with readings of tick 1
    cmd = codec.decode_command(published(outs, "command")[0], 2, AGENT)
    dt = model.spec.run.dt
    np.testing.assert_array_equal(ref.p[3][0] + dt * (model.frames[0] @ np.array(cmd.velocity)), ref.p[4][0])


def test_samples_from_the_future_and_garbage_are_rejected_and_counted() -> None:
    model = rectangle()
    core = core_of(model)
    feed_tick(core, model, model.positions0, 0, 0.0)
    slot2 = core.neighbour_ids.index(2)
    bad = [b"\x00garbage", position(2, 50, (0.0, 0.0)), position(3, 1, (0.0, 0.0)),  # 3's sample on 2's key
           codec.encode(codec.Position(1, 2, (math.nan, 0.0), 0.0))]
    for data in bad:
        assert core.on_position(slot2, data, 0.1) == []
    assert core.on_truth(b"\x93\x01\x02\x03", 0.1) == []
    assert core.on_truth(truth(model, 5, (0.0, 0.0)), 0.1) == []  # more than one tick ahead (lockstep)
    assert core.stats.rejected == len(bad) + 2


def test_queries_of_the_history() -> None:
    model = rectangle()
    core = core_of(model)
    q = [0, 1, 2, 3]  # (the shell's numbers for its live queries)
    assert core.on_query("ping", q[0]) == [Answer(q[0], b"")]
    feed_tick(core, model, model.positions0, 0, 0.0)
    (answer,) = core.on_query("tick=0", q[1])
    assert isinstance(answer, Answer)
    assert codec.decode_position(answer.payload or b"", 2, AGENT).tick == 0
    assert core.on_query("tick=1", q[2]) == []  # not there yet: kept ...
    outs = core.on_truth(truth(model, 1, model.positions0[0]), 0.01)
    answered = [o for o in outs if isinstance(o, Answer)]  # ... and answered when the truth arrives
    assert [a.query for a in answered] == [q[2]]
    assert answered[0].payload == published(outs, "position")[0]
    assert core.on_query("tick=x", q[3]) == [Answer(q[3], None, "bad tick")]
    assert core.on_query("tick=9", q[3]) == [Answer(q[3], None, "tick not available")]
    for n in range(MAX_PENDING_QUERIES):
        core.on_query("tick=2", 100 + n)
    assert core.on_query("tick=2", q[3]) == [Answer(q[3], None, "busy")]
    assert len(core.close()) == MAX_PENDING_QUERIES  # all refused when the agent stops


def test_realtime_samples_at_the_instant_with_held_and_stale_readings() -> None:
    model = rectangle()
    dt = model.spec.run.dt
    core = core_of(model)
    p = model.positions0
    s2, s3, s4 = (core.neighbour_ids.index(j) for j in (2, 3, 4))
    # tick 0: everything arrives, sampled at once (the truth was sent 2 ms before it arrived)
    outs = core.on_truth(truth(model, 0, p[0], "realtime", sent=1000.0 - 0.002), 0.0)
    for slot, j in ((s2, 2), (s3, 3), (s4, 4)):
        outs += core.on_position(slot, position(j, 0, p[j - 1], sent=1000.0), 0.0005)
    assert len(published(outs, "command")) == 1
    assert list(core.stats.truth_latency_ms.values) == [pytest.approx(2.0)]
    # tick 1: 2 is fresh; 3 and 4 only have tick 0, already used: nothing new, so lost (held)
    outs = core.on_truth(truth(model, 1, p[0], "realtime", sent=1000.01), 0.01)  # (wall = 1000 + monotonic)
    outs += core.on_position(s2, position(2, 1, p[1], sent=1000.0105), 0.0105)
    assert published(outs, "command") == []  # waiting for the instant
    assert core.next_deadline() == pytest.approx(0.01 + SAMPLE_WITHIN * dt)
    assert core.on_deadline(0.01 + SAMPLE_WITHIN * dt - 1e-6) == []  # (the shell's turn between full ones)
    outs = core.on_deadline(0.01 + SAMPLE_WITHIN * dt)
    assert len(published(outs, "command")) == 1
    assert core.sensor.delivered == [True, False, False]  # slots 2, 3, 4
    assert core.sensor.lost_total == 2
    assert core.stats.stale == 0
    # tick 2: 4 sends tick 1 late; it is newer than the last used, so it is taken, and stale
    outs = core.on_truth(truth(model, 2, p[0], "realtime", sent=1000.02), 0.02)
    outs += core.on_position(s4, position(4, 1, p[3], sent=1000.011), 0.021)
    outs += core.on_position(s2, position(2, 2, p[1], sent=1000.0205), 0.0205)
    outs += core.on_position(s3, position(3, 2, p[2], sent=1000.0205), 0.0205)
    outs += core.on_timer(0.02 + SAMPLE_WITHIN * dt, True)
    assert len(published(outs, "command")) == 1
    assert core.stats.stale == 1
    assert core.sensor.delivered == [True, True, True]
    assert core.sensor.lost_total == 2
    # reading ages: sampling instant minus the sample's send time (ms)
    instant = 0.02 + SAMPLE_WITHIN * dt
    expected = [1e3 * (instant - 0.0205), 1e3 * (instant - 0.0205), 1e3 * (instant - 0.011)]
    assert list(core.stats.reading_age_ms.values[-3:]) == pytest.approx(expected, abs=1e-6)


def test_realtime_sampling_instant_counts_from_the_truths_arrival_whatever_its_stamp() -> None:
    model = rectangle()
    window = SAMPLE_WITHIN * model.spec.run.dt
    for late_s in (0.001, 0.004, -0.1, 0.05):  # on the way 1 ms, 4 ms; a clock 100 ms ahead; hopelessly late
        core = core_of(model)  # wall = 1000 + monotonic
        core.on_truth(truth(model, 0, model.positions0[0], "realtime", sent=1000.0 + 0.3 - late_s), 0.3)
        assert core.next_deadline() == pytest.approx(0.3 + window), late_s  # half a period after it arrived
        assert list(core.stats.truth_latency_ms.values) == [pytest.approx(1e3 * late_s)]  # (the stamp measures latency)


def test_realtime_truth_that_arrives_before_the_instant_supersedes_the_round() -> None:
    model = rectangle()
    p = model.positions0
    core = core_of(model)
    core.on_truth(truth(model, 0, p[0], "realtime"), 0.0)  # no neighbour sample yet: the round stays open
    core.on_truth(truth(model, 1, p[0], "realtime"), 0.001)
    assert core.stats.skipped == 1
    # the first sampling instant with a neighbour never heard of: nothing to hold, skipped too
    assert published(core.on_timer(1.0, True), "command") == []
    assert core.stats.skipped == 2


def test_coordinator_liveliness_flaps_and_router_outages() -> None:
    model = rectangle()
    core = core_of(model)  # the coordinator was seen at t = 0
    core.on_coordinator(False, True, 1.0)  # vanished, the router up: 2 s of grace
    assert core.on_timer(1.0 + COORDINATOR_GRACE_S - 0.01, True) == []
    core.on_coordinator(True, True, 2.5)  # back in time: a flap
    assert core.on_timer(10.0, True) == []
    core.on_coordinator(False, False, 20.0)  # vanished with the router: 5 s after the router was last unreachable
    assert core.on_timer(23.0, False) == []
    assert core.on_timer(24.0, True) == []
    assert core.on_timer(23.0 + ROUTER_OUTAGE_GRACE_S - 0.01, True) == []
    (out,) = core.on_timer(23.0 + ROUTER_OUTAGE_GRACE_S, True)
    assert out == Exit(4, "agent 1: the coordinator of run 't' was lost at tick 0; stopping")


def test_a_router_that_stays_away_ends_the_agent_whatever_the_tokens_say() -> None:
    """Zenoh may report the coordinator's token alive again after it vanished with the router (a
    late history sample): with no router for 5 s the agent leaves anyway."""
    core = core_of(rectangle())
    core.on_coordinator(False, False, 10.0)  # vanished with the router ...
    core.on_coordinator(True, False, 10.1)  # ... and reported alive again, the router still away
    assert core.on_timer(10.0 + ROUTER_OUTAGE_GRACE_S - 0.01, False) == []
    assert core.on_timer(11.0, True) == []  # (a router back resets the clock)
    assert core.on_timer(12.0, False) == []
    assert core.on_timer(12.0 + ROUTER_OUTAGE_GRACE_S - 0.01, False) == []
    (out,) = core.on_timer(12.0 + ROUTER_OUTAGE_GRACE_S, False)
    assert out == Exit(4, "agent 1: the coordinator of run 't' was lost at tick 0; stopping")


def test_no_coordinator_within_the_wait() -> None:
    core = AgentCore(rectangle(), AGENT, started=0.0, wall_offset=0.0, run_id="r", wait_coordinator_s=2.0)
    assert core.on_timer(1.9, True) == []
    assert core.on_timer(2.1, True) == [Exit(4, "agent 1: no coordinator for run 'r' within 2 s")]


def test_end_of_run_reports_then_leaves() -> None:
    model = rectangle()
    core = core_of(model)
    feed_tick(core, model, model.positions0, 0, 0.0)
    end = codec.encode(codec.Control("end", 1, (), "run complete"))
    outs = core.on_control(end, 1.0)
    report = codec.decode_report(published(outs, "report")[0], AGENT)
    assert report.stats["rounds"] == 1
    assert report.lost_readings == 0
    assert published(core.on_control(end, 1.5), "report")  # asked again: sent again
    assert core.on_timer(1.0 + END_LINGER_S - 0.01, True) == []
    assert core.on_timer(1.0 + END_LINGER_S, True) == [Exit(0)]
    assert core.on_signal(15) == [Exit(0)]  # after the end a stop signal changes nothing
    assert core_of(model).on_signal(15) == [Exit(143)]


def test_declared_lost_and_lost_neighbours() -> None:
    model = rectangle()
    core = core_of(model)
    feed_tick(core, model, model.positions0, 0, 0.0)
    outs = core.on_truth(truth(model, 1, model.positions0[0]), 0.01)
    for slot, j in enumerate(core.neighbour_ids):
        if j != 4:
            outs += core.on_position(slot, position(j, 1, model.positions0[j - 1]), 0.01)
    assert published(outs, "command") == []  # waiting for 4 ...
    lost = codec.encode(codec.Control("lost", 1, (4,), "process lost"))
    outs = core.on_control(lost, 0.02)  # ... which the coordinator declares lost: held, no longer awaited
    assert len(published(outs, "command")) == 1
    assert core.sensor.delivered == [True, True, False]
    me = codec.encode(codec.Control("lost", 1, (AGENT,), "process lost"))
    assert core.on_control(me, 0.03) == [Exit(4, "agent 1: declared lost by the coordinator at tick 1; stopping")]


def test_loss_with_hold_matches_the_reference() -> None:
    """Emulated loss: the agent's sensor holds exactly the readings the reference holds."""
    model = rectangle(loss=LossSpec(0.4), run=RunSpec(dt=0.01, duration=0.2, seed=7))
    ref = simulate(model)
    core = core_of(model)
    dt = model.spec.run.dt
    for k in range(ref.ticks):
        cmd = command_of(feed_tick(core, model, ref.p[k], k, 0.01 * k))
        np.testing.assert_array_equal(ref.p[k][0] + dt * (model.frames[0] @ np.array(cmd.velocity)), ref.p[k + 1][0])
    assert core.sensor.lost_total == ref.lost[0] > 0


def test_telemetry_is_batched_and_decodes_to_what_the_law_used() -> None:
    model = rectangle()
    telemetry = TelemetryBuffer(AGENT, 3, 2, wall_offset=0.0, batch_ticks=4, batch_s=10.0)
    core = core_of(model, telemetry=telemetry)
    ref = simulate(model, ticks=5)
    batches = []
    for k in range(5):
        batches += published(feed_tick(core, model, ref.p[k], k, 0.001 * k), "telemetry")
    assert len(batches) == 1  # 4 rows per batch: the fifth waits
    batch = decode_telemetry(batches[0], 3, 2, AGENT)
    assert batch.ticks.tolist() == [0, 1, 2, 3]
    # z of tick k in agent 1's (identity) frame: the true relative positions p_j - p_1
    for k in range(4):
        np.testing.assert_array_equal(batch.z[k], ref.p[k][[1, 2, 3]] - ref.p[k][0])
    end = codec.encode(codec.Control("end", 5, (), ""))
    rest = published(core.on_control(end, 1.0), "telemetry")  # flushed at the end
    assert decode_telemetry(rest[0], 3, 2, AGENT).ticks.tolist() == [4]
    assert codec.decode_report(published(core.on_control(end, 1.0), "report")[0]).stats["telemetry_batches"] == 2
