"""Malformed specs: each gives exit code 2 and one line naming the file, the field and the value."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from formation.errors import SpecError
from formation.plugins import load_spec
from formation.spec import MAX_AGENTS
from tests.conftest import ROOT, spec_dict

Doc = dict[str, Any]


def rect() -> Doc:
    return spec_dict("rectangle_2d")


def tetra() -> Doc:
    return spec_dict("tetrahedron_3d")


def edit(base: Callable[[], Doc], change: Callable[[Doc], object]) -> Callable[[], Doc]:
    def make() -> Doc:
        doc = base()
        change(doc)
        return doc

    return make


def set_agent(k: int, **fields: Any) -> Callable[[Doc], None]:
    return lambda doc: doc["agents"][k].update(fields)


def set_edge(k: int, **fields: Any) -> Callable[[Doc], None]:
    return lambda doc: doc["edges"][k].update(fields)


def set_section(section: str, **fields: Any) -> Callable[[Doc], None]:
    return lambda doc: doc.setdefault(section, {}).update(fields)


def drop_edge(pair: list[int]) -> Callable[[Doc], None]:
    def change(doc: Doc) -> None:
        doc["edges"] = [e for e in doc["edges"] if e["agents"] != pair]

    return change


def many_agents(doc: Doc) -> None:
    doc["agents"] = [{"id": i, "position": [float(i), 0.0]} for i in range(1, MAX_AGENTS + 2)]


def parallel_orientation(doc: Doc) -> None:
    # edge (1,2) along x and edge (3,4)... the tetrahedron has (2,3) of length 2*sqrt(2); use two
    # orientation edges along the same line: (1,2) = (2,0,0) and (2,1)'s opposite is the same edge,
    # so take (1,2) and a new edge (1,3) forced parallel to x with length 2.
    doc["orientation"] = [
        {"agents": [1, 2], "vector": [2.0, 0.0, 0.0]},
        {"agents": [1, 3], "vector": [-2.0, 0.0, 0.0]},
    ]


def conflicting_orientation(doc: Doc) -> None:
    # both vectors are the right length, but (1,4) must then be (4,0) or (-4, 0): (0,-4) contradicts
    doc["orientation"] = [
        {"agents": [1, 2], "vector": [0.0, 3.0]},
        {"agents": [1, 4], "vector": [0.0, -4.0]},
    ]


def collinear_triangle(doc: Doc) -> None:
    doc["agents"] = doc["agents"][:3]
    doc["edges"] = [
        {"agents": [1, 2], "distance": 1.0},
        {"agents": [2, 3], "distance": 1.0},
        {"agents": [1, 3], "distance": 2.0},
    ]
    doc.pop("orientation")


# (case id, spec factory, field, regex the rest of the message must match)
CASES: list[tuple[str, Callable[[], Doc], str, str]] = [
    ("unknown-top-key", edit(rect, lambda d: d.update(agent=[])), "agent",
     r"unknown key 'agent'; did you mean 'agents'\?"),
    ("unknown-section-key", edit(rect, set_section("run", dtt=0.1)), "run.dtt",
     r"unknown key 'dtt'; did you mean 'dt'\?"),
    ("unknown-agent-key", edit(rect, set_agent(0, frame=10.0)), "agents[0].frame",
     r"unknown key 'frame'; did you mean 'frame_deg'\?"),
    ("missing-name", edit(rect, lambda d: d.pop("name")), "name", r"expected a non-empty string, got None"),
    ("dimension-4", edit(rect, lambda d: d.update(dimension=4)), "dimension", r"expected 2 or 3, got 4"),
    ("dimension-string", edit(rect, lambda d: d.update(dimension="2")), "dimension", r"expected 2 or 3, got '2'"),
    ("no-agents", edit(rect, lambda d: d.update(agents=[])), "agents", r"expected a non-empty array .*got \[\]"),
    ("too-many-agents", edit(rect, many_agents), "agents",
     rf"{MAX_AGENTS + 1} agents exceeds the limit of {MAX_AGENTS}"),
    ("id-string", edit(rect, set_agent(2, id="3")), "agents[2].id", r"expected an integer, got '3'"),
    ("id-zero", edit(rect, set_agent(0, id=0)), "agents[0].id", r"expected a positive integer, got 0"),
    ("duplicate-id", edit(rect, set_agent(3, id=2)), "agents[3].id", r"duplicate agent id 2"),
    ("position-length", edit(rect, set_agent(1, position=[1.0, 2.0, 3.0])), "agents[1].position",
     r"expected 2 numbers \(dimension = 2\), got 3: \[1.0, 2.0, 3.0\]"),
    ("position-nan", edit(rect, set_agent(1, position=[float("nan"), 0.0])), "agents[1].position[0]",
     r"expected a finite number, got nan"),
    ("position-inf", edit(rect, set_agent(2, position=[0.0, float("inf")])), "agents[2].position[1]",
     r"expected a finite number, got inf"),
    ("position-string", edit(rect, set_agent(2, position="0,0")), "agents[2].position",
     r"expected a list of 2 numbers, got '0,0'"),
    ("rpy-in-2d", edit(rect, set_agent(2, frame_rpy_deg=[0.0, 0.0, 1.0])), "agents[2].frame_rpy_deg",
     r"only for dimension = 3; use frame_deg in 2-D"),
    ("misaligned-orientation-agent", edit(rect, set_agent(0, frame_deg=5.0)), "agents[0].frame_deg",
     r"orientation agent 1 must be aligned with the world frame \(Assumption 1\), got 5.0; set allow_misaligned"),
    ("edge-unknown-agent", edit(rect, set_edge(2, agents=[1, 7])), "edges[2].agents",
     r"agent 7 is not defined \(known ids: 1, 2, 3, 4\)"),
    ("edge-self-loop", edit(rect, set_edge(1, agents=[3, 3])), "edges[1].agents",
     r"an edge needs two different agents, got \[3, 3\]"),
    ("edge-duplicate", edit(rect, set_edge(4, agents=[2, 1])), "edges[4].agents", r"duplicate edge \[2, 1\]"),
    ("distance-negative", edit(rect, set_edge(0, distance=-3.0)), "edges[0].distance",
     r"expected a number > 0, got -3.0"),
    ("distance-zero", edit(rect, set_edge(0, distance=0)), "edges[0].distance", r"expected a number > 0, got 0"),
    ("distance-bool", edit(rect, set_edge(0, distance=True)), "edges[0].distance", r"expected a number, got True"),
    ("no-edges", edit(rect, lambda d: d.update(edges=[])), "edges", r"expected a non-empty array .*got \[\]"),
    ("orientation-not-edge", edit(rect, lambda d: d["orientation"][0].update(agents=[2, 4])), "orientation[0].agents",
     r"\[2, 4\] is not a shape edge"),
    ("orientation-length", edit(rect, lambda d: d["orientation"][0].update(vector=[0.0, 2.0])), "orientation[0].vector",
     r"\|vector\| = 2 but the edge distance is 3; they must be equal"),
    ("orientation-dims", edit(rect, lambda d: d["orientation"][0].update(vector=[0.0, 3.0, 0.0])),
     "orientation[0].vector", r"expected 2 numbers \(dimension = 2\), got 3"),
    ("non-rigid", edit(rect, drop_edge([1, 3])), "edges",
     r"the graph is not rigid in 2-D: rank of the rigidity matrix is 4, needs 5 = 2\*4 - 3; "
     r"1 independent distance constraint missing"),
    ("non-rigid-3d", edit(tetra, drop_edge([2, 3])), "edges",
     r"the graph is not rigid in 3-D: .* 1 independent distance constraint missing"),
    ("unrealisable", edit(rect, set_edge(1, distance=10.0)), "edges", r"the distances cannot be realised in 2-D"),
    ("degenerate-target", edit(rect, collinear_triangle), "edges",
     r"the target formation is not infinitesimally rigid"),
    ("conflicting-orientation", edit(rect, conflicting_orientation), "orientation",
     r"the orientation vectors are inconsistent with the distances"),
    ("3d-one-orientation-edge", edit(tetra, lambda d: d["orientation"].pop()), "orientation",
     r"1 orientation edge \[1, 2\] \(2 orientation agents\) cannot fix a 3-D orientation"),
    ("3d-collinear-orientation", edit(tetra, parallel_orientation), "orientation",
     r"the orientation vectors of edges \[\[1, 2\], \[1, 3\]\] are parallel \(collinear\)"),
    ("dt-negative", edit(rect, set_section("run", dt=-0.01)), "run.dt", r"expected a number > 0, got -0.01"),
    ("duration-zero", edit(rect, set_section("run", duration=0.0)), "run.duration", r"expected a number > 0, got 0.0"),
    ("duration-below-dt", edit(rect, set_section("run", duration=0.001)), "run.duration",
     r"duration 0.001 is shorter than one period dt = 0.01"),
    ("seed-float", edit(rect, set_section("run", seed=1.5)), "run.seed", r"expected an integer, got 1.5"),
    ("mode-unknown", edit(rect, set_section("run", mode="fast")), "run.mode",
     r"expected one of 'lockstep', 'realtime', got 'fast'"),
    ("shape-gain-zero", edit(rect, set_section("control", shape_gain=0.0)), "control.shape_gain",
     r"expected a number > 0, got 0.0"),
    ("orientation-gain-negative", edit(rect, set_section("control", orientation_gain=-1.0)),
     "control.orientation_gain", r"expected a number > 0, got -1.0"),
    ("loss-above-one", edit(rect, set_section("loss", probability=1.5)), "loss.probability",
     r"expected a probability in \[0, 1\], got 1.5"),
    ("delay-negative", edit(rect, set_section("delay", steps=-1)), "delay.steps",
     r"expected an integer in \[0, 10000\], got -1"),
    ("delay-float", edit(rect, set_section("delay", steps=2.5)), "delay.steps", r"expected an integer, got 2.5"),
    ("sigma-negative", edit(rect, set_section("noise", position_sigma=-0.1)), "noise.position_sigma",
     r"expected a number >= 0, got -0.1"),
    ("sigma-nan", edit(rect, set_section("noise", position_sigma=float("nan"))), "noise.position_sigma",
     r"expected a finite number, got nan"),
    # robot dynamics (issue 14)
    ("dynamics-unknown-model", edit(rect, set_section("dynamics", model="unicyle")), "dynamics.model",
     r"unknown dynamics model 'unicyle'; did you mean 'unicycle'\? \(`formation dynamics` lists them"),
    ("dynamics-parameter-without-its-model", edit(rect, set_section("dynamics", tracking_gain=3.0)),
     "dynamics.tracking_gain",
     r"not a parameter of model 'single-integrator' \(it is one of 'double-integrator': set model = "
     r"'double-integrator'\)$"),
    ("dynamics-unknown-parameter", edit(rect, set_section("dynamics", model="unicycle", projection_distanse=0.1)),
     "dynamics.projection_distanse", r"unknown key 'projection_distanse'; did you mean 'projection_distance'\?"),
    ("dynamics-gain-negative", edit(rect, set_section("dynamics", model="double-integrator", tracking_gain=-1)),
     "dynamics.tracking_gain", r"expected a number > 0, got -1$"),
    ("dynamics-limit-zero", edit(rect, set_section("dynamics", model="unicycle", max_turn_rate=0)),
     "dynamics.max_turn_rate", r"expected a number > 0, or inf for no limit, got 0$"),
    ("dynamics-unicycle-in-3d", edit(tetra, set_section("dynamics", model="unicycle")), "dynamics.model",
     r"model 'unicycle' exists in 2-D only, got dimension = 3$"),
    ("heading-in-3d", edit(tetra, set_agent(0, heading_deg=10.0)), "agents[0].heading_deg",
     r"only for dimension = 2 \(a heading is planar: the unicycle exists in 2-D only\)$"),
    ("heading-without-heading-model", edit(rect, set_agent(2, heading_deg=10.0)), "agents[2].heading_deg",
     r"dynamics.model 'single-integrator' has no heading \(heading_deg is the initial heading of a unicycle\)$"),
    ("heading-and-frame-of-a-body-frame-agent",
     edit(edit(rect, set_agent(2, frame_deg=20.0, heading_deg=10.0)), set_section("dynamics", model="unicycle")),
     "agents[2].frame_deg", r"agent 3 has no compass, so its frame is its heading under dynamics.model 'unicycle': "
                            r"give heading_deg only \(got frame_deg = 20.0, heading_deg = 10.0\)$"),
]


@pytest.mark.parametrize(("factory", "field", "message"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_malformed_spec_is_one_line_exit_2(
    factory: Callable[[], Doc], field: str, message: str,
    write_spec: Callable[[Doc], Path], cli: Callable[..., tuple[int, str, str]],
) -> None:
    path = write_spec(factory())
    code, out, err = cli("check", str(path))
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1, err
    assert re.match(rf"^formation: error: {re.escape(str(path))}: {re.escape(field)}: {message}", err), err


def test_at_least_thirty_cases() -> None:
    assert len(CASES) >= 30


def test_missing_file(cli: Callable[..., tuple[int, str, str]], tmp_path: Path) -> None:
    code, _, err = cli("check", str(tmp_path / "nope.toml"))
    assert code == 2
    assert err == f"formation: error: {tmp_path / 'nope.toml'}: no such file\n"


def test_directory_instead_of_file(cli: Callable[..., tuple[int, str, str]], tmp_path: Path) -> None:
    code, _, err = cli("check", str(tmp_path))
    assert code == 2
    assert err == f"formation: error: {tmp_path}: is a directory, expected a .toml spec file\n"


def test_not_utf8(cli: Callable[..., tuple[int, str, str]], tmp_path: Path) -> None:
    path = tmp_path / "bin.toml"
    path.write_bytes(b"\xff\xfe\x00name")
    code, _, err = cli("check", str(path))
    assert code == 2
    assert err == f"formation: error: {path}: not UTF-8 text; expected a TOML spec file\n"


def test_load_spec_raises_spec_error_with_field() -> None:
    with pytest.raises(SpecError, match=r"^/nonexistent/x\.toml: no such file$"):
        load_spec("/nonexistent/x.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name = 'x'\ndimension = 2\n[[agents]\nid = 1\n", r"invalid TOML: .*\(at line 3"),
        ("name = \"unterminated\ndimension = 2\n", r"invalid TOML: "),
    ],
    ids=["bracket", "string"],
)
def test_bad_toml_via_real_process(tmp_path: Path, text: str, message: str) -> None:
    """The installed entry point itself: exit 2, one line, no traceback, nothing written."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out_dir = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "formation", "simulate", str(path), "--out", str(out_dir)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1
    assert re.match(rf"^formation: error: {re.escape(str(path))}: {message}", proc.stderr), proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out_dir.exists()


def test_ill_posed_spec_writes_nothing(write_spec: Callable[[Doc], Path], tmp_path: Path,
                                       cli: Callable[..., tuple[int, str, str]]) -> None:
    path = write_spec(edit(rect, drop_edge([1, 3]))())
    code, _, err = cli("simulate", str(path), "--out", str(tmp_path / "out"))
    assert code == 2
    assert "not rigid" in err
    assert not (tmp_path / "out").exists()


def test_out_is_a_file(cli: Callable[..., tuple[int, str, str]], tmp_path: Path) -> None:
    target = tmp_path / "file"
    target.write_text("x")
    code, _, err = cli("simulate", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", str(target))
    assert code == 2
    assert err == f"formation: error: --out: {target} exists and is not a directory\n"
    assert target.read_text() == "x"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", str(ROOT / "specs" / "rectangle_2d.toml")], "the following arguments are required: --out"),
        (["simulate", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", "{out}", "--ticks", "ten"],
         "argument --ticks: invalid int value: 'ten'"),
        (["run", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", "{out}", "--mode", "fast"],
         "argument --mode: invalid choice: 'fast' (choose from 'lockstep', 'realtime')"),
        (["simulat"], "argument COMMAND: invalid choice: 'simulat' (choose from "),
    ],
    ids=["missing-out", "ticks-not-int", "mode-unknown", "command-typo"],
)
def test_bad_cli_option(args: list[str], message: str, cli: Callable[..., tuple[int, str, str]],
                        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """argparse's errors too: exit 2 and one line (the prog, then the flag and what is wrong), no usage."""
    with pytest.raises(SystemExit) as info:
        cli(*(a.format(out=tmp_path / "x") for a in args))
    assert info.value.code == 2
    out, err = capsys.readouterr()
    prog = "formation" if args[0] == "simulat" else f"formation {args[0]}"
    assert out == ""
    assert err.startswith(f"{prog}: error: {message}"), err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "x").exists()
