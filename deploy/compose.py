"""docker-compose files for a formation spec: a Zenoh router, a coordinator and one container per agent.

:func:`compose_text` turns a validated spec into the text of a compose file. The text is a pure
function of its inputs (no clock, no environment, no dict-order surprises), so the checked-in
``docker-compose.yml`` can be compared byte for byte with ``formation compose specs/rectangle_2d.toml``.

The YAML is written by hand in a deliberately small subset: block mappings, one-line flow
sequences, and every string scalar double-quoted with JSON escapes (a JSON string is a valid YAML
double-quoted scalar), so no value can be misread as a number, a boolean or a comment.

Layout of the generated stack (container paths):

- ``router``: ``formation router --listen tcp/0.0.0.0:7447``; the other services reach it as
  ``tcp/router:7447`` on the compose network. No port is published on the host by default.
- ``recorder``: ``formation recorder /specs/<spec file> --out /runs/<run id> ...``: the run's
  only Rerun writer; it records the world truth and every agent's telemetry into
  ``recording.rrd`` in the mounted ``./runs`` directory.
- ``coordinator``: ``formation coordinator /specs/<spec file> --out /runs/<run id> --recorder ...``;
  it waits for the recorder and the agents, writes ``summary.json`` and ``trajectory.npz`` once
  the recorder has finished the recording, and its exit ends the stack
  (``docker compose up --abort-on-container-exit --exit-code-from coordinator``).
- ``agent-<id>``: ``formation agent /specs/<spec file> --id <id> ...``, one container per agent
  (it writes nothing: its own view travels to the recorder as telemetry).
- ``ros2`` (with ``--ros2``): ``formation ros2 /specs/<spec file> --domain N ...``, the live bridge
  that publishes the run to ROS 2 the way rmw_zenoh does (docs/ros2.md).
- ``viewer`` (profile ``viewer``, not started by default): a Rerun web viewer and gRPC proxy.

The secure profile (``formation compose --secure``) adds a one-shot ``secrets`` service that runs
``formation secrets`` into the host's ``./secrets/<run id>/`` (mounted at ``/secrets``) at every
``up``: fresh passwords and the router's access-control policy, one subdirectory per process.
Every other service waits for it to complete successfully (``depends_on`` condition
``service_completed_successfully``), mounts only its own subdirectory read-only at the same
container path (``/secrets/<run id>/<process>``) and logs in with it (``--security-config`` for
the router, ``--credentials`` for the others). ``attach: false`` keeps the one-shot's exit from
ending a ``docker compose up --abort-on-container-exit`` (Compose watches the services it attaches
to). The secrets stay out of ``./runs``, which every service mounts. With ``--tls-dir DIR``, the
``secrets`` service alone mounts DIR (``ca.pem``, ``router.pem``, ``router-key.pem``) and copies
each file where it is used (the router's key into the router's directory only); the links are
``tls/``, so the router's certificate must be valid for the host name ``router``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from formation.errors import UsageError
from formation.spec import FormationSpec, Mode
from transport.security import (
    CA_FILE,
    COORDINATOR_USER,
    CREDENTIALS_FILE,
    RECORDER_USER,
    ROUTER_CERTIFICATE_FILE,
    ROUTER_CONFIG_FILE,
    ROUTER_DIR,
    ROUTER_KEY_FILE,
    TLS_FLAGS,
    agent_user,
)

#: Image tag used by every service (built from the project's Dockerfile).
DEFAULT_IMAGE = "formation-emulator:latest"
#: Service name (and so host name on the compose network) of the Zenoh router.
ROUTER_SERVICE = "router"
#: Service name of the coordinator.
COORDINATOR_SERVICE = "coordinator"
#: Service name of the recorder.
RECORDER_SERVICE = "recorder"
#: Service name of the live ROS 2 bridge (``formation compose --ros2``).
ROS2_SERVICE = "ros2"
#: TCP port the router listens on inside its container (Zenoh's default).
ROUTER_PORT = 7447
#: Container directory the host's ``./runs`` is mounted on.
RUNS_MOUNT = "/runs"
#: Host directory (relative to the compose file) mounted on :data:`RUNS_MOUNT`.
RUNS_HOST_DIR = "./runs"
#: Container directory the spec file is mounted in (read-only).
SPEC_MOUNT = "/specs"
#: Seconds the coordinator waits for every agent to come up (containers start slowly).
WAIT_AGENTS_S = 120
#: Service name of the optional Rerun viewer.
VIEWER_SERVICE = "viewer"
#: Ports of the optional Rerun viewer: gRPC proxy the SDK streams to, and the web viewer.
VIEWER_GRPC_PORT = 9876
VIEWER_WEB_PORT = 9090
#: Where the recorder streams to with ``formation compose --viewer``.
VIEWER_URL = f"rerun+http://{VIEWER_SERVICE}:{VIEWER_GRPC_PORT}/proxy"

#: Service name of the secure profile's one-shot that writes the run's secrets.
SECRETS_SERVICE = "secrets"
#: Host directory (relative to the compose file) of the secure profile's secrets, one subdirectory per run id.
SECRETS_HOST_DIR = "./secrets"
#: Container directory :data:`SECRETS_HOST_DIR` is mounted on (the ``secrets`` service mounts all of
#: it; every other service only its own ``<run id>/<process>`` subdirectory, at the same path).
SECRETS_MOUNT = "/secrets"
#: Container directory of ``--tls-dir`` (mounted into the ``secrets`` service only).
TLS_MOUNT = "/tls"
#: The PEM files ``--tls-dir`` must hold, in the order of :data:`transport.security.TLS_FLAGS`.
TLS_DIR_FILES = (CA_FILE, ROUTER_CERTIFICATE_FILE, ROUTER_KEY_FILE)
#: Name of the checked-in secure compose file (``formation compose specs/rectangle_2d.toml --secure``).
SECURE_FILE = "docker-compose.secure.yml"

_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


def agent_service(agent_id: int) -> str:
    """Service (container host) name of agent ``agent_id``, e.g. ``agent-3``."""
    return f"agent-{agent_id}"


def default_run_id(spec: FormationSpec) -> str:
    """The fixed run id written into a spec's compose file: ``compose-<slug of spec.name>``."""
    slug = re.sub(r"[^a-z0-9]+", "-", spec.name.lower()).strip("-")[:48].strip("-")
    return f"compose-{slug or 'run'}"


def check_run_id(run_id: str) -> str:
    """Return ``run_id`` if it is usable as a Zenoh key chunk and a directory name, else raise UsageError."""
    if not _RUN_ID.match(run_id):
        raise UsageError(f"--run-id: expected 1-64 characters from [A-Za-z0-9_-] starting with a letter or digit, "
                         f"got {run_id!r}")
    return run_id


@dataclass(frozen=True)
class ComposeOptions:
    """Everything besides the spec that the compose text depends on.

    ``spec_path`` is the spec file as seen from the compose file's directory (a relative path
    such as ``./specs/rectangle_2d.toml``, or an absolute one); ``build_context`` likewise for
    the directory holding the Dockerfile. ``command`` is the command line shown in the header.
    ``viewer``: the recorder also streams the recording to the ``viewer`` service (which must
    then be started first). ``secure``: the secure profile; ``tls_dir`` (with
    it) the directory of the PEM files as seen from the compose file's directory. ``file_name``:
    the compose file's name in the usage lines of the header (None: Compose's default file).
    ``ros2_domain``: add the ``ros2`` service (the live ROS 2 bridge) on that ROS domain (None: none).
    """

    spec_path: str
    command: str
    build_context: str = "."
    image: str = DEFAULT_IMAGE
    mode: Mode | None = None
    run_id: str | None = None
    viewer: bool = False
    secure: bool = False
    tls_dir: str | None = None
    file_name: str | None = None
    ros2_domain: int | None = None


def relative_to(path: Path, base: Path) -> str:
    """``path`` as a POSIX string relative to directory ``base`` (``./x``, ``../x``); absolute if impossible."""
    try:
        rel = os.path.relpath(path.resolve(), base.resolve())
    except ValueError:  # different drives (Windows)
        return path.resolve().as_posix()
    rel_posix = PurePosixPath(*Path(rel).parts).as_posix()
    if rel_posix == ".":
        return "."
    return rel_posix if rel_posix.startswith("../") or rel_posix == ".." else f"./{rel_posix}"


# --------------------------------------------------------------------------- YAML subset


def _q(value: str) -> str:
    """A double-quoted YAML scalar (JSON string syntax, ASCII only)."""
    return json.dumps(value, ensure_ascii=True)


def _flow(items: Sequence[str]) -> str:
    """A one-line YAML flow sequence of quoted strings."""
    return "[" + ", ".join(_q(x) for x in items) + "]"


def _comment(text: str) -> str:
    """Text made safe for a ``#`` comment line (no line breaks or control characters)."""
    return "".join(ch if ch.isprintable() else " " for ch in text)


# --------------------------------------------------------------------------- services


@dataclass(frozen=True)
class StackSecurity:
    """The secure profile's part of the service commands and mounts (run ``run_id``)."""

    run_id: str
    tls: bool = False

    @property
    def protocol(self) -> str:
        return "tls" if self.tls else "tcp"

    def process_dir(self, process: str) -> str:
        """Container path of one process's secrets (``router``, ``coordinator``, ``agent-3``)."""
        return f"{SECRETS_MOUNT}/{self.run_id}/{process}"

    def volume(self, process: str) -> str:
        """The read-only bind mount of that process's secrets, and nothing else."""
        return f"{SECRETS_HOST_DIR}/{self.run_id}/{process}:{self.process_dir(process)}:ro"

    def router_args(self) -> list[str]:
        return ["--security-config", f"{self.process_dir(ROUTER_DIR)}/{ROUTER_CONFIG_FILE}"]

    def login_args(self, user: str) -> list[str]:
        args = ["--credentials", f"{self.process_dir(user)}/{CREDENTIALS_FILE}"]
        return args + (["--tls-ca", f"{self.process_dir(user)}/{CA_FILE}"] if self.tls else [])

    def secrets_command(self, spec_file: str) -> list[str]:
        """Arguments of the one-shot ``secrets`` service."""
        args = ["secrets", spec_file, "--run-id", self.run_id, "--out", f"{SECRETS_MOUNT}/{self.run_id}"]
        if self.tls:
            for flag, name in zip(TLS_FLAGS, TLS_DIR_FILES, strict=True):
                args += [flag, f"{TLS_MOUNT}/{name}"]
        return args


def _router_endpoint(security: StackSecurity | None) -> str:
    return f"{security.protocol if security else 'tcp'}/{ROUTER_SERVICE}:{ROUTER_PORT}"


def router_command(security: StackSecurity | None = None) -> list[str]:
    """Arguments (after the ``formation`` entrypoint) of the router service."""
    protocol = security.protocol if security else "tcp"
    return ["router", "--listen", f"{protocol}/0.0.0.0:{ROUTER_PORT}", *(security.router_args() if security else [])]


def coordinator_command(spec_file: str, run_id: str, mode: Mode | None,
                        security: StackSecurity | None = None) -> list[str]:
    """Arguments of the coordinator service; ``spec_file`` is the container path of the spec."""
    args = ["coordinator", spec_file, "--out", f"{RUNS_MOUNT}/{run_id}",
            "--connect", _router_endpoint(security), "--run-id", run_id,
            "--wait-agents", str(WAIT_AGENTS_S), "--recorder"]
    if mode is not None:
        args += ["--mode", mode]
    return args + (security.login_args(COORDINATOR_USER) if security else [])


def recorder_command(spec_file: str, run_id: str, viewer: bool = False,
                     security: StackSecurity | None = None) -> list[str]:
    """Arguments of the recorder service (``viewer``: it also streams to the viewer service)."""
    args = ["recorder", spec_file, "--out", f"{RUNS_MOUNT}/{run_id}",
            "--connect", _router_endpoint(security), "--run-id", run_id,
            "--wait-coordinator", str(WAIT_AGENTS_S)]
    if viewer:
        args += ["--viewer", VIEWER_URL]
    return args + (security.login_args(RECORDER_USER) if security else [])


def agent_command(spec_file: str, run_id: str, agent_id: int, security: StackSecurity | None = None) -> list[str]:
    """Arguments of the service of agent ``agent_id``."""
    args = ["agent", spec_file, "--id", str(agent_id),
            "--connect", _router_endpoint(security), "--run-id", run_id,
            "--wait-coordinator", str(WAIT_AGENTS_S)]
    return args + (security.login_args(agent_user(agent_id)) if security else [])


def ros2_command(spec_file: str, run_id: str, domain: int) -> list[str]:
    """Arguments of the ``ros2`` service: the live bridge to ROS 2 (``formation ros2``) on ROS domain ``domain``."""
    return ["ros2", spec_file, "--connect", _router_endpoint(None), "--run-id", run_id, "--domain", str(domain),
            "--wait-coordinator", str(WAIT_AGENTS_S)]


def viewer_command() -> list[str]:
    """Arguments of ``rerun`` in the viewer service: web viewer plus the gRPC proxy SDKs stream to."""
    return ["--serve-web", "--bind", "0.0.0.0", "--port", str(VIEWER_GRPC_PORT),
            "--web-viewer-port", str(VIEWER_WEB_PORT)]


def _secure_notes(run_id: str, tls_dir: str | None) -> list[str]:
    """Header lines of the secure profile."""
    lines = [
        f"# Secure profile: at every `up`, the one-shot `{SECRETS_SERVICE}` service (`formation secrets`) first",
        "# writes fresh credentials (a password per process) and the router's access-control policy to",
        f"# {SECRETS_HOST_DIR}/{run_id}/, one subdirectory per process (directories 0700, files 0600,",
        "# owned by the image's user, root); every other service starts once it has succeeded and mounts",
        "# only its own subdirectory, read-only. The router admits only these users; each agent may publish",
        "# only on its own keys and hear only its neighbours; only the coordinator may publish the truth",
        "# feed and receive commands; only the recorder may read the telemetry. Needs Docker Compose 2.20 or",
        "# later (`attach: false`: the one-shot's exit does not end the stack).",
    ]
    if tls_dir is not None:
        return lines + [
            f"# TLS links (tls/): the {SECRETS_SERVICE} service copies {_comment(tls_dir)}/{CA_FILE}, "
            f"{ROUTER_CERTIFICATE_FILE} and",
            f"# {ROUTER_KEY_FILE} where they are used; the router's certificate must be valid for the host",
            f"# name \"{ROUTER_SERVICE}\".",
        ]
    return lines + [
        f"# Links are plain TCP; for TLS regenerate with --tls-dir DIR (DIR/{CA_FILE}, {ROUTER_CERTIFICATE_FILE}",
        f"# and {ROUTER_KEY_FILE}; the router's certificate must be valid for the host name \"{ROUTER_SERVICE}\").",
    ]


def _check_paths(options: ComposeOptions) -> None:
    """The paths of ``options`` can be bind mounts (a UsageError otherwise)."""
    if ":" in options.spec_path:
        raise UsageError(f"SPEC: a path with ':' cannot be a Docker bind mount, got {options.spec_path!r}")
    if options.tls_dir is not None and not options.secure:
        raise UsageError("--tls-dir: only with --secure")
    if options.tls_dir is not None and ":" in options.tls_dir:
        raise UsageError(f"--tls-dir: a path with ':' cannot be a Docker bind mount, got {options.tls_dir!r}")


def _header(spec: FormationSpec, options: ComposeOptions, run_id: str, security: StackSecurity | None) -> list[str]:
    """The comment block at the top: what the file is, how to run it, the viewer, remote agents."""
    n = len(spec.ids)
    mode_note = f"mode {options.mode} (from --mode)" if options.mode else f"mode {spec.run.mode} (from the spec)"
    compose = f"docker compose -f {options.file_name}" if options.file_name else "docker compose"
    checked_in = SECURE_FILE if options.secure else "docker-compose.yml"

    web_url = f"http://localhost:{VIEWER_WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{VIEWER_GRPC_PORT}%2Fproxy"
    if options.viewer:
        viewer_notes = [
            "# The recorder streams live to the viewer service (--viewer): start it first, open the URL",
            "# below, then run the stack as above:",
        ]
    else:
        viewer_notes = [
            f"# Optional live Rerun viewer (profile \"{VIEWER_SERVICE}\"): regenerate with --viewer so that the",
            "# recorder streams to it, start it first, then run the stack as above:",
        ]
    viewer_notes += [f"#   {_comment(compose)} --profile {VIEWER_SERVICE} up -d {VIEWER_SERVICE}", f"#   {web_url}"]
    protocol = security.protocol if security is not None else "tcp"
    remote_notes = ["# Agents on other machines: publish the router's port (see the router service) and start",
                    f"#   formation agent SPEC --id N --connect {protocol}/<this host>:{ROUTER_PORT} --run-id {run_id}"]
    if security is not None:
        copy = f"<a copy of {SECRETS_HOST_DIR}/{run_id}/agent-N made after the {SECRETS_SERVICE} service ran>"
        remote_notes[-1] += " \\"
        remote_notes.append(f"#       --credentials {copy}/{CREDENTIALS_FILE}"
                            + (f" --tls-ca <the same>/{CA_FILE}" if security.tls else ""))
    return [
        f"# Generated by `{_comment(options.command)}`: do not edit, regenerate.",
        f"# (A test keeps the checked-in {checked_in} identical to that command's output.)",
        "#",
        f"# Spec {_comment(json.dumps(spec.name))}: {n} agent{'s' if n != 1 else ''}, {mode_note}, run id {run_id}.",
        "# One Zenoh router, one recorder (the Rerun recording), one coordinator (world truth, integration,",
        "# outputs) and one container per agent, all from the image the Dockerfile builds. Outputs go to",
        "# ./runs/" + run_id + "/: summary.json, trajectory.npz and recording.rrd (see docs/deployment.md).",
        "#",
        *([*_secure_notes(run_id, options.tls_dir), "#"] if security is not None else []),
        "# Run it; the run's end (the coordinator's exit code: 0 when it completes) stops the whole stack:",
        f"#   {_comment(compose)} up --build --abort-on-container-exit --exit-code-from coordinator",
        f"#   {_comment(compose)} down",
        "#",
        *viewer_notes,
        "#",
        *remote_notes,
        "",
        "services:",
    ]


@dataclass
class _Services:
    """The ``services:`` entries of one stack, appended to ``lines`` in order."""

    options: ComposeOptions
    security: StackSecurity | None
    lines: list[str]

    def add(self, name: str, command: list[str], *, volumes: list[str], depends: Sequence[str] = (),
            comment: Sequence[str] = (), extra: Sequence[str] = ()) -> None:
        """One service from the image: its command, volumes, what it starts after."""
        lines = self.lines
        lines.extend(comment)
        lines.append(f"  {name}:")
        lines.append(f"    image: {_q(self.options.image)}")
        lines.append("    build:")
        lines.append(f"      context: {_q(self.options.build_context)}")
        lines.append("    init: true")
        lines.append(f"    command: {_flow(command)}")
        lines.append("    environment:")
        lines.append(f"      PYTHONUNBUFFERED: {_q('1')}")
        if volumes:
            lines.append(f"    volumes: {_flow(volumes)}")
        if depends and self.security is None:
            lines.append(f"    depends_on: {_flow(depends)}")
        elif depends:  # the secrets first, and completed
            lines.append("    depends_on:")
            for dep in depends:
                condition = "service_completed_successfully" if dep == SECRETS_SERVICE else "service_started"
                lines.append(f"      {dep}:")
                lines.append(f"        condition: {_q(condition)}")
        lines.append(f"    restart: {_q('no')}")
        lines.extend(extra)
        lines.append("")

    def own(self, process: str) -> list[str]:
        """The bind mount of ``process``'s own secrets (secure profile)."""
        return [self.security.volume(process)] if self.security is not None else []

    def viewer(self) -> None:
        """The live Rerun viewer, only with its profile."""
        self.lines += [
            f"  # Live Rerun viewer, only with `--profile {VIEWER_SERVICE}`: a web viewer and the gRPC proxy the",
            "  # recorder streams to (when generated with --viewer). Bound to localhost.",
            f"  {VIEWER_SERVICE}:",
            f"    profiles: {_flow([VIEWER_SERVICE])}",
            f"    image: {_q(self.options.image)}",
            "    build:",
            f"      context: {_q(self.options.build_context)}",
            "    init: true",
            f"    entrypoint: {_flow(['rerun'])}",
            f"    command: {_flow(viewer_command())}",
            f"    ports: {_flow([f'127.0.0.1:{port}:{port}' for port in (VIEWER_WEB_PORT, VIEWER_GRPC_PORT)])}",
            f"    restart: {_q('no')}",
        ]


def compose_text(spec: FormationSpec, options: ComposeOptions) -> str:
    """The compose file for ``spec`` (YAML text ending in a newline); deterministic."""
    run_id = check_run_id(options.run_id if options.run_id is not None else default_run_id(spec))
    _check_paths(options)
    security = StackSecurity(run_id, tls=options.tls_dir is not None) if options.secure else None
    spec_file = f"{SPEC_MOUNT}/{PurePosixPath(options.spec_path).name}"
    spec_volume = f"{options.spec_path}:{spec_file}:ro"
    runs_volume = f"{RUNS_HOST_DIR}:{RUNS_MOUNT}"
    services = _Services(options, security, _header(spec, options, run_id, security))
    own = services.own
    first = [SECRETS_SERVICE] if security is not None else []
    if security is not None:
        tls_volume = [f"{options.tls_dir}:{TLS_MOUNT}:ro"] if options.tls_dir is not None else []
        services.add(SECRETS_SERVICE, security.secrets_command(spec_file),
                     volumes=[spec_volume, f"{SECRETS_HOST_DIR}:{SECRETS_MOUNT}", *tls_volume], comment=[
                         f"  # One-shot, first at every `up`: fresh secrets for this run in {SECRETS_HOST_DIR}/"
                         f"{run_id}/,",
                         "  # replacing the previous set as a whole. No network; not attached (its exit does not end",
                         "  # the stack).",
                     ], extra=["    attach: false", f"    network_mode: {_q('none')}"])
    services.add(ROUTER_SERVICE, router_command(security), depends=first,
                 volumes=[security.volume(ROUTER_DIR)] if security is not None else [], extra=[
                     "    # To let agents on other machines join, publish the router port (firewall: allow TCP 7447):",
                     f"    # ports: [{_q(f'{ROUTER_PORT}:{ROUTER_PORT}')}]",
                 ])
    services.add(RECORDER_SERVICE, recorder_command(spec_file, run_id, options.viewer, security),
                 depends=[*first, ROUTER_SERVICE], volumes=[spec_volume, runs_volume, *own(RECORDER_USER)])
    services.add(COORDINATOR_SERVICE, coordinator_command(spec_file, run_id, options.mode, security),
                 depends=[*first, ROUTER_SERVICE, RECORDER_SERVICE],
                 volumes=[spec_volume, runs_volume, *own(COORDINATOR_USER)])
    for agent_id in spec.ids:
        services.add(agent_service(agent_id), agent_command(spec_file, run_id, agent_id, security),
                     depends=[*first, ROUTER_SERVICE], volumes=[spec_volume, *own(agent_user(agent_id))])
    if options.ros2_domain is not None:
        services.add(ROS2_SERVICE, ros2_command(spec_file, run_id, options.ros2_domain),
                     depends=[ROUTER_SERVICE], volumes=[spec_volume], comment=[
                         f"  # The live ROS 2 bridge (--ros2): the run's topics as rmw_zenoh publishes them, ROS "
                         f"domain {options.ros2_domain}.",
                         "  # A ROS 2 host sees them once its rmw_zenoh reaches this router (publish the",
                         "  # router's port; docs/ros2.md).",
                     ])
    services.viewer()
    return "\n".join(services.lines) + "\n"
