"""``formation run``, ``formation router`` and ``formation coordinator`` (Zenoh; imported lazily)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from formation.errors import FormationError, RunError, UsageError, stderr_line
from formation.extensions import load_recorder
from formation.spec import MODES
from transport.flags import add_record_flags, add_router_tls_flags, add_session_flags, require_recording, secure_options
from transport.keys import KeySpace, check_run_id
from transport.session import DEFAULT_LEASE_MS, DEFAULT_ROUTER_LISTEN

_EPILOG_PIECES = (
    "Key expressions are namespaced by --run-id (formation/<run-id>/...), so several runs can share "
    "one router. See docs/protocol.md and docs/distributed.md."
)



def register(sub: Any) -> None:
    p = sub.add_parser(
        "run", help="run a spec distributed: a router, a coordinator and one OS process per agent",
        description="Run SPEC over Zenoh: start a router on a free loopback port (unless --connect is given), "
                    "`formation coordinator` and `formation agents` (one process per agent); write "
                    "DIR/summary.json (backend \"zenoh\"), DIR/trajectory.npz and DIR/recording.rrd. "
                    "Ctrl-C stops every process, keeps the outputs so far and exits 130 (143 for SIGTERM); "
                    "otherwise the exit code is the coordinator's (3: an agent was lost with "
                    "on_agent_loss = \"abort\").",
        epilog=_EPILOG_PIECES)
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--connect", metavar="ENDPOINT", help="use this running router instead of starting one")
    p.add_argument("--port", type=int, metavar="N",
                   help="port of the local router (default: a free one in 28000-32767, below the kernel's "
                        "ephemeral range)")
    p.add_argument("--mode", choices=MODES, help="timing mode (default: the spec's run.mode)")
    p.add_argument("--run-id", metavar="ID", help="namespace of the run's keys (default: a fresh random id)")
    p.add_argument("--no-record", action="store_true", help="do not write recording.rrd")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")
    p.add_argument("--spawn", action="store_true", help="open a live Rerun viewer and stream the run to it")
    p.add_argument("--viewer", metavar="URL", default=None,
                   help="stream the run to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy "
                        "(--connect is the Zenoh router's endpoint)")
    p.add_argument("--keep-parts", action="store_true",
                   help="no effect (kept for old scripts): one recorder writes recording.rrd, there are no parts")
    p.add_argument("--wait-agents", type=float, default=60.0, metavar="SECONDS",
                   help="how long the coordinator waits for every agent to come up (default 60)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, metavar="N",
                   help=f"Zenoh link lease of every process (default {DEFAULT_LEASE_MS})")
    p.add_argument("--secure", action="store_true",
                   help="per-run credentials for every process and an access-control policy on the run's router: "
                        "each agent may publish only its own keys and query only its neighbours, only the "
                        "coordinator publishes the truth feed and receives commands (see docs/failure-modes.md)")
    add_router_tls_flags(p, "with --secure: ")
    p.add_argument("--ros2", action="store_true",
                   help="also start `formation ros2`, the live bridge that publishes the run to ROS 2 over rmw_zenoh "
                        "(needs the recording: its world truth; docs/ros2.md)")
    p.add_argument("--ros2-domain", type=int, default=None, metavar="N",
                   help="with --ros2: the ROS domain id 0-232 (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--router-in-coordinator", action="store_true",
                   help="no router process: the coordinator's own session is the run's router (formation coordinator "
                        "--serve), one process fewer on every message's way; not with --connect or --secure")
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("router", help="run a Zenoh router (plain Python) until SIGINT/SIGTERM",
                       description="Run a Zenoh router until SIGINT or SIGTERM (then exit 0). Coordinators and "
                                   "agents of any number of runs connect to it.")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_LISTEN})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to link with (repeatable; multi-host setups)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, metavar="N",
                   help=f"Zenoh link lease in ms (default {DEFAULT_LEASE_MS})")
    p.add_argument("--quiet", action="store_true", help="do not print the listening line")
    p.add_argument("--security-config", metavar="FILE",
                   help="JSON object of extra Zenoh configuration entries (user/password dictionary, access "
                        "control, TLS), as written by formation run --secure or formation secrets (DIR/router/"
                        "security.json; relative paths in it are relative to FILE's directory)")
    p.set_defaults(handler=cmd_router)

    p = sub.add_parser(
        "coordinator", help="run the coordinator of a distributed run (ground truth, kinematics)",
        description="Wait until every agent of SPEC is up (liveliness), run the ticks, write DIR/summary.json "
                    "(backend \"zenoh\") and DIR/trajectory.npz, exit 0. Exit 3 naming the agent and the tick "
                    "when an agent is lost and on_agent_loss = \"abort\"; with \"freeze\" the run goes on with "
                    "that agent frozen. Exit 4 when agents do not come up or a tick times out.",
        epilog=_EPILOG_PIECES)
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    add_session_flags(p)
    p.add_argument("--mode", choices=MODES, help="timing mode (default: the spec's run.mode)")
    add_record_flags(p, "use no recorder, even with --recorder")
    p.add_argument("--wait-agents", type=float, default=60.0, metavar="SECONDS",
                   help="how long to wait for every agent before tick 0 (default 60)")
    p.add_argument("--tick-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="lockstep: give up when a tick's commands are not all in after this long (default 30)")
    p.add_argument("--stride", type=int, default=1, metavar="N",
                   help="keep every N-th tick in trajectory.npz (default 1; the last state is always kept)")
    p.add_argument("--recorder", action="store_true",
                   help="wait (like for the agents) for `formation recorder` of the run before tick 0, and let it "
                        "finish the recording before reporting completion (a recorder that is up anyway is used too)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")
    p.add_argument("--serve", action="append", metavar="ENDPOINT",
                   help="be the run's router too: this process's session is a Zenoh router listening on ENDPOINT "
                        "(repeatable), which the agents connect to; no separate router on the per-tick path "
                        "(docs/distributed.md, \"The collapse at the machine's limit\"). Not with --connect/--listen")
    p.add_argument("--no-verdict-line", action="store_true", help=argparse.SUPPRESS)  # (formation run prints it)
    p.set_defaults(handler=cmd_coordinator)


def _positive(value: float, flag: str) -> None:
    if not value > 0:
        raise UsageError(f"{flag}: expected a number > 0, got {value:g}")


def cmd_router(args: argparse.Namespace) -> int:
    from coordinator.router import run_router
    from transport.session import router_options

    options = router_options(args.listen, args.lease_ms, args.connect)
    if args.security_config:
        from transport.security import load_entries

        options = options.with_entries(load_entries(args.security_config))
    return run_router(options, quiet=args.quiet)


def cmd_coordinator(args: argparse.Namespace) -> int:
    from formation.analysis import load_checked_spec
    from formation.commands import positive_int
    from formation.outputs import prepare_out_dir, write_spec_copy
    from transport.session import client_options

    _positive(args.wait_agents, "--wait-agents")
    _positive(args.tick_timeout, "--tick-timeout")
    positive_int(args.stride, "--stride")
    keys = KeySpace(check_run_id(args.run_id))
    if args.serve and (args.connect or args.listen):
        raise UsageError("--serve: the coordinator is then the router; drop --connect and --listen")
    if args.serve:
        from transport.session import router_options

        options = router_options(args.serve, args.lease_ms)
    else:
        options = secure_options(client_options(args.connect, args.listen, args.lease_ms, args.connect_timeout),
                                 args)
    spec, analysis = load_checked_spec(args.spec)
    out = prepare_out_dir(args.out)
    write_spec_copy(out, args.spec)  # the output directory is self-contained (formation plot DIR)
    from coordinator.world import CoordinatorConfig, CoordinatorProcess
    from transport.session import open_session

    config = CoordinatorConfig(keys=keys, mode=args.mode or spec.run.mode, out_dir=out, wait_agents_s=args.wait_agents,
                               tick_timeout_s=args.tick_timeout, quiet=args.quiet, stride=args.stride,
                               recorder=args.recorder and not args.no_record)
    try:
        with open_session(options) as session:  # (closed whatever happens)
            code = CoordinatorProcess(analysis, config, session).run()
    except FormationError as err:  # (reported here, so that the verdict line still comes last)
        stderr_line(f"formation: error: {err}")
        code = err.exit_code
    if not args.no_verdict_line:
        print_verdict_line(out, keys.run_id)
    return code


def print_verdict_line(out: Path, run_id: str) -> None:
    """Print the ``real time not held: ...`` line of a real-time run of ``run_id`` whose
    ``summary.json`` in ``out`` says it did not hold (stderr; nothing otherwise)."""
    from coordinator.outputs import verdict_line

    line = verdict_line(out, run_id)
    if line is not None:
        stderr_line(line)


def _run_tls(args: argparse.Namespace) -> Any:
    """The TLS files of ``formation run --secure`` (None without TLS); UsageError when inconsistent."""
    if args.secure and args.connect:
        raise UsageError("--secure: the run's credentials are made for its own router; drop --connect")
    if not any((args.tls_ca, args.tls_certificate, args.tls_key)):
        return None
    if not args.secure:
        raise UsageError("--tls-ca/--tls-certificate/--tls-key: only with --secure")
    from transport.security import tls_from_flags

    return tls_from_flags(args.tls_ca, args.tls_certificate, args.tls_key)


def _ros2_domain(args: argparse.Namespace, record: bool) -> int | None:
    """The ROS domain of ``--ros2`` (None without it); UsageError when it cannot work."""
    import os

    if not args.ros2:
        if args.ros2_domain is not None:
            raise UsageError("--ros2-domain: only with --ros2")
        return None
    if not record:
        raise UsageError("--ros2: the bridge publishes the world truth sent to the recorder; drop --no-record")
    if args.secure:
        raise UsageError("--ros2: not with --secure (the run's access-control policy has no user for the bridge)")
    value = args.ros2_domain
    flag = "--ros2-domain"
    if value is None:
        env = os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"
        flag = "ROS_DOMAIN_ID"
        if not env.lstrip("-").isdigit():
            raise UsageError(f"ROS_DOMAIN_ID: expected a ROS domain id from 0 to 232, got {env!r}")
        value = int(env)
    if not 0 <= value <= 232:
        raise UsageError(f"{flag}: expected a ROS domain id from 0 to 232, got {value}")
    return int(value)


def cmd_run(args: argparse.Namespace) -> int:
    from coordinator.launcher import Launcher, check_port, new_run_id, spawn_live_viewer
    from formation.analysis import load_checked_spec
    from formation.outputs import prepare_out_dir
    from transport.processes import listening, router_ports
    from transport.security import run_neighbours
    from transport.session import check_endpoint, check_lease

    run_id = check_run_id(args.run_id) if args.run_id else new_run_id()
    if args.connect:
        check_endpoint(args.connect, "--connect")
    check_port(args.port)
    router_ports()  # (FORMATION_ROUTER_PORTS, where set, is checked before anything starts)
    check_lease(args.lease_ms)
    _positive(args.wait_agents, "--wait-agents")
    tls = _run_tls(args)
    ros2_domain = _ros2_domain(args, not args.no_record)
    require_recording(args)  # (the run's recorder needs Rerun)
    spec, _analysis = load_checked_spec(args.spec)  # every spec error before any process starts
    if args.port is not None and not args.connect and listening("127.0.0.1", args.port):
        raise RunError(f"--port: port {args.port} on 127.0.0.1 is already in use")
    out = prepare_out_dir(args.out)
    record = not args.no_record
    if args.spawn and not record:
        raise UsageError("--spawn: needs recording (drop --no-record)")
    if args.viewer is not None and not record:
        raise UsageError("--viewer: needs recording (drop --no-record)")
    if args.viewer is not None and args.spawn:
        raise UsageError("--viewer: give either --viewer URL or --spawn, not both")
    if args.router_in_coordinator and (args.connect or args.secure):
        raise UsageError("--router-in-coordinator: the run's own router is the coordinator; drop "
                         f"{'--connect' if args.connect else '--secure'}")
    import uuid

    live_url = spawn_live_viewer() if args.spawn else args.viewer
    launcher = Launcher(
        spec_path=str(Path(args.spec)), out_dir=out, run_id=run_id, mode=args.mode or spec.run.mode,
        connect=args.connect, port=args.port, record=record, recording_id=str(uuid.uuid4()) if record else None,
        quiet=args.quiet, wait_agents_s=args.wait_agents, lease_ms=args.lease_ms, agent_ids=spec.ids,
        live_url=live_url, secure=args.secure, tls=tls, router_in_coordinator=args.router_in_coordinator,
        neighbours=run_neighbours(_analysis.model) if args.secure else {}, ros2_domain=ros2_domain,
    )
    if launcher.mode == "realtime":
        from coordinator.launcher import overload_warning
        from coordinator.summary import cores

        router = not args.connect and not args.router_in_coordinator
        processes = len(spec.ids) + 1 + int(router) + int(record)  # agents, coordinator, router, recorder
        warning = overload_warning(processes, spec.run.dt, cores())
        if warning is not None:
            stderr_line(warning)
    from formation.trajectory_stream import salvage

    try:
        code = launcher.run()
    finally:  # every child is gone: a coordinator that did not finish (killed, or stopped) left
        salvage(out)  # trajectory.stream, whose rows (at most FLUSH_S behind) become trajectory.npz
    if record:
        load_recorder("salvage", "formation run")(out, "formation run")
    print_verdict_line(out, run_id)
    return code
