"""The coordinator's protocol core driven directly: no Zenoh, no processes, a fake clock.

Expected trajectories come from the reference simulator; the commands fed in are the reference's
own (recomputed here with the core's control law on the reference's readings would be circular,
so they are derived from the reference's trajectory: u_i = R_i^T (p_i(k+1) - p_i(k)) / dt).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from formation.model import FormationModel, compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.spec import RunSpec
from protocol import codec
from protocol.coordinator import (
    LOSS_CONFIRM_S,
    REPORT_RESEND_S,
    REPORT_WAIT_S,
    RESEND_AFTER_S,
    ControlOut,
    CoordinatorCore,
    CoordinatorOutput,
    EventOut,
    Stop,
    TruthOut,
)
from protocol.outage import ROUTER_OUTAGE_GRACE_S
from tests.conftest import SPECS


def phase(core: CoordinatorCore) -> str:
    """The core's phase (read through a function: it changes under the type checker's feet)."""
    return core.phase


def stop_of(core: CoordinatorCore) -> Stop | None:
    """The core's stop record (read through a function, as :func:`phase`)."""
    return core.stop

IDS = (1, 2, 3, 4)


def rectangle(**run: Any) -> FormationModel:
    spec = load_spec(SPECS / "rectangle_2d.toml")
    if run:
        spec = spec.with_overrides(run=RunSpec(**{"dt": 0.01, "duration": 0.1, **run}))
    return compile_model(spec)


def started(model: FormationModel, mode: str = "lockstep", **kw: Any) -> tuple[CoordinatorCore, list[Any]]:
    core = CoordinatorCore(model, mode, started=0.0, wall_offset=0.0, run_id="t", **kw)  # type: ignore[arg-type]
    outs: list[Any] = []
    for i in IDS:
        outs += core.on_agent_token(i, True, True, 0.0)
    return core, outs


def truths(outs: list[CoordinatorOutput], d: int = 2) -> dict[int, codec.Truth]:
    got = {}
    for o in outs:
        if isinstance(o, TruthOut):
            msg = codec.decode_truth(o.payload, d)
            got[msg.agent] = msg
    return got


def controls(outs: list[CoordinatorOutput]) -> list[codec.Control]:
    return [codec.decode_control(o.payload) for o in outs if isinstance(o, ControlOut)]


def reference_commands(model: FormationModel, ticks: int) -> np.ndarray:
    """(T, n, d) local-frame commands that reproduce the reference trajectory."""
    ref = simulate(model, ticks=ticks)
    v = np.diff(ref.p, axis=0) / model.spec.run.dt  # world velocities
    out: np.ndarray = np.einsum("nba,tnb->tna", model.frames, v)  # R_i^T v
    return out


def command(k: int, agent: int, u: Any, sent: float = 0.0, stale: int = 0) -> bytes:
    return codec.encode(codec.Command(k, agent, tuple(float(x) for x in u), sent, stale, 0))


def test_waits_for_every_agent_then_starts_tick_zero() -> None:
    model = rectangle()
    core = CoordinatorCore(model, "lockstep", started=0.0, wall_offset=0.0, run_id="t")
    for i in (1, 2, 3):
        assert truths(core.on_agent_token(i, True, True, 0.1)) == {}
    outs = core.on_agent_token(4, True, True, 0.2)
    got = truths(outs)
    assert sorted(got) == list(IDS)
    assert {m.tick for m in got.values()} == {0}
    np.testing.assert_array_equal([got[i].position for i in IDS], model.positions0)
    assert [o.text for o in outs if isinstance(o, EventOut)] == [
        "agent 4 joined", "tick 0: every agent up, no recorder; mode lockstep, run id t"]


def test_lockstep_integrates_when_every_command_is_in_and_equals_the_reference() -> None:
    model = rectangle(duration=0.05)
    ref = simulate(model)
    u = reference_commands(model, ref.ticks)
    core, _ = started(model)
    for k in range(ref.ticks):
        for r, i in enumerate(IDS):
            outs = core.on_command(i, command(k, i, u[k, r]), 0.001 * k)
            if r < 3:
                assert truths(outs) == {}
        if k + 1 < ref.ticks:
            np.testing.assert_allclose([truths(outs)[i].position for i in IDS], ref.p[k + 1], rtol=0, atol=1e-12)
    assert core.completed
    assert phase(core) == "finishing"
    assert [c.op for c in controls(outs)] == ["end"]
    np.testing.assert_allclose(core.trajectory.arrays()[1], ref.p, rtol=0, atol=1e-12)


def test_lockstep_duplicates_future_and_unknown_commands() -> None:
    core, _ = started(rectangle())
    core.on_command(1, command(0, 1, (0.0, 0.0)), 0.0)
    core.on_command(1, command(0, 1, (9.0, 9.0)), 0.0)  # a duplicate: ignored
    core.on_command(2, command(5, 2, (0.0, 0.0)), 0.0)  # the future: rejected
    core.on_command(None, command(0, 9, (0.0, 0.0)), 0.0)  # not an agent of the spec
    core.on_command(3, b"garbage", 0.0)
    assert (core.stats.ignored, core.stats.rejected) == (1, 3)
    assert core.U[0] == (0.0, 0.0)


def test_lockstep_resends_missing_truths_then_times_out_naming_the_agents() -> None:
    core, _ = started(rectangle(), tick_timeout_s=5.0)
    core.on_command(1, command(0, 1, (0.0, 0.0)), 0.0)
    core.on_command(2, command(0, 2, (0.0, 0.0)), 0.0)
    assert truths(core.on_timer(RESEND_AFTER_S - 0.01, True)) == {}
    assert sorted(truths(core.on_timer(RESEND_AFTER_S, True))) == [3, 4]  # re-put to those missing
    assert core.stats.resends == 2
    outs = core.on_timer(5.01, True)
    assert core.stop is not None
    assert core.stop.exit_code == 4
    assert core.stop.message == "tick 0: no command from agent(s) 3, 4 within 5 s"
    assert [c.op for c in controls(outs)] == ["abort"]


def test_realtime_stale_command_is_applied_at_the_next_instant() -> None:
    model = rectangle(duration=1.0)
    dt = model.spec.run.dt
    core, _ = started(model, "realtime")
    for i in IDS:
        core.on_command(i, command(0, i, (0.0, 0.0)), 0.001)
    core.on_timer(dt, True)  # tick 0 integrated with everyone's command of tick 0
    assert core.k == 1
    assert sum(core.stats.stale_commands.values()) == 0
    for i in (1, 2, 3):
        core.on_command(i, command(1, i, (0.0, 0.0)), dt + 0.001)
    assert core.on_deadline(2 * dt - 1e-6) == []  # (the shell's light turn: the instant has not come)
    assert core.k == 1
    core.on_deadline(2 * dt)  # agent 4's command of tick 1 missed the instant: stale
    assert core.k == 2
    assert core.stats.stale_commands == {1: 0, 2: 0, 3: 0, 4: 1}
    p_before = list(core.p[3])
    core.on_command(4, command(1, 4, (1.0, 0.0)), 2 * dt + 0.001)  # late: applied at the next instant
    core.on_timer(3 * dt, True)
    assert core.stats.stale_commands[4] == 2  # (it is of tick 1, integrated at tick 2: still stale)
    moved = np.array(core.p[3]) - np.array(p_before)
    np.testing.assert_allclose(moved, dt * (model.frames[3] @ np.array([1.0, 0.0])), rtol=0, atol=1e-15)
    assert core.next_deadline() == pytest.approx(4 * dt)


def test_agent_token_flap_and_router_outage_are_not_losses() -> None:
    core, _ = started(rectangle(), tick_timeout_s=100.0)
    core.on_agent_token(3, False, True, 1.0)  # vanished, router up: confirmed after LOSS_CONFIRM_S ...
    core.on_agent_token(3, True, True, 1.0 + LOSS_CONFIRM_S / 2)  # ... but it came back: a flap
    core.on_timer(2.0, True)
    assert core.stop is None
    core.on_agent_token(2, False, False, 3.0)  # vanished with the router
    core.on_timer(3.5, False)
    core.on_timer(4.0, True)  # the router is back; 2 must be back within 5 s of 3.5
    core.on_timer(3.5 + ROUTER_OUTAGE_GRACE_S - 0.01, True)
    assert core.stop is None
    core.on_timer(3.5 + ROUTER_OUTAGE_GRACE_S, True)
    stop = stop_of(core)
    assert stop is not None
    assert (stop.exit_code, stop.message) == (3, "agent 2 lost at tick 0 (on_agent_loss = 'abort')")


def test_freeze_policy_keeps_going_without_the_lost_agent() -> None:
    model = compile_model(load_spec(SPECS / "rectangle_2d.toml").with_overrides(
        run=RunSpec(dt=0.01, duration=0.1, on_agent_loss="freeze")))
    core, _ = started(model, via_router=False)
    for i in (1, 2, 3):
        core.on_command(i, command(0, i, (0.1, 0.0)), 0.0)
    outs = core.on_agent_token(4, False, True, 0.01)  # no router: lost at once; the tick completes
    assert [(c.op, c.agents) for c in controls(outs)] == [("lost", (4,))]
    assert sorted(truths(outs)) == [1, 2, 3]
    assert truths(outs)[1].lost == (4,)
    assert core.k == 1
    assert core.lost_at == {4: 0}
    np.testing.assert_array_equal(core.p[3], model.positions0[3])


def test_interrupt_names_the_signal_and_collects_reports_bounded() -> None:
    core, _ = started(rectangle())
    outs = core.on_signal(15, 1.0)
    assert core.stop is not None
    assert (core.stop.message, core.stop.exit_code) == ("interrupted by SIGTERM at tick 0", 143)
    assert [c.op for c in controls(outs)] == ["abort"]
    assert controls(core.on_timer(1.0 + REPORT_RESEND_S - 0.01, True)) == []
    assert [c.op for c in controls(core.on_timer(1.0 + REPORT_RESEND_S, True))] == ["abort"]  # re-sent
    report = codec.encode(codec.Report(1, 10, 9, "h", 0, 0))
    core.on_report(1, report, 1.6)
    assert phase(core) == "finishing"
    core.on_timer(1.0 + REPORT_WAIT_S, True)
    assert phase(core) == "done"
    assert set(core.reports) == {1}


def test_reports_of_every_agent_end_the_collection_at_once() -> None:
    core, _ = started(rectangle())
    core.on_signal(2, 0.0)
    for i in IDS:
        core.on_report(i, codec.encode(codec.Report(i, 10, 9, "h", 0, 0)), 0.1)
    assert phase(core) == "done"


def test_log_lines_wait_for_an_expected_recorder_and_a_lost_one_is_only_a_warning() -> None:
    model = rectangle()
    core = CoordinatorCore(model, "lockstep", started=0.0, wall_offset=0.0, run_id="t", recorder=True)
    early = [o for i in IDS for o in core.on_agent_token(i, True, True, 0.1)]
    assert truths(early) == {}  # every agent is up, but the recorder is not: no tick 0 yet
    assert [o for o in early if isinstance(o, EventOut)] == []  # and nobody could hear the log yet
    outs = core.on_recorder_token(True, True, 0.2)
    texts = [o.text for o in outs if isinstance(o, EventOut)]
    assert texts[:4] == [f"agent {i} joined" for i in IDS]  # replayed for the recorder
    assert sorted(truths(outs)) == list(IDS)
    core.on_recorder_token(False, True, 1.0)
    outs = core.on_timer(1.0 + LOSS_CONFIRM_S, True)
    assert [(o.level, o.text) for o in outs if isinstance(o, EventOut)] == [
        ("WARN", "the recorder was lost at tick 0; the run goes on, its recording ends there")]
    assert core.stop is None
    assert core.recording_status == "recorder lost at tick 0"


def test_no_agents_within_the_wait_and_divergence() -> None:
    model = rectangle()
    core = CoordinatorCore(model, "lockstep", started=0.0, wall_offset=0.0, run_id="t", wait_agents_s=2.0)
    core.on_agent_token(2, True, True, 0.5)
    core.on_timer(2.01, True)
    assert phase(core) == "done"
    assert not core.ran
    assert core.stop is not None
    assert core.stop.message.startswith("agents 1, 3, 4 of run 't' not up within 2 s")
    core = CoordinatorCore(model, "lockstep", started=10.0, wall_offset=0.0, run_id="t")
    for i, up_at in zip(IDS, (10.5, 11.0, 11.5, 12.25), strict=True):
        core.on_agent_token(i, True, True, up_at)
    assert phase(core) == "running"
    assert core.startup_s == 2.25  # the start to the last agent's token: the slowest start-up
    # with --recorder the recorder is waited for too, and named when it is the one missing
    for missing_agent, expected in ((True, "agents 4 and the recorder"), (False, "the recorder")):
        core = CoordinatorCore(model, "lockstep", started=0.0, wall_offset=0.0, run_id="t", wait_agents_s=2.0,
                               recorder=True)
        for i in IDS[:-1] if missing_agent else IDS:
            core.on_agent_token(i, True, True, 0.5)
        assert phase(core) == "waiting"
        assert math.isnan(core.startup_s)
        core.on_timer(2.01, True)
        assert core.stop is not None
        assert not core.ran
        assert core.stop.message == (f"{expected} of run 't' not up within 2 s "
                                     "(started with the same --run-id and router?)")
    core, _ = started(rectangle(dt=1.0, duration=10.0))
    for i in IDS:
        core.on_command(i, command(0, i, (1e12, 0.0)), 0.0)  # beyond the wire's limit: rejected
    assert core.stats.rejected == 4
    assert core.k == 0
    for k in (0, 1):  # 6e8 m/s for 1 s, twice: |p| > 1e9 m after tick 1
        for i in IDS:
            core.on_command(i, command(k, i, (6e8, 0.0)), 0.0)
    stop = stop_of(core)
    assert stop is not None
    assert (stop.exit_code, stop.message) == (4, "the formation diverged at tick 1 (|p| > 1e+09 m); is dt too large?")
    core, _ = started(rectangle())  # an agent that diverges sends the wire's limit: that is divergence too
    for i in IDS:
        core.on_command(i, command(0, i, (1e9, 0.0)), 0.0)
    stop = stop_of(core)
    assert stop is not None
    assert stop.exit_code == 4
    assert stop.message == "the formation diverged at tick 0 (|u| >= 1e+09 m/s); is dt too large?"


def test_realtime_divergence_after_stale_commands_names_them_and_no_fraction_exceeds_one() -> None:
    model = rectangle(dt=1.0, duration=10.0)
    core, _ = started(model, "realtime")
    for i in IDS:
        core.on_command(i, command(0, i, (0.0, 0.0)), 0.5)
    core.on_timer(1.0, True)  # tick 0: every command fresh
    core.on_timer(2.0, True)  # tick 1: none came, so the four commands of tick 0 are one period late
    core.on_timer(3.0, True)  # tick 2: two periods late
    assert core.k == 3
    assert core.stats.integrations == dict.fromkeys(IDS, 3)
    assert core.stats.stale_commands == dict.fromkeys(IDS, 2)
    assert core.stats.command_lag == {0: 4, 1: 4, 2: 4}
    for i in IDS:  # a command of tick 2 at the wire's limit, integrated at tick 3: the run diverges there
        core.on_command(i, command(2, i, (codec.VALUE_LIMIT, 0.0)), 3.5)
    core.on_timer(4.0, True)
    stop = stop_of(core)
    assert stop is not None
    assert core.k == 3  # tick 3 was not integrated ...
    assert core.stats.integrations == dict.fromkeys(IDS, 3)  # ... and is no integration: 8 of 12 stale, not 12 of 12
    assert stop.message == (
        "the formation diverged at tick 3 (|u| >= 1e+09 m/s); 66.7 % of the commands so far were stale (8 of 12 "
        "integrations), applied 1.5 periods late (median of the stale ones; up to 2): real time was not held, and a "
        "loop whose commands come that late can diverge at a dt the spec allows (formation check)")
    # at a dt the loop is unstable at anyway (formation check's bound), dt is named, stale or not
    core, _ = started(model, "realtime", dt_stable=0.5)
    core.on_timer(1.0, True)
    core.on_timer(2.0, True)
    for i in IDS:
        core.on_command(i, command(1, i, (codec.VALUE_LIMIT, 0.0)), 2.5)
    core.on_timer(3.0, True)
    stop = stop_of(core)
    assert stop is not None
    assert sum(core.stats.stale_commands.values()) == 8  # (nothing came before tick 1: all of it stale)
    assert stop.message.endswith("is dt too large?")
    # lockstep keeps the old question
    core, _ = started(rectangle(dt=1.0, duration=10.0))
    for i in IDS:
        core.on_command(i, command(0, i, (codec.VALUE_LIMIT, 0.0)), 0.0)
    stop = stop_of(core)
    assert stop is not None
    assert stop.message.endswith("is dt too large?")
