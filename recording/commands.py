"""``formation recorder`` (the run's recording process), ``formation view DIR`` (open the recording in a
viewer) and ``formation plot DIR`` (paper-style PNGs)."""

from __future__ import annotations

import argparse
import os
import signal
from pathlib import Path
from typing import Any

from formation.errors import UsageError, raise_terminated, stderr_line
from formation.outputs import SPEC_COPY
from formation.run_files import load_run, run_dir

RECORDING = "recording.rrd"
#: How much the recorder lowers its CPU priority by default (``--nice``): it is not on the run's critical path.
RECORDER_NICE = 10


def register(sub: Any) -> None:
    from transport.flags import add_session_flags

    p = sub.add_parser(
        "recorder", help="record a distributed run into DIR/recording.rrd (the run's only Rerun writer)",
        description="Subscribe to the world truth, every agent's telemetry and the events of run --run-id and "
                    "write DIR/recording.rrd (world truth, each agent's own view, the series, the log, the default "
                    "layout); optionally stream it to a live viewer. Start it before the coordinator, which waits "
                    "for it when started with --recorder and lets it finish the file before reporting completion "
                    "(summary.json, \"recording\"). Exits 0 once the file is complete, 4 when the coordinator "
                    "disappears (the file keeps what was written) or none shows up within --wait-coordinator.",
        epilog="formation run starts one itself; docs/recording.md.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    add_session_flags(p)
    p.add_argument("--recording-id", metavar="ID",
                   help="Rerun recording id (default: derived from --run-id, formation-<run-id>)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--viewer", metavar="URL",
                      help="also stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    live.add_argument("--spawn", action="store_true", help="also open a native live viewer and stream to it")
    p.add_argument("--wait-coordinator", type=float, default=60.0, metavar="SECONDS",
                   help="exit 4 if no coordinator of the run shows up within this long (default 60)")
    p.add_argument("--nice", type=int, default=RECORDER_NICE, metavar="N",
                   help=f"lower this process's CPU priority by N (0-19, default {RECORDER_NICE}): on a host shared "
                        "with the run, the recorder takes the CPU its agents and coordinator leave; it writes "
                        "behind the run and catches up before the run reports completion")
    p.set_defaults(handler=cmd_recorder)

    p = sub.add_parser("view", help="open a run's recording in the Rerun viewer",
                       description="Open DIR/recording.rrd (with its later segments, if a long run wrote some) "
                                   "with its default layout: in the native viewer, or with "
                                   "--web served to a browser on loopback (prints the URL; Ctrl-C stops it).")
    p.add_argument("dir", metavar="DIR", help="output directory of formation run/simulate")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT", help="web viewer HTTP port (default 9090)")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT",
                   help="port the recording is served on to the web viewer (default 9876)")
    p.set_defaults(handler=cmd_view)

    p = sub.add_parser("plot", help="write paper-style figures of a run (PNG)",
                       description="Read DIR/summary.json and DIR/trajectory.npz and write trajectories.png and "
                                   "errors.png (log-scale errors with the predicted rate) to FIGDIR.")
    p.add_argument("dir", metavar="DIR", help="output directory of formation run/simulate")
    p.add_argument("--out", metavar="FIGDIR", default=None, help="where to write the figures (default DIR/figures)")
    p.add_argument("--spec", metavar="SPEC", default=None,
                   help=f"the run's spec file (default: DIR/{SPEC_COPY}, else summary.json's spec_path)")
    p.set_defaults(handler=cmd_plot)


def cmd_recorder(args: argparse.Namespace) -> int:
    from formation.analysis import load_checked_spec
    from formation.outputs import prepare_out_dir
    from transport.flags import require_recording, secure_options
    from transport.keys import KeySpace, check_run_id
    from transport.session import client_options

    if not args.wait_coordinator > 0:
        raise UsageError(f"--wait-coordinator: expected a number > 0, got {args.wait_coordinator:g}")
    if not 0 <= args.nice <= 19:
        raise UsageError(f"--nice: expected an integer from 0 to 19, got {args.nice}")
    keys = KeySpace(check_run_id(args.run_id))
    options = secure_options(client_options(args.connect, args.listen, args.lease_ms, args.connect_timeout), args)
    require_recording(args)  # (it has nothing else to do: a missing rerun is exit 2 before any session)
    _spec, analysis = load_checked_spec(args.spec)
    out = prepare_out_dir(args.out)
    if args.nice:
        os.nice(args.nice)  # (only ever lowers the priority: no privilege needed, nothing to undo)
    from recording.service import RecorderConfig, run_recorder

    live_url = args.viewer
    if args.spawn:
        from recording.viewer import spawn_live_viewer
        from transport.processes import free_port

        _proc, live_url = spawn_live_viewer(free_port())
    config = RecorderConfig(keys=keys, out_dir=out, recording_id=args.recording_id or f"formation-{args.run_id}",
                            live_url=live_url, wait_coordinator_s=args.wait_coordinator)
    return run_recorder(analysis, config, options)


def _port(value: int, flag: str) -> None:
    if not 1 <= value <= 65535:
        raise UsageError(f"{flag}: expected a port in 1..65535, got {value}")


def cmd_view(args: argparse.Namespace) -> int:
    out = run_dir(args.dir)
    rrd = out / RECORDING
    if not rrd.is_file():
        raise UsageError(f"{args.dir}: no {RECORDING} (was the run made with --no-record?)")
    from recording.verify import salvage_if_unfinished
    from recording.viewer import run_native, serve_web

    salvage_if_unfinished(out, "formation view")
    from formation.trajectory_stream import salvage

    salvage(out)  # (a coordinator started by hand that died left trajectory.stream: now trajectory.npz)
    from recording.segments import segments_of

    rrds = segments_of(rrd)  # (a long run's recording is in segments: one recording)

    if not args.web:
        return run_native(rrds)
    _port(args.web_port, "--web-port")
    _port(args.grpc_port, "--grpc-port")
    if args.web_port == args.grpc_port:
        raise UsageError(f"--web-port and --grpc-port must differ, both are {args.web_port}")
    previous = signal.signal(signal.SIGTERM, raise_terminated)  # SIGTERM stops the server like Ctrl-C (exit 143)
    try:
        with serve_web(rrds, args.web_port, args.grpc_port) as viewer:
            print(viewer.url, flush=True)
            stderr_line("serving on 127.0.0.1; press Ctrl-C to stop")
            viewer.proc.wait()
            if viewer.proc.returncode not in (0, None):
                from formation.errors import RunError

                raise RunError(f"rerun --serve-web exited with code {viewer.proc.returncode}")
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    run = load_run(args.dir, args.spec)
    from recording.figures import write_figures

    target = Path(args.out) if args.out is not None else Path(args.dir) / "figures"
    if target.exists() and not target.is_dir():
        raise UsageError(f"--out: {target} exists and is not a directory")
    for path in write_figures(run, target):
        print(path)
    return 0
