"""``formation check`` and ``formation simulate`` (the core, no networking)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from formation.analysis import load_checked_spec
from formation.errors import UsageError
from formation.outputs import prepare_out_dir, write_spec_copy, write_summary, write_trajectory
from formation.plugins import robot_of


def register(sub: Any) -> None:
    p = sub.add_parser("check", help="validate a spec and print its rigidity/orientation/rate analysis",
                       description="Validate SPEC and print the analysis report. Exit 0 when the formation "
                                   "is well posed, 2 with a one-line error otherwise.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--json", action="store_true", help="print the analysis as JSON instead of text")
    p.set_defaults(handler=cmd_check)

    p = sub.add_parser("simulate", help="run the centralised reference simulator",
                       description="Run SPEC with the reference simulator (same discrete-time semantics as "
                                   "the distributed run) and write DIR/summary.json and DIR/trajectory.npz.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--ticks", type=int, default=None, help="override the number of ticks (default: duration/dt)")
    p.add_argument("--stride", type=int, default=1, metavar="N",
                   help="keep every N-th tick in trajectory.npz (default 1; the last state is always kept)")
    p.add_argument("--no-record", action="store_true",
                   help="do not write recording.rrd (without it, a missing rerun-sdk is an error, not a "
                        "silently missing recording)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")
    p.set_defaults(handler=cmd_simulate)


def register_info(sub: Any) -> None:
    """``formation info`` (registered last: a maintenance command, after the adapters' ones)."""
    p = sub.add_parser("info", help="what is installed: the version, where it runs from, the libraries",
                       description="Print the project's version, where its code is imported from (an editable "
                                   "checkout or an installed package), the Python and the versions of the "
                                   "libraries a run depends on. Every install runs the same pure-Python code.")
    p.add_argument("--json", action="store_true", help="as JSON")
    p.set_defaults(handler=cmd_info)
    # (`formation native` was the compiled hot path's command; it now says what `info` says)
    legacy = sub.add_parser("native", description="The compiled hot path was removed: every install runs "
                                                  "pure Python. Prints what `formation info` prints.")
    legacy.add_argument("action", nargs="?", choices=["status", "build"], default="status", help=argparse.SUPPRESS)
    legacy.set_defaults(handler=cmd_info, json=False)


def install_info() -> dict[str, Any]:
    """The version, the code's location (editable checkout or installed package), Python and libraries."""
    import platform
    from importlib.metadata import PackageNotFoundError, distribution, version
    from pathlib import Path

    import formation

    location = Path(formation.__file__).resolve().parent.parent
    try:
        direct = json.loads(distribution("formation-emulator").read_text("direct_url.json") or "{}")
    except (PackageNotFoundError, ValueError):
        direct = {}
    editable = bool(direct.get("dir_info", {}).get("editable", False))  # (PEP 610: pip and uv write it alike)
    libraries: dict[str, str | None] = {}
    for name in ("numpy", "scipy", "eclipse-zenoh", "rerun-sdk", "msgpack", "msgspec", "dask", "distributed"):
        try:
            libraries[name] = version(name)
        except PackageNotFoundError:
            libraries[name] = None
    return {"version": formation.__version__, "location": str(location),
            "install": "editable checkout" if editable else "installed package",
            "code": "pure Python", "python": platform.python_version(), "libraries": libraries}


def cmd_info(args: argparse.Namespace) -> int:
    info = install_info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"formation {info['version']} ({info['code']}), {info['install']} at {info['location']}")
    print(f"Python {info['python']}; " + ", ".join(f"{k} {v or 'missing'}" for k, v in info["libraries"].items()))
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from formation.analysis import format_report

    _, analysis = load_checked_spec(args.spec)
    if args.json:
        print(json.dumps(analysis.to_dict(), indent=2))
    else:
        print(format_report(analysis))
    return 0


def positive_int(value: int | None, flag: str) -> None:
    if value is not None and value < 1:
        raise UsageError(f"{flag}: expected an integer >= 1, got {value}")


def cmd_simulate(args: argparse.Namespace) -> int:
    positive_int(args.ticks, "--ticks")
    positive_int(args.stride, "--stride")
    spec, analysis = load_checked_spec(args.spec)
    from formation.extensions import load_recorder

    record = None if args.no_record else load_recorder("reference", "recording.rrd")  # before anything is written
    out = prepare_out_dir(args.out)
    from formation.api import simulate
    from formation.metrics import distance_errors
    from formation.progress import TickProgress

    model = analysis.model
    ticks = spec.run.ticks if args.ticks is None else args.ticks
    with TickProgress(ticks, enabled=not args.quiet, label=f"simulate {spec.name}") as bar:
        def progress(k: int, p: np.ndarray) -> None:
            bar.update(k, float(np.max(np.abs(distance_errors(model, p)))))

        result = simulate(spec, ticks=ticks, stride=args.stride, progress=progress,
                          progress_every=max(1, ticks // 200), analysis=analysis)
    traj, summary = result.trajectory, result.summary
    summary["spec_path"] = str(Path(args.spec).resolve())
    write_spec_copy(out, args.spec)
    write_trajectory(out, traj.t, traj.p, model.ids, robot_of(spec).state_outputs(traj.state))
    if record is not None:
        record(spec, analysis, traj, out)
    write_summary(out, summary)
    if not args.quiet:
        print_summary(summary, out)
    return 0


def print_summary(summary: Mapping[str, Any], out: Path) -> None:
    rows = [
        ("backend", summary["backend"]),
        ("ticks", f"{summary['ticks']}  ({summary['ticks_per_s'] or 0:.0f} ticks/s)"),
        ("converged", summary["converged"]),
        ("max distance error", f"{summary['max_distance_error']:.3e} m"),
        ("orientation error", ", ".join(f"{x:.3e} deg" for x in summary["orientation_error_deg"]) or "-"),
        ("centroid", f"{np.round(summary['centroid_initial'], 9).tolist()} -> "
                     f"{np.round(summary['centroid_final'], 9).tolist()}"),
        ("rate predicted", f"{summary['predicted_rate_discrete']:.6g} 1/s "
                           f"(continuous {summary['predicted_rate']:.6g})"),
        ("rate measured", "-" if summary["measured_rate"] is None else f"{summary['measured_rate']:.6g} 1/s"),
        ("outputs", str(out)),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}", file=sys.stdout)

