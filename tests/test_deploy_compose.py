"""``formation compose`` and the checked-in ``docker-compose.yml``, proved without a Docker engine.

The compose file is parsed with PyYAML (an independent YAML parser, not the generator's code).
The end-to-end test plays Docker Compose by hand: every service that ``docker compose up`` would
start becomes a plain process running the image's entrypoint with the service's ``command`` and
``environment`` (plus the Dockerfile's ``ENV``); each service host name maps to 127.0.0.1 and
each container port to a free loopback port of this test's range; bind-mounted container paths
are rewritten to their host directories (in a temporary project). The processes are stopped the
way ``docker compose up --abort-on-container-exit --exit-code-from coordinator`` stops them: the
first container that exits makes Compose SIGTERM the rest (SIGKILL after the stop grace period),
and the coordinator's exit code is the result. The run's ``summary.json`` must equal that of
``formation run`` on the same spec in lockstep (every field but wall-clock timings, pids and
file paths), and its trajectory must equal ``formation simulate``'s to 1e-9.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
FORMATION = Path(sys.executable).with_name("formation")
SPEC = ROOT / "specs" / "rectangle_2d.toml"
#: Loopback ports reserved for this file's tests.
PORTS = range(37400, 37500)
#: Docker's default stop grace period (s) before SIGKILL.
STOP_GRACE_S = 10.0
#: Summary fields that legitimately differ between two runs of the same lockstep spec.
RUN_SPECIFIC = {
    "wall_time_s", "ticks_per_s",  # wall-clock timing
    "profile_us_per_tick",          # wall-clock timing
    "truth_resends",                # re-sends after a wall-clock timeout (0 on an idle machine)
    "processes",                    # pids and host names
    "recording_parts",              # absolute paths of the output directory
}


def free_port(taken: set[int]) -> int:
    """A port of :data:`PORTS` nobody listens on (nor was handed out by this test)."""
    for port in PORTS:
        if port in taken:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        taken.add(port)
        return port
    raise AssertionError(f"no free port in {PORTS}")


def run_cli(*args: str, cwd: Path = ROOT, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(FORMATION), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def load_compose(text: str) -> dict[str, Any]:
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    assert set(doc) == {"services"}, doc.keys()
    services = doc["services"]
    assert isinstance(services, dict)
    return services


def short_spec(tmp: Path, duration: float) -> Path:
    """A copy of the default spec in ``tmp/specs/`` with a shorter ``run.duration``."""
    text = SPEC.read_text()
    new, count = re.subn(r"(?m)^duration = [0-9.]+$", f"duration = {duration}", text)
    assert count == 1
    assert tomllib.loads(new)["run"]["duration"] == duration
    (tmp / "specs").mkdir(parents=True, exist_ok=True)
    path = tmp / "specs" / SPEC.name
    path.write_text(new)
    return path


# --------------------------------------------------------------------------- the file itself


def test_checked_in_compose_file_is_what_formation_compose_prints() -> None:
    done = run_cli("compose", "specs/rectangle_2d.toml")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout == (ROOT / "docker-compose.yml").read_text(), (
        "docker-compose.yml is stale: regenerate with `formation compose specs/rectangle_2d.toml > docker-compose.yml`")


def test_compose_file_has_a_router_a_coordinator_and_one_container_per_agent() -> None:
    services = load_compose((ROOT / "docker-compose.yml").read_text())
    agent_ids = sorted(a["id"] for a in tomllib.loads(SPEC.read_text())["agents"])  # independent of the loader
    assert agent_ids == [1, 2, 3, 4]
    assert set(services) == {"router", "coordinator", "viewer", *(f"agent-{i}" for i in agent_ids)}

    router = services["router"]
    assert router["command"] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    assert "depends_on" not in router
    assert "ports" not in router  # nothing published on the host by default
    run_ids = set()
    for name, svc in services.items():
        assert svc["image"] == "formation-emulator:latest"
        assert svc["build"] == {"context": "."}
        assert svc["restart"] == "no"
        assert svc["init"] is True
        if name in ("router", "viewer"):
            continue
        assert svc["depends_on"] == ["router"]
        assert svc["volumes"] == ["./specs/rectangle_2d.toml:/specs/rectangle_2d.toml:ro", "./runs:/runs"]
        cmd = svc["command"]
        assert cmd[1] == "/specs/rectangle_2d.toml"
        assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
        run_id = cmd[cmd.index("--run-id") + 1]
        run_ids.add(run_id)
        assert cmd[cmd.index("--out") + 1] == f"/runs/{run_id}"
        if name == "coordinator":
            assert cmd[0] == "coordinator"
        else:
            assert cmd[0] == "agent"
            assert cmd[cmd.index("--id") + 1] == name.removeprefix("agent-")
    assert run_ids == {"compose-rectangle-2d"}  # one fixed run id for the whole stack
    viewer = services["viewer"]
    assert viewer["profiles"] == ["viewer"]  # not started by a plain `docker compose up`
    assert viewer["entrypoint"] == ["rerun"]
    assert all(p.startswith("127.0.0.1:") for p in viewer["ports"])


@pytest.mark.parametrize("viewer", [False, True])
def test_every_service_command_is_accepted_by_the_real_cli(viewer: bool) -> None:
    from formation.cli import build_parser

    done = run_cli("compose", "specs/rectangle_2d.toml", *(["--viewer"] if viewer else []))
    assert done.returncode == 0, done.stderr
    services = load_compose(done.stdout)
    parser = build_parser()
    for name, svc in services.items():
        if name == "viewer":
            continue
        args = parser.parse_args(svc["command"])  # argparse exits (SystemExit) on an unknown flag
        assert args.command == svc["command"][0]
        assert callable(args.handler)
        if name != "router":
            assert (getattr(args, "live_url", None) is not None) == viewer, name
            assert args.run_id == "compose-rectangle-2d"


@pytest.mark.slow
def test_viewer_service_command_serves_the_web_viewer_and_the_grpc_proxy() -> None:
    viewer = load_compose((ROOT / "docker-compose.yml").read_text())["viewer"]
    taken: set[int] = set()
    mapping = {}
    for published in viewer["ports"]:
        _, host_port, container_port = published.split(":")
        assert host_port == container_port
        mapping[container_port] = str(free_port(taken))
    args = [mapping.get(a, "127.0.0.1" if a == "0.0.0.0" else a) for a in viewer["command"]]
    rerun = Path(sys.executable).with_name(viewer["entrypoint"][0])
    proc = subprocess.Popen([str(rerun), *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        waiting = {int(p) for p in mapping.values()}
        while waiting:
            assert proc.poll() is None, f"rerun exited with {proc.returncode}"
            assert time.monotonic() < deadline, f"ports {waiting} never accepted a connection"
            for port in list(waiting):
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                    s.settimeout(0.2)
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        waiting.discard(port)
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def twelve_agent_spec(path: Path) -> None:
    """A rigid 12-agent 2-D spec: a ring with every edge to the next three agents (ids 10..21)."""
    rng = np.random.default_rng(3)
    target = np.c_[np.cos(np.arange(12) * np.pi / 6), np.sin(np.arange(12) * np.pi / 6)] * 5.0
    start = target + rng.normal(scale=0.3, size=target.shape)
    lines = ['name = "ring of 12"', "dimension = 2", ""]
    for k in range(12):
        lines += ["[[agents]]", f"id = {10 + k}", f"position = [{float(start[k, 0])!r}, {float(start[k, 1])!r}]", ""]
    for k in range(12):
        for step in (1, 2, 3):
            j = (k + step) % 12
            lines += ["[[edges]]", f"agents = [{10 + k}, {10 + j}]",
                      f"distance = {float(np.linalg.norm(target[k] - target[j]))!r}", ""]
    path.write_text("\n".join(lines))


def test_compose_prints_one_service_per_agent_for_any_spec(tmp_path: Path) -> None:
    twelve_agent_spec(tmp_path / "ring.toml")
    done = run_cli("compose", "ring.toml", "--mode", "realtime", "--image", "me/formation:1", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    services = load_compose(done.stdout)
    assert sorted(s for s in services if s.startswith("agent-")) == sorted(f"agent-{i}" for i in range(10, 22))
    for i in range(10, 22):
        cmd = services[f"agent-{i}"]["command"]
        assert cmd[:4] == ["agent", "/specs/ring.toml", "--id", str(i)]
        assert services[f"agent-{i}"]["volumes"][0] == "./ring.toml:/specs/ring.toml:ro"
    coordinator = services["coordinator"]["command"]
    assert coordinator[coordinator.index("--mode") + 1] == "realtime"
    assert coordinator[coordinator.index("--run-id") + 1] == "compose-ring-of-12"
    assert {s["image"] for s in services.values()} == {"me/formation:1"}
    # deterministic: the same input gives the same bytes
    assert run_cli("compose", "ring.toml", "--mode", "realtime", "--image", "me/formation:1",
                   cwd=tmp_path).stdout == done.stdout


def test_compose_out_file_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    proj = tmp_path / "proj"
    spec = short_spec(proj, 1.0)
    (proj / "deploy").mkdir()
    done = run_cli("compose", str(spec), "--out", str(proj / "deploy" / "stack.yml"), "--build-context", str(proj),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    services = load_compose((proj / "deploy" / "stack.yml").read_text())
    assert services["agent-1"]["volumes"][0] == "../specs/rectangle_2d.toml:/specs/rectangle_2d.toml:ro"
    assert services["router"]["build"] == {"context": ".."}
    assert not [p.name for p in (proj / "deploy").iterdir() if p.name != "stack.yml"]  # no temporary left


@pytest.mark.parametrize(("args", "message"), [
    (["nope.toml"], r"^formation: error: nope\.toml: no such file$"),
    (["specs/rectangle_2d.toml", "--run-id", "a/b"],
     r"^formation: error: --run-id: expected 1-64 characters from \[A-Za-z0-9_-\] .*, got 'a/b'$"),
    (["specs/rectangle_2d.toml", "--out", "no/such/dir/x.yml"],
     r"^formation: error: --out: directory no/such/dir does not exist$"),
    (["specs/rectangle_2d.toml", "--out", "specs"],
     r"^formation: error: --out: specs is a directory, expected a file name$"),
    (["specs/rectangle_2d.toml", "--image", "a b"],
     r"^formation: error: --image: expected an image name without spaces, got 'a b'$"),
    (["specs/rectangle_2d.toml", "--mode", "fast"],
     r"^formation compose: error: argument --mode: invalid choice: 'fast'"),
])
def test_compose_usage_errors_are_one_line(args: list[str], message: str) -> None:
    done = run_cli("compose", *args)
    assert done.returncode == 2
    assert done.stdout == ""
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert re.match(message, done.stderr.strip()), done.stderr


def test_compose_refuses_a_spec_path_docker_cannot_mount(tmp_path: Path) -> None:
    odd = tmp_path / "a:b.toml"
    shutil.copy(SPEC, odd)
    done = run_cli("compose", odd.name, cwd=tmp_path)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr == "formation: error: SPEC: a path with ':' cannot be a Docker bind mount, got './a:b.toml'\n"


def test_compose_refuses_an_ill_posed_spec(tmp_path: Path) -> None:
    bad = tmp_path / "flexible.toml"
    bad.write_text('name = "square without diagonal"\ndimension = 2\n'
                   + "".join(f"[[agents]]\nid = {i + 1}\nposition = [{x}, {y}]\n"
                             for i, (x, y) in enumerate([(0, 0), (1, 0), (1, 1), (0, 1)]))
                   + "".join(f"[[edges]]\nagents = [{i}, {j}]\ndistance = 1.0\n"
                             for i, j in [(1, 2), (2, 3), (3, 4), (4, 1)]))
    out = tmp_path / "stack.yml"
    done = run_cli("compose", str(bad), "--out", str(out))
    assert done.returncode == 2
    assert done.stderr.startswith(f"formation: error: {bad}: "), done.stderr
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert not out.exists()


# --------------------------------------------------------------------------- compose, played by hand


@dataclass
class Container:
    """One service started as a plain process."""

    name: str
    proc: subprocess.Popen[bytes]
    log: Path
    stopped_by_compose: bool = False


def dockerfile_runtime() -> tuple[list[str], dict[str, str]]:
    """The image's ENTRYPOINT (exec form) and ENV, from the Dockerfile."""
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    entry = re.search(r"(?m)^ENTRYPOINT\s+(\[.*\])\s*$", text)
    assert entry is not None
    env: dict[str, str] = {}
    for m in re.finditer(r"(?m)^ENV\s+(.*)$", text):
        for item in m.group(1).split():
            key, _, value = item.partition("=")
            env[key] = value
    return list(json.loads(entry.group(1))), env


def start_order(services: dict[str, Any]) -> list[str]:
    """Services ``docker compose up`` starts (no ``profiles``), dependencies first."""
    active = [n for n, s in services.items() if not s.get("profiles")]
    order: list[str] = []
    while len(order) < len(active):
        ready = [n for n in active if n not in order and all(d in order for d in services[n].get("depends_on", []))]
        assert ready, f"dependency cycle among {active}"
        order += ready
    return order


def container_args(name: str, svc: dict[str, Any], project: Path, ports: dict[tuple[str, int], int],
                   hosts: set[str]) -> list[str]:
    """The service's command with host names, ports and bind-mounted paths mapped to this machine."""
    mounts: list[tuple[str, Path]] = []
    for volume in svc.get("volumes", []):
        host, container = volume.split(":")[:2]
        host_path = (project / host).resolve()
        if not host_path.exists():  # Docker creates a missing bind-mount source as a directory
            host_path.mkdir(parents=True)
        mounts.append((container, host_path))

    def endpoint(m: re.Match[str]) -> str:
        proto, host, port = m.group(1), m.group(2), int(m.group(3))
        owner = name if host == "0.0.0.0" else host
        assert owner in hosts, f"{name}: endpoint host {host!r} is not a service"
        return f"{proto}/127.0.0.1:{ports[(owner, port)]}"

    args = []
    for arg in svc["command"]:
        arg = re.sub(r"^(tcp|udp)/([A-Za-z0-9_.-]+):(\d+)$", endpoint, arg)
        for container, host_path in mounts:
            if arg == container or arg.startswith(container + "/"):
                arg = str(host_path) + arg[len(container):]
        args.append(arg)
    return args


@pytest.fixture
def containers() -> Iterator[list[Container]]:
    """The started services; whatever happens, every one is stopped and reaped at the end."""
    started: list[Container] = []
    try:
        yield started
    finally:
        for c in started:
            if c.proc.poll() is None:
                os.killpg(c.proc.pid, signal.SIGKILL)
        for c in started:
            c.proc.wait(timeout=10)
            with pytest.raises(ProcessLookupError):
                os.killpg(c.proc.pid, 0)  # nothing left in the container's process group


def compose_up(services: dict[str, Any], project: Path, containers: list[Container], taken: set[int],
               timeout_s: float) -> int:
    """``docker compose up --abort-on-container-exit --exit-code-from coordinator``, by hand."""
    entrypoint, image_env = dockerfile_runtime()
    assert entrypoint == ["formation"]
    hosts = set(services)
    ports: dict[tuple[str, int], int] = {}
    for name, svc in services.items():
        for arg in svc.get("command", []):
            m = re.match(r"^(?:tcp|udp)/([A-Za-z0-9_.-]+):(\d+)$", str(arg))
            if m:
                owner = name if m.group(1) == "0.0.0.0" else m.group(1)
                ports.setdefault((owner, int(m.group(2))), free_port(taken))
    for name in start_order(services):
        svc = services[name]
        assert "entrypoint" not in svc
        env = {**os.environ, **image_env, **{str(k): str(v) for k, v in svc.get("environment", {}).items()}}
        log = project / f"{name}.log"
        with log.open("wb") as f:
            proc = subprocess.Popen([str(FORMATION), *container_args(name, svc, project, ports, hosts)], cwd=project,
                                    env=env, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        containers.append(Container(name, proc, log))
    deadline = time.monotonic() + timeout_s
    while all(c.proc.poll() is None for c in containers):
        assert time.monotonic() < deadline, "the stack did not finish in time"
        time.sleep(0.05)
    # the first container exited: Compose stops the others (SIGTERM, SIGKILL after the grace period)
    for c in containers:
        if c.proc.poll() is None:
            c.stopped_by_compose = True
            c.proc.send_signal(signal.SIGTERM)
    stop_deadline = time.monotonic() + STOP_GRACE_S
    for c in containers:
        try:
            c.proc.wait(max(0.0, stop_deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
    coordinator = next(c for c in containers if c.name == "coordinator")
    assert coordinator.proc.returncode is not None
    return coordinator.proc.returncode


def comparable(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in RUN_SPECIFIC}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compose_stack_as_processes_equals_formation_run(tmp_path: Path, containers: list[Container]) -> None:
    project = tmp_path / "project"
    spec = short_spec(project, 2.0)  # 200 ticks
    done = run_cli("compose", "specs/rectangle_2d.toml", "--out", "docker-compose.yml", cwd=project)
    assert done.returncode == 0, done.stderr
    services = load_compose((project / "docker-compose.yml").read_text())
    run_id = services["coordinator"]["command"][services["coordinator"]["command"].index("--run-id") + 1]
    taken: set[int] = set()

    code = compose_up(services, project, containers, taken, timeout_s=150)
    logs = {c.name: c.log.read_text(errors="replace")[-2000:] for c in containers}
    exits = ", ".join(f"{c.name} {c.proc.returncode}{' (stopped)' if c.stopped_by_compose else ''}" for c in containers)
    coordinator = next(c for c in containers if c.name == "coordinator")
    assert not (coordinator.stopped_by_compose and code == -signal.SIGTERM), (
        f"Compose's SIGTERM (sent when the first container left) killed the coordinator after the run: it must "
        f"ignore stop signals once its outputs are written (under Docker this exits 143); exits: {exits}")
    assert code == 0, (exits, logs)
    by_name = {c.name: c for c in containers}
    # the stack ended because the run ended: whoever left first (the coordinator, or an agent that saw
    # the end of the run) left on its own with 0; the router never leaves by itself
    first = [c for c in containers if not c.stopped_by_compose]
    assert first, logs
    assert all(c.proc.returncode == 0 for c in first), logs
    assert all(c.name != "router" for c in first), logs
    assert by_name["router"].stopped_by_compose
    assert by_name["router"].proc.returncode == 0, logs["router"]
    for name, c in by_name.items():
        if name.startswith("agent-") and c.stopped_by_compose:  # stopped by Compose after its run ended
            assert c.proc.returncode in (0, 128 + signal.SIGTERM, -signal.SIGTERM), logs[name]

    out = project / "runs" / run_id
    stack = json.loads((out / "summary.json").read_text())
    assert stack["completed"] is True
    assert stack["status"] == "completed"
    assert stack["ticks"] == 200
    assert stack["mode"] == "lockstep"
    assert stack["backend"] == "zenoh"
    assert stack["run_id"] == run_id

    ref_out = tmp_path / "formation-run"
    ref = subprocess.run([str(FORMATION), "run", str(spec), "--out", str(ref_out), "--mode", "lockstep",
                          "--run-id", run_id, "--port", str(free_port(taken)), "--quiet"],
                         capture_output=True, text=True, timeout=150, stdin=subprocess.DEVNULL)
    assert ref.returncode == 0, ref.stderr
    reference = json.loads((ref_out / "summary.json").read_text())
    assert comparable(stack) == comparable(reference)
    assert set(stack) == set(reference)

    a = np.load(out / "trajectory.npz")
    b = np.load(ref_out / "trajectory.npz")
    assert np.array_equal(a["t"], b["t"])
    assert np.array_equal(a["p"], b["p"])  # bit for bit
    assert np.array_equal(a["ids"], b["ids"])

    sim_out = tmp_path / "simulate"
    sim = run_cli("simulate", str(spec), "--out", str(sim_out), "--no-record", "--quiet")
    assert sim.returncode == 0, sim.stderr
    c = np.load(sim_out / "trajectory.npz")
    assert a["p"].shape == c["p"].shape == (201, 4, 2)
    assert float(np.max(np.abs(a["p"] - c["p"]))) <= 1e-9

    # every container wrote its recording part into the shared volume; the documented merge works
    parts = sorted(p.name for p in (out / "parts").glob("*.rrd"))
    assert parts == ["agent-1.rrd", "agent-2.rrd", "agent-3.rrd", "agent-4.rrd", "world.rrd"]
    rerun = str(Path(sys.executable).with_name("rerun"))
    merged = out / "recording.rrd"
    merge = subprocess.run([rerun, "rrd", "merge", *(str(out / "parts" / n) for n in parts), "-o", str(merged)],
                           capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert merge.returncode == 0, merge.stderr[-2000:]
    verify = subprocess.run([rerun, "rrd", "verify", str(merged)], capture_output=True, text=True, timeout=120,
                            stdin=subprocess.DEVNULL)
    assert verify.returncode == 0, verify.stderr[-2000:]
    shutil.rmtree(project / "runs")
