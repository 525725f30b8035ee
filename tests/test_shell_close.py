"""The Zenoh shells after their run: a callback still in flight when the session closes puts nothing.

A CI run printed ``callback error ... agents/process.py ... _on_truth ... zenoh.ZError: session
closed`` into an aborted run's one-line error: a truth reached an agent while its session was
closing, the core answered with its position, and the put failed on the closed session. Both
shells set ``closed`` (under their lock) when ``run()`` is over, and their dispatch then carries
out nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from agents.process import AgentConfig, AgentProcess
from coordinator.world import CoordinatorConfig, CoordinatorProcess
from formation.analysis import analyse
from formation.errors import RunError
from formation.plugins import load_spec
from protocol.coordinator import ControlOut, EventOut, TruthOut, WorldOut
from tests import wire_support as wire
from tests.distributed_support import new_run_id, router
from tests.worker_ports import worker_ports
from transport.keys import KeySpace
from transport.session import client_options, open_session

SPEC = Path(__file__).resolve().parents[1] / "specs" / "rectangle_2d.toml"
PORTS = worker_ports(24000, 24399)  # this file's loopback range


@dataclass(frozen=True)
class Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass(frozen=True)
class Sample:
    """What the shell's subscriber callbacks read of a ``zenoh.Sample``."""

    payload: Payload


def test_a_truth_after_the_agents_session_closed_puts_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    analysis = analyse(load_spec(SPEC))
    keys = KeySpace(new_run_id("closed"))
    config = AgentConfig(1, keys, wait_coordinator_s=0.3, telemetry=False)
    with router(PORTS) as endpoint:
        with open_session(client_options([endpoint], None)) as session:
            agent = AgentProcess(analysis.model, config, session)
            assert agent.run() == 4  # no coordinator came: the run is over, as after an abort
        assert session.is_closed()  # closed by its owner right after run(), as agents.commands does
        # the core would answer this first truth with the agent's position (a put on the closed session)
        agent._on_truth(Sample(Payload(wire.truth(1, 0, [0.0, 0.0]).pack())))  # type: ignore[arg-type]
    err = capsys.readouterr().err
    assert err == f"formation: error: agent 1: no coordinator for run {keys.run_id!r} within 0.3 s\n"


def test_the_coordinators_outputs_after_its_session_closed_put_nothing(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    analysis = analyse(load_spec(SPEC))
    keys = KeySpace(new_run_id("closed"))
    config = CoordinatorConfig(keys, "lockstep", tmp_path / "out", wait_agents_s=0.3, quiet=True)
    with router(PORTS) as endpoint:
        with open_session(client_options([endpoint], None)) as session:
            coordinator = CoordinatorProcess(analysis, config, session)
            with pytest.raises(RunError, match=r"agents 1, 2, 3, 4 of run .* not up within 0\.3 s"):  # (no tick ran)
                coordinator.run()
        assert session.is_closed()  # closed by its owner right after run(), as coordinator.commands does
        # every output the core can return, as a callback still in flight would hand them on
        coordinator._dispatch([TruthOut(0, wire.truth(1, 0, [0.0, 0.0]).pack()), ControlOut(b"end"),
                               WorldOut(b"batch"), EventOut(0, "a late warning", "WARN")])
    assert capsys.readouterr().err == ""  # neither zenoh's "session closed" nor the warning's line
    assert not (tmp_path / "out").exists()  # stopped before tick 0: nothing was written
