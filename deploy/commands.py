"""``formation compose``: print (or write) a docker-compose file for a spec; ``formation secrets``:
write one run's credentials and access-control policy (the compose file's secure profile)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

from formation.errors import UsageError
from formation.spec import MODES
from transport.flags import add_router_tls_flags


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
    p.add_argument("--mode", choices=MODES, default=None,
                   help="timing mode passed to the coordinator (default: the spec's run.mode)")
    p.add_argument("--run-id", metavar="ID", default=None,
                   help="run id of the stack (default compose-<spec name>); outputs go to ./runs/ID/")
    p.add_argument("--viewer", action="store_true",
                   help="let the coordinator and the agents stream live to the viewer service (start it first)")
    p.add_argument("--build-context", metavar="DIR", default=".",
                   help="directory holding the Dockerfile (default: the current directory)")
    p.add_argument("--secure", action="store_true",
                   help="the secure profile: a one-shot `secrets` service writes fresh credentials and the router's "
                        "access-control policy to ./secrets/<run id>/ at every `up`; every other service mounts only "
                        "its own part, read-only, and logs in with it (see docs/deployment.md)")
    p.add_argument("--tls-dir", metavar="DIR", default=None,
                   help="with --secure: TLS links; DIR holds ca.pem, router.pem (valid for the host name "
                        "\"router\") and router-key.pem, mounted into the secrets service only")
    p.add_argument("--ros2", action="store_true",
                   help="add a `ros2` service: `formation ros2`, the live bridge that publishes the run to ROS 2 over "
                        "rmw_zenoh on the stack's router (see docs/ros2.md)")
    p.add_argument("--ros2-domain", type=int, default=0, metavar="N",
                   help="with --ros2: the ROS domain id 0-232 (default 0)")
    p.set_defaults(handler=cmd_compose)

    p = sub.add_parser(
        "secrets", help="write fresh credentials and the router's access-control policy for one run of a spec",
        description="Write the secrets of one run of SPEC (run id ID) to DIR, replacing any previous set there as "
                    "a whole (written next to it, then renamed into place; the hidden leftovers of a replacement that "
                    "was killed halfway are removed): a fresh random password per process, "
                    "the router's user/password dictionary and its access-control policy, in which each agent may "
                    "publish only on its own keys and query only its neighbours, and only the coordinator may "
                    "publish the truth feed and receive commands. One subdirectory per process, so that each "
                    "container can mount only its own: DIR/router/security.json (for formation router "
                    "--security-config; the paths in it are relative to its directory), DIR/coordinator/"
                    "credentials.json and DIR/agent-<id>/credentials.json (for --credentials); with TLS, "
                    "DIR/<process>/ca.pem (for --tls-ca) and the router's certificate and key in DIR/router/. "
                    "Directories 0700, files 0600. The `secrets` service of `formation compose --secure` runs it.")
    p.add_argument("spec", metavar="SPEC", help="formation spec file (.toml)")
    p.add_argument("--run-id", required=True, metavar="ID",
                   help="run id of the deployment (the coordinator's and the agents' --run-id): the policy covers "
                        "the keys formation/ID/... only")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="directory to write (its parent must exist); an existing DIR must hold secrets written by "
                        "this command (or nothing but empty directories)")
    add_router_tls_flags(p, "TLS links: ")
    p.set_defaults(handler=cmd_secrets)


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
    if args.secure:
        words.append("--secure")
    if args.tls_dir is not None:
        words += ["--tls-dir", args.tls_dir]
    if args.ros2:
        words.append("--ros2")
    if args.ros2_domain != 0:
        words += ["--ros2-domain", str(args.ros2_domain)]
    return shlex.join(words)


def _tls_dir(args: argparse.Namespace) -> Path | None:
    """``--tls-dir``: a directory holding the three PEM files (checked now, not when the stack starts)."""
    from deploy.compose import TLS_DIR_FILES

    if args.tls_dir is None:
        return None
    if not args.secure:
        raise UsageError("--tls-dir: only with --secure")
    tls_dir = Path(args.tls_dir)
    if not tls_dir.is_dir():
        raise UsageError(f"--tls-dir: {args.tls_dir} is not a directory")
    for name in TLS_DIR_FILES:
        if not (tls_dir / name).is_file():
            raise UsageError(f"--tls-dir: {args.tls_dir} has no {name} (expected {', '.join(TLS_DIR_FILES)})")
    return tls_dir


def cmd_compose(args: argparse.Namespace) -> int:
    from deploy.compose import DEFAULT_IMAGE, ComposeOptions, check_run_id, compose_text, relative_to
    from formation.analysis import load_checked_spec
    from formation.outputs import atomic_write_bytes

    if args.run_id is not None:
        check_run_id(args.run_id)
    if args.image is not None and (not args.image.strip() or any(c.isspace() for c in args.image)):
        raise UsageError(f"--image: expected an image name without spaces, got {args.image!r}")
    context = Path(args.build_context)
    if not context.is_dir():
        raise UsageError(f"--build-context: {args.build_context} is not a directory")
    tls_dir = _tls_dir(args)
    if args.ros2_domain != 0 and not args.ros2:
        raise UsageError("--ros2-domain: only with --ros2")
    if args.ros2 and args.secure:
        raise UsageError("--ros2: not with --secure (the access-control policy has no user for the bridge)")
    if not 0 <= args.ros2_domain <= 232:
        raise UsageError(f"--ros2-domain: expected a ROS domain id from 0 to 232, got {args.ros2_domain}")
    spec, _ = load_checked_spec(args.spec)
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
        secure=args.secure,
        tls_dir=relative_to(tls_dir, base) if tls_dir is not None else None,
        file_name=_file_name(out, args.secure),
        ros2_domain=args.ros2_domain if args.ros2 else None,
    )
    text = compose_text(spec, options)
    if out is None:
        sys.stdout.write(text)
    else:
        atomic_write_bytes(out, text.encode())
    return 0


def _file_name(out: Path | None, secure: bool) -> str | None:
    """The file name the header's usage lines pass to ``docker compose -f`` (None: Compose's default)."""
    from deploy.compose import SECURE_FILE

    name = out.name if out is not None else (SECURE_FILE if secure else None)
    return None if name == "docker-compose.yml" else name


def cmd_secrets(args: argparse.Namespace) -> int:
    from formation.analysis import load_checked_spec
    from transport.keys import KeySpace, check_run_id
    from transport.security import replace_run_security, run_neighbours, tls_from_flags

    keys = KeySpace(check_run_id(args.run_id))
    tls = tls_from_flags(args.tls_ca, args.tls_certificate, args.tls_key)
    _spec, analysis = load_checked_spec(args.spec)
    written = replace_run_security(Path(args.out), keys, run_neighbours(analysis.model), tls)
    processes = ", ".join(p.name for p in sorted(written.directory.iterdir()) if p.is_dir())
    print(f"formation secrets: run {keys.run_id}: fresh secrets for {processes} in {written.directory}"
          f"{' (TLS)' if written.tls else ''}")
    return 0
