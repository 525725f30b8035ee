"""``formation compose``: print (or write) a docker-compose file for a spec."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

from formation.errors import UsageError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "compose", help="print a docker-compose file for a spec (router, coordinator, one container per agent)",
        description="Print a docker-compose file that runs SPEC as containers: a Zenoh router, the "
                    "coordinator and one service per agent, outputs in ./runs/<run id>/. Paths in the file "
                    "are relative to the directory of FILE (or to the current directory when printing); "
                    "run `docker compose up --build --abort-on-container-exit --exit-code-from coordinator` "
                    "next to it.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--out", metavar="FILE", default=None, help="write the compose file to FILE instead of stdout")
    p.add_argument("--image", metavar="NAME", default=None,
                   help="image tag of every service (default formation-emulator:latest)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="timing mode passed to the coordinator (default: the spec's run.mode)")
    p.add_argument("--run-id", metavar="ID", default=None,
                   help="run id of the stack (default compose-<spec name>); outputs go to ./runs/ID/")
    p.add_argument("--viewer", action="store_true",
                   help="let the coordinator and the agents stream live to the viewer service (start it first)")
    p.add_argument("--build-context", metavar="DIR", default=".",
                   help="directory holding the Dockerfile (default: the current directory)")
    p.set_defaults(handler=cmd_compose)


def _command_line(args: argparse.Namespace) -> str:
    """The command as shown in the file's header (only the options given)."""
    words = ["formation", "compose", args.spec]
    for flag, value in (("--image", args.image), ("--mode", args.mode), ("--run-id", args.run_id)):
        if value is not None:
            words += [flag, value]
    if args.viewer:
        words.append("--viewer")
    if args.build_context != ".":
        words += ["--build-context", args.build_context]
    return shlex.join(words)


def cmd_compose(args: argparse.Namespace) -> int:
    from deploy.compose import DEFAULT_IMAGE, ComposeOptions, check_run_id, compose_text, relative_to
    from formation.commands import load_and_analyse
    from formation.outputs import atomic_write_bytes

    if args.run_id is not None:
        check_run_id(args.run_id)
    if args.image is not None and (not args.image.strip() or any(c.isspace() for c in args.image)):
        raise UsageError(f"--image: expected an image name without spaces, got {args.image!r}")
    context = Path(args.build_context)
    if not context.is_dir():
        raise UsageError(f"--build-context: {args.build_context} is not a directory")
    spec, _ = load_and_analyse(args.spec)
    out = Path(args.out) if args.out is not None else None
    if out is not None and out.is_dir():
        raise UsageError(f"--out: {out} is a directory, expected a file name")
    if out is not None and not out.parent.is_dir():
        raise UsageError(f"--out: directory {out.parent} does not exist")
    base = out.parent if out is not None else Path.cwd()
    options = ComposeOptions(
        spec_path=relative_to(Path(args.spec), base),
        command=_command_line(args),
        build_context=relative_to(context, base),
        image=args.image if args.image is not None else DEFAULT_IMAGE,
        mode=args.mode,
        run_id=args.run_id,
        viewer=args.viewer,
    )
    text = compose_text(spec, options)
    if out is None:
        sys.stdout.write(text)
    else:
        atomic_write_bytes(out, text.encode())
    return 0
