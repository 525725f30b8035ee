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


def cmd_agent(args: argparse.Namespace) -> int:
    from formation.analysis import load_checked_spec
    from transport.flags import secure_options
    from transport.keys import KeySpace, check_run_id
    from transport.session import client_options

    if not args.wait_coordinator > 0:
        raise UsageError(f"--wait-coordinator: expected a number > 0, got {args.wait_coordinator:g}")
    keys = KeySpace(check_run_id(args.run_id))
    options = secure_options(client_options(args.connect, args.listen, args.lease_ms, args.connect_timeout), args)
    spec, analysis = load_checked_spec(args.spec)  # the full check, as every command: before any session
    if args.agent_id not in spec.ids:
        known = ", ".join(map(str, spec.ids[:12])) + (", ..." if len(spec.ids) > 12 else "")
        raise UsageError(f"--id: agent {args.agent_id} is not in {args.spec} (ids: {known})")
    import os

    from agents.process import DROP_SAMPLES_ENV, AgentConfig, AgentProcess, dropped_samples
    from transport.session import open_session

    drops = dropped_samples(args.agent_id, os.environ.get(DROP_SAMPLES_ENV, ""))
    config = AgentConfig(agent_id=args.agent_id, keys=keys, wait_coordinator_s=args.wait_coordinator,
                         telemetry=not args.no_record, drop_samples=drops)
    with open_session(options) as session:  # (closed whatever happens)
        return AgentProcess(analysis.model, config, session).run()
