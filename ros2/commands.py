"""``formation bag RUN_DIR --out FILE.mcap`` (a run as a ROS 2 bag) and ``formation ros2`` (the live
bridge to ROS 2 over rmw_zenoh); docs/ros2.md."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from formation.errors import UsageError

#: How much the bridge lowers its CPU priority by default (``--nice``): like the recorder, it is
#: not on the run's critical path.
BRIDGE_NICE = 10


def _add_ros_flags(p: argparse.ArgumentParser) -> None:
    from ros2.messages import DEFAULT_PREFIX

    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="thin the instants to at most HZ per simulated second (default: every tick)")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, metavar="NAME",
                   help=f"absolute ROS 2 name the formation's topics go under (default {DEFAULT_PREFIX}; /tf and "
                        "/clock are fixed)")


def _check_ros_flags(args: argparse.Namespace) -> None:
    from ros2.rmw import check_name

    if args.rate is not None and not args.rate > 0:
        raise UsageError(f"--rate: expected a number of Hz > 0, got {args.rate:g}")
    check_name(args.prefix, "--prefix")


def register(sub: Any) -> None:
    from transport.flags import add_session_flags

    p = sub.add_parser(
        "bag", help="write a finished run as a ROS 2 bag (MCAP, CDR, ROS 2 Jazzy messages)",
        description="Read RUN_DIR/trajectory.npz and the run's spec and write FILE.mcap, a rosbag2 in MCAP storage "
                    "with CDR messages: PREFIX/agent_<id>/pose (PoseStamped), PREFIX/agent_<id>/cmd (TwistStamped, "
                    "the world velocity applied), /tf (world -> agent_<id>), PREFIX/edges (MarkerArray) and "
                    "PREFIX/errors (Float64MultiArray, the distance error per edge), stamped with the simulated "
                    "time from 0. `ros2 bag play FILE.mcap`, rviz2 or Foxglove read it.",
        epilog="docs/ros2.md")
    p.add_argument("dir", metavar="RUN_DIR", help="output directory of formation run/simulate")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="the bag file to write (replaced if it exists)")
    p.add_argument("--spec", metavar="SPEC", default=None,
                   help="the run's spec file (default: RUN_DIR/spec.toml, else summary.json's spec_path)")
    _add_ros_flags(p)
    p.set_defaults(handler=cmd_bag)

    p = sub.add_parser(
        "ros2", help="publish a running formation to ROS 2 over Zenoh, as rmw_zenoh does",
        description="Join run --run-id as the recorder does (its world truth) and publish the topics of "
                    "`formation bag` plus /clock the way rmw_zenoh publishes them (key <domain>/<topic>/<type>/"
                    "RIHS01_<hash>, liveliness tokens under @ros2_lv for the node and each publisher, the 33-byte "
                    "attachment, CDR): `ros2 topic list` on a ROS 2 host whose rmw_zenoh reaches the same router "
                    "sees them. The world truth flows only while the run has a recorder (formation run records by "
                    "default). Exits 0 when the run's coordinator is gone, 4 when none shows up within "
                    "--wait-coordinator.",
        epilog="formation run --ros2 starts one itself; docs/ros2.md.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml) of the run")
    add_session_flags(p)
    p.add_argument("--domain", type=int, default=None, metavar="N",
                   help="ROS domain id 0-232 (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--node", default="formation_bridge", metavar="NAME",
                   help="ROS node name (default formation_bridge)")
    _add_ros_flags(p)
    p.add_argument("--wait-coordinator", type=float, default=60.0, metavar="SECONDS",
                   help="exit 4 if no coordinator of the run shows up within this long (default 60)")
    p.add_argument("--nice", type=int, default=BRIDGE_NICE, metavar="N",
                   help=f"lower this process's CPU priority by N (0-19, default {BRIDGE_NICE})")
    p.set_defaults(handler=cmd_ros2)


def cmd_bag(args: argparse.Namespace) -> int:
    _check_ros_flags(args)
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise UsageError(f"--out: expected a file name ending in .mcap, got {args.out!r}")
    from formation.run_files import load_run
    from ros2.bag import write_bag

    run = load_run(args.dir, args.spec, summary_required=False)
    report = write_bag(run, out, args.rate, args.prefix)
    print(f"wrote {report.path} ({report.instants} instants, {sum(report.messages.values())} messages on "
          f"{len(report.messages)} topics)")
    return 0


def _domain(value: int | None) -> int:
    from ros2.rmw import check_domain

    if value is not None:
        return check_domain(value)
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    try:
        return check_domain(int(env), "ROS_DOMAIN_ID")
    except ValueError:
        raise UsageError(f"ROS_DOMAIN_ID: expected a ROS domain id from 0 to 232, got {env!r}") from None


def cmd_ros2(args: argparse.Namespace) -> int:
    from formation.analysis import load_checked_spec
    from ros2.rmw import check_name
    from transport.flags import secure_options
    from transport.keys import KeySpace, check_run_id
    from transport.session import client_options

    _check_ros_flags(args)
    domain = _domain(args.domain)
    check_name("/" + args.node, "--node")
    if "/" in args.node:
        raise UsageError(f"--node: expected a node name without '/', got {args.node!r}")
    if not args.wait_coordinator > 0:
        raise UsageError(f"--wait-coordinator: expected a number > 0, got {args.wait_coordinator:g}")
    if not 0 <= args.nice <= 19:
        raise UsageError(f"--nice: expected an integer from 0 to 19, got {args.nice}")
    keys = KeySpace(check_run_id(args.run_id))
    options = secure_options(client_options(args.connect, args.listen, args.lease_ms, args.connect_timeout), args)
    _spec, analysis = load_checked_spec(args.spec)
    if args.nice:
        os.nice(args.nice)
    from ros2.bridge import BridgeConfig, run_bridge

    config = BridgeConfig(keys=keys, domain=domain, prefix=args.prefix, node=args.node, rate_hz=args.rate,
                          wait_coordinator_s=args.wait_coordinator)
    return run_bridge(analysis.model, config, options)
