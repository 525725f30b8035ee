"""``formation view DIR`` (open the recording in a viewer) and ``formation plot DIR`` (paper-style PNGs)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import zipfile
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from formation.errors import UsageError
from formation.outputs import SPEC_COPY

RECORDING = "recording.rrd"


def register(sub: Any) -> None:
    p = sub.add_parser("view", help="open a run's recording in the Rerun viewer",
                       description="Open DIR/recording.rrd with its default layout: in the native viewer, or with "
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


def _port(value: int, flag: str) -> None:
    if not 1 <= value <= 65535:
        raise UsageError(f"{flag}: expected a port in 1..65535, got {value}")


def _run_dir(path: str) -> Path:
    d = Path(path)
    if not d.is_dir():
        raise UsageError(f"{path}: no such directory (expected the --out DIR of formation run/simulate)")
    return d


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def cmd_view(args: argparse.Namespace) -> int:
    out = _run_dir(args.dir)
    rrd = out / RECORDING
    if not rrd.is_file():
        raise UsageError(f"{args.dir}: no {RECORDING} (was the run made with --no-record?)")
    from recording.viewer import run_native, serve_web

    if not args.web:
        return run_native(rrd)
    _port(args.web_port, "--web-port")
    _port(args.grpc_port, "--grpc-port")
    if args.web_port == args.grpc_port:
        raise UsageError(f"--web-port and --grpc-port must differ, both are {args.web_port}")
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM stops the server like Ctrl-C
    try:
        with serve_web(rrd, args.web_port, args.grpc_port) as viewer:
            print(viewer.url, flush=True)
            print("serving on 127.0.0.1; press Ctrl-C to stop", file=sys.stderr, flush=True)
            viewer.proc.wait()
            if viewer.proc.returncode not in (0, None):
                from formation.errors import RunError

                raise RunError(f"rerun --serve-web exited with code {viewer.proc.returncode}")
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def find_spec(out: Path, summary: dict[str, Any], given: str | None) -> Path:
    """The spec of the run in ``out``: ``given``, else ``out/spec.toml``, else ``summary['spec_path']``."""
    if given is not None:
        return Path(given)
    if (out / SPEC_COPY).is_file():
        return out / SPEC_COPY
    recorded = summary.get("spec_path")
    if isinstance(recorded, str):
        p = Path(recorded)
        return p if p.is_absolute() else out / p
    raise UsageError(f"{out}: cannot find the run's spec (no {SPEC_COPY} and summary.json has no spec_path); "
                     "pass --spec SPEC")


def load_run(path: str, spec_path: str | None = None) -> Any:
    """Read a run directory into a :class:`recording.figures.Run` (one-line errors on bad input)."""
    from formation.model import compile_model
    from formation.outputs import SUMMARY, TRAJECTORY
    from formation.spec import load_spec
    from recording.figures import Run

    out = _run_dir(path)
    try:
        summary: dict[str, Any] = json.loads((out / SUMMARY).read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no {SUMMARY} (expected the --out DIR of formation run/simulate)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UsageError(f"{out / SUMMARY}: not valid JSON ({err})") from None
    try:
        with np.load(out / TRAJECTORY) as data:
            t, p, ids = np.asarray(data["t"], float), np.asarray(data["p"], float), np.asarray(data["ids"])
    except FileNotFoundError:
        raise UsageError(f"{path}: no {TRAJECTORY}") from None
    except (KeyError, ValueError, OSError, zipfile.BadZipFile) as err:
        raise UsageError(f"{out / TRAJECTORY}: unreadable ({err})") from None
    spec_file = find_spec(out, summary, spec_path)
    model = compile_model(load_spec(spec_file))
    spec = model.spec
    if [int(i) for i in ids] != [int(i) for i in model.ids] or p.ndim != 3 or p.shape[1:] != (model.n, model.d):
        raise UsageError(f"--spec: {spec_file} (agents {list(spec.ids)}, {spec.dimension}-D) does not match the run "
                         f"in {path} (agents {[int(i) for i in ids]}, positions {tuple(p.shape)})")
    if t.shape != (p.shape[0],):
        raise UsageError(f"{out / TRAJECTORY}: t has shape {t.shape}, expected ({p.shape[0]},)")
    return Run(t=t, p=p, summary=summary, model=model)


def cmd_plot(args: argparse.Namespace) -> int:
    run = load_run(args.dir, args.spec)
    from recording.figures import write_figures

    target = Path(args.out) if args.out is not None else Path(args.dir) / "figures"
    if target.exists() and not target.is_dir():
        raise UsageError(f"--out: {target} exists and is not a directory")
    for path in write_figures(run, target):
        print(path)
    return 0
