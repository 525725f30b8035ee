"""``formation agent SPEC --id N``: one agent process of a distributed run."""

from __future__ import annotations

import argparse
from typing import Any

from formation.errors import UsageError
from transport.flags import add_record_flags, add_session_flags


def register(sub: Any) -> None:
    p = sub.add_parser(
        "agent", help="run one agent process of a distributed run",
        description="Run agent N of SPEC: publish its position every tick, hear its neighbours' positions, measure "
                    "them through the emulated sensor (local frame, noise, delay, loss), compute its command with "
                    "the control law and send it to the coordinator; publish its own view as telemetry for the "
                    "recorder. It writes no file. Exits 0 when the coordinator ends the run, non-zero (4) a few "
                    "seconds after the coordinator disappears or when none shows up.",
        epilog="Key expressions are namespaced by --run-id; see docs/protocol.md.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--id", type=int, required=True, metavar="N", dest="agent_id", help="this agent's id in SPEC")
    add_session_flags(p)
    add_record_flags(p, "publish no telemetry (the agent's own view) for the recorder")
    p.add_argument("--wait-coordinator", type=float, default=60.0, metavar="SECONDS",
                   help="exit non-zero if no coordinator of the run shows up within this long (default 60)")
    p.set_defaults(handler=cmd_agent)

    p = sub.add_parser(
        "agents", help="run several agent processes of a distributed run, forked from one pre-imported parent",
        description="Run agents of SPEC (--ids; default: every agent), each its own OS process with its own Zenoh "
                    "session, exactly as `formation agent SPEC --id N` would: this parent imports and checks the "
                    "spec once and forks one process per agent before any session is opened, so the start-up does "
                    "not grow with the imports. No agent outlives it (SIGINT/SIGTERM are forwarded to them, and "
                    "the kernel kills each if it dies, even by SIGKILL). Exits when they all have: 0 if each "
                    "exited 0, else the first non-zero code. `formation run` starts its agents this way (not "
                    "with --secure).",
        epilog="Key expressions are namespaced by --run-id; see docs/protocol.md.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--ids", metavar="N,M,...", help="the agents to run, comma-separated (default: every agent of SPEC)")
    add_session_flags(p)
    add_record_flags(p, "publish no telemetry (the agents' own views) for the recorder")
    p.add_argument("--wait-coordinator", type=float, default=60.0, metavar="SECONDS",
                   help="exit non-zero if no coordinator of the run shows up within this long (default 60)")
    p.set_defaults(handler=cmd_agents)


def _prepare(args: argparse.Namespace) -> tuple[Any, Any, Any, tuple[int, ...]]:
    """What every agent of the command line needs: (session options, key space, analysis, spec ids),
    after checking the flags and the spec (before any session)."""
    from formation.analysis import load_checked_spec
    from transport.flags import secure_options
    from transport.keys import KeySpace, check_run_id
    from transport.session import client_options

    if not args.wait_coordinator > 0:
        raise UsageError(f"--wait-coordinator: expected a number > 0, got {args.wait_coordinator:g}")
    keys = KeySpace(check_run_id(args.run_id))
    options = secure_options(client_options(args.connect, args.listen, args.lease_ms, args.connect_timeout), args)
    spec, analysis = load_checked_spec(args.spec)  # the full check, as every command: before any session
    return options, keys, analysis, tuple(int(i) for i in spec.ids)


def _check_id(flag: str, agent_id: int, ids: tuple[int, ...], spec: str) -> None:
    if agent_id not in ids:
        known = ", ".join(map(str, ids[:12])) + (", ..." if len(ids) > 12 else "")
        raise UsageError(f"{flag}: agent {agent_id} is not in {spec} (ids: {known})")


def _run_agent(options: Any, keys: Any, analysis: Any, agent_id: int, args: argparse.Namespace) -> int:
    """Open this agent's own session and run it until the run is over; its exit code."""
    import os

    from agents.process import DROP_SAMPLES_ENV, AgentConfig, AgentProcess, dropped_samples
    from transport.session import open_session

    drops = dropped_samples(agent_id, os.environ.get(DROP_SAMPLES_ENV, ""))
    config = AgentConfig(agent_id=agent_id, keys=keys, wait_coordinator_s=args.wait_coordinator,
                         telemetry=not args.no_record, drop_samples=drops)
    agent: AgentProcess | None = None
    try:
        with open_session(options) as session:  # (closed whatever happens)
            agent = AgentProcess(analysis.model, config, session)
            return agent.run()
    finally:
        if agent is not None:
            agent.join()  # (the session is closed: its truth thread leaves Zenoh before the interpreter ends)


def cmd_agent(args: argparse.Namespace) -> int:
    options, keys, analysis, ids = _prepare(args)
    _check_id("--id", args.agent_id, ids, args.spec)
    return _run_agent(options, keys, analysis, args.agent_id, args)


def cmd_agents(args: argparse.Namespace) -> int:
    import gc

    import agents.process  # noqa: F401  (imported here, once, before the forks)
    from formation.errors import FormationError, stderr_line
    from transport.processes import ForkedChildren

    options, keys, analysis, ids = _prepare(args)
    chosen = ids if args.ids is None else _parse_ids(args.ids)
    for agent_id in chosen:
        _check_id("--ids", agent_id, ids, args.spec)

    def run(agent_id: int) -> int:
        try:
            return _run_agent(options, keys, analysis, agent_id, args)
        except FormationError as err:  # (as formation agent's CLI would report it)
            stderr_line(f"formation: error: {err}")
            return err.exit_code

    gc.collect()
    gc.freeze()  # the modules, the spec and the model: shared with the children, skipped by their collections
    children = ForkedChildren()
    for agent_id in chosen:
        children.fork(f"agent-{agent_id}", lambda agent_id=agent_id: run(agent_id))  # type: ignore[misc]
    return children.wait()


def _parse_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise UsageError(f"--ids: expected agent ids separated by commas (e.g. 1,2,3), got {text!r}") from None
    if len(set(ids)) != len(ids):
        raise UsageError(f"--ids: an agent is named twice in {text!r}")
    return ids
