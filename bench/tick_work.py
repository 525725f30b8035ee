#!/usr/bin/env python3
"""The Python work of one lockstep tick in an agent and in the coordinator, without Zenoh.

Usage::

    python bench/tick_work.py [--spec specs/rectangle_2d.toml] [--dynamics MODEL] [--repeat 5]

The protocol cores (:class:`protocol.agent.AgentCore`, :class:`protocol.coordinator.CoordinatorCore`)
are fed canned payloads, as their Zenoh shells feed them: an agent gets its truth and each
neighbour's position and returns its position and its command; the coordinator gets every
agent's command and returns the next tick's truths. So this measures only our own per-tick work
(decoding and validating, the sensor, the law, the integration, encoding, bookkeeping, the
telemetry rows) on an idle core: the floor under what a distributed tick costs. Best of
``--repeat`` rounds. ``--dynamics`` runs the spec under another robot model (``formation
dynamics``; its truths then carry the state beyond position).

``--cold`` also measures the same work with the caches disturbed before every message
(:class:`Disturbance`: 16 MB of memory written and some unrelated Python run, untimed), as the
other processes of a run disturb them on a 2-core machine: a 20-agent lockstep run has 22
processes taking turns on two cores, so each callback starts with little of its code and data in
the caches. On the 2-core AMD EPYC VM this model gave agent 8 of the 20-agent strip 26 + 101 us
per tick (its truth, then its four neighbours' positions; warm: 5 + 19 us), against 41-42 +
112-121 us measured inside a real run with ``time.thread_time()`` around the same calls.
``--agents N`` uses the triangulated strip of ``bench/formations.py`` instead of ``--spec``, and
``--agent ID`` picks the agent (default: the lowest id).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from formations import strip_spec

from formation.model import FormationModel, compile_model
from formation.plugins import (
    load_spec,
    with_dynamics,
)
from protocol import codec
from protocol.agent import AgentCore, Publish
from protocol.coordinator import CoordinatorCore, TruthOut
from protocol.telemetry import TelemetryBuffer

ROOT = Path(__file__).resolve().parent.parent


def load_model(spec_path: Path, dynamics: str | None) -> FormationModel:
    spec = load_spec(spec_path)
    return compile_model(spec if dynamics is None else with_dynamics(spec, dynamics))


class Disturbance:
    """Called between two messages in ``--cold``: writes one byte per cache line of ``nbytes``
    (beyond a core's L2, 2 MB on the EPYC VM, and half its 32 MB L3) and builds and sorts a table
    of 3 000 strings (the interpreter's own memory). About 1 ms a call; never timed."""

    def __init__(self, nbytes: int = 16 << 20) -> None:
        self.memory = bytearray(nbytes)
        self.ones = b"\x01" * (nbytes // 64)

    def __call__(self) -> None:
        self.memory[::64] = self.ones
        table = {i: str(i) for i in range(3000)}
        sorted(table.values())


Between = Callable[[], None] | None


def agent_tick_us(spec_path: Path, ticks: int, telemetry: bool, dynamics: str | None = None,
                  agent: int | None = None, between: Between = None) -> tuple[float, float]:
    """Microseconds of one agent's lockstep tick (truth and positions in -> command out): the truth's
    part and the positions' part (the last completes the round: the sensor, the law, the command).
    ``agent``: its id (None: the lowest); ``between``: called before every message, untimed."""
    model = load_model(spec_path, dynamics)
    agent_id = int(model.ids[0]) if agent is None else agent
    nbrs = model.neighbourhood(agent_id).ids
    buffer = TelemetryBuffer(agent_id, len(nbrs), model.d, 0.0) if telemetry else None
    core = AgentCore(model, agent_id, started=0.0, wall_offset=0.0, telemetry=buffer)
    core.on_coordinator(True, True, 0.0)
    ticks = min(ticks, model.spec.run.ticks)
    origin = [1.0, 2.0, 0.5][: model.d]
    state = [0.1] * model.robot.width  # (a heading, a velocity: its value does not change the work)
    truths = [codec.truth_payload(k, agent_id, [x + 1e-4 * k for x in origin], 0.0, [], "lockstep", state)
              for k in range(ticks)]
    positions = [[codec.position_payload(k, j, [float(j), 0.5 + 1e-4 * k, 0.0][: model.d], 0.0) for j in nbrs]
                 for k in range(ticks)]
    commands = 0
    clock = time.perf_counter
    truth_s = positions_s = 0.0
    for k in range(ticks):
        now = 1e-3 * k
        if between is not None:
            between()
        start = clock()
        outs = core.on_truth(truths[k], now)
        truth_s += clock() - start
        for slot, data in enumerate(positions[k]):
            if between is not None:
                between()
            start = clock()
            outs += core.on_position(slot, data, now)
            positions_s += clock() - start
        commands += sum(1 for o in outs if type(o) is Publish and o.topic == "command")
    if commands != ticks:
        raise RuntimeError(f"agent answered {commands} of {ticks} ticks")
    return 1e6 * truth_s / ticks, 1e6 * positions_s / ticks


def coordinator_tick_us(spec_path: Path, ticks: int, dynamics: str | None = None, between: Between = None) -> float:
    """Microseconds of the coordinator's lockstep tick (n commands in -> n truths out);
    ``between``: called before every command, untimed."""
    model = load_model(spec_path, dynamics)
    core = CoordinatorCore(model, "lockstep", started=0.0, wall_offset=0.0, via_router=False)
    ids = core.ids
    for i in ids:
        core.on_agent_token(i, True, True, 0.0)
    ticks = min(ticks, core.T - 1)
    commands = [[codec.command_payload(k, i, [0.01, -0.02, 0.0][: model.d], 1.0, 0, 0) for i in ids]
                for k in range(ticks)]
    truths = 0
    clock = time.perf_counter
    elapsed = 0.0
    for k in range(ticks):
        for i, data in zip(ids, commands[k], strict=True):
            if between is not None:
                between()
            start = clock()
            outs = core.on_command(i, data, 1e-3 * k)
            elapsed += clock() - start
            truths += sum(1 for o in outs if type(o) is TruthOut)
    if core.k != ticks or truths != ticks * len(ids):
        raise RuntimeError(f"coordinator completed {core.k} of {ticks} ticks")
    return 1e6 * elapsed / ticks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--spec", type=Path, default=ROOT / "specs" / "rectangle_2d.toml", help="the formation")
    parser.add_argument("--agents", type=int, metavar="N",
                        help="the triangulated strip of N agents (bench/formations.py) instead of --spec")
    parser.add_argument("--agent", type=int, metavar="ID", help="the agent measured (default: the lowest id)")
    parser.add_argument("--ticks", type=int, default=5000, help="ticks per round (at most the spec's)")
    parser.add_argument("--repeat", type=int, default=5, help="rounds; the best is reported")
    parser.add_argument("--dynamics", metavar="MODEL", help="run the spec under this robot model (formation dynamics)")
    parser.add_argument("--cold", action="store_true",
                        help="also with the caches disturbed before every message (1 000 ticks at most; see above)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="tick-work-") as tmp:
        spec = args.spec
        if args.agents is not None:
            if args.agents < 3:
                parser.error(f"--agents: expected a strip of at least 3 agents, got {args.agents}")
            spec = Path(tmp) / f"strip_{args.agents}.toml"
            spec.write_text(strip_spec(args.agents, args.ticks + 1))
        if args.agent is not None and args.agent not in load_model(spec, None).ids:
            parser.error(f"--agent: expected an agent id of {spec.name}, got {args.agent}")
        name = f"{spec.name}{f' ({args.dynamics})' if args.dynamics else ''}"
        report(name, spec, args.ticks, args.repeat, args.dynamics, args.agent, None, "warm")
        if args.cold:
            report(name, spec, min(args.ticks, 1000), args.repeat, args.dynamics, args.agent, Disturbance(), "cold")
    return 0


def report(name: str, spec: Path, ticks: int, repeat: int, dynamics: str | None, agent: int | None,
           between: Between, label: str) -> None:
    """Print the best of ``repeat`` rounds of each measurement."""
    plain = min((agent_tick_us(spec, ticks, False, dynamics, agent, between) for _ in range(repeat)), key=sum)
    rows = min((agent_tick_us(spec, ticks, True, dynamics, agent, between) for _ in range(repeat)), key=sum)
    coordinator = min(coordinator_tick_us(spec, ticks, dynamics, between) for _ in range(repeat))
    print(f"{name}, {label}: agent tick {sum(plain):.1f} us (truth {plain[0]:.1f}, positions {plain[1]:.1f}; "
          f"{sum(rows):.1f} us with telemetry rows), coordinator tick {coordinator:.1f} us "
          f"(Python work without Zenoh, best of {repeat}, {ticks} ticks)")


if __name__ == "__main__":
    sys.exit(main())
