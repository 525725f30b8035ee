"""The public Python API (``formation.simulate``, ``load_spec``, ``register_law``, ``check_law``)
and the README's example, run as written (its distributed run on a shorter spec)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import formation
from formation.errors import SpecError
from formation.plugins import with_law
from tests.conftest import ROOT, SPECS, spec_dict
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.processes import free_port

PORTS = worker_ports(25400, 25999)


def test_import_formation_stays_cheap_and_agents_of_the_paper_load_no_scipy() -> None:
    code = ("import sys, formation\n"
            "assert 'numpy' not in sys.modules, 'import formation imports numpy'\n"
            "from formation.model import compile_model\n"
            "from formation.plugins import load_spec\n"
            "from protocol.controller import LocalController\n"
            "m = compile_model(load_spec(sys.argv[1]))\n"
            "LocalController.for_agent(m.neighbourhood(3))\n"
            "print(sorted(k for k in sys.modules if k.split('.')[0] == 'scipy')[:3])\n")
    out = subprocess.run([sys.executable, "-c", code, str(SPECS / "rectangle_2d.toml")], capture_output=True,
                         text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"  # the paper's law needs no target: no scipy in its agents


def test_simulate_a_spec_file_or_a_spec(tmp_path: Path) -> None:
    by_path = formation.simulate(SPECS / "rectangle_2d.toml", ticks=500)
    spec = formation.load_spec(SPECS / "rectangle_2d.toml")
    by_spec = formation.simulate(spec, ticks=500)
    np.testing.assert_array_equal(by_path.trajectory.p, by_spec.trajectory.p)
    assert by_spec.summary["backend"] == "reference"
    assert by_spec.summary["predicted_rate"] == pytest.approx(0.345625, abs=5e-7)  # docs/theory.md
    doc = spec_dict("rectangle_2d")
    doc["edges"] = doc["edges"][:3]
    bad = tmp_path / "bad.toml"
    bad.write_text(dumps(doc))
    with pytest.raises(SpecError, match=r"bad.toml: edges: the graph is not rigid"):
        formation.simulate(bad)
    with pytest.raises(SpecError, match=r"control.law: unknown law 'nope'"):
        with_law(spec, "nope")


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Python API"):]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match is not None
    return match.group(1)


@pytest.mark.slow
def test_the_readme_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    doc = spec_dict("rectangle_2d")
    doc["run"]["duration"] = 2.0  # the distributed part on 200 ticks
    short = tmp_path / "short.toml"
    short.write_text(dumps(doc))
    code = readme_example()
    call = 'run_distributed("specs/rectangle_2d.toml", "runs/rectangle")'
    assert call in code
    code = code.replace(call, f'run_distributed({str(short)!r}, {str(tmp_path / "out")!r}, '
                              f'port={free_port(within=PORTS)})')
    monkeypatch.chdir(ROOT)
    scope: dict[str, object] = {"__name__": "readme"}
    exec(compile(code, "README.md", "exec"), scope)
    met = scope["met"]
    assert isinstance(met, formation.Simulation)
    np.testing.assert_allclose(met.trajectory.p[-1], np.full((4, 2), 1.75), atol=1e-12)  # the centroid
    summary = scope["summary"]
    assert isinstance(summary, dict)
    assert summary["backend"] == "zenoh"
    assert summary["ticks"] == 200


def readme_law() -> str:
    """The README's ``Rendezvous`` class, as a module of its own."""
    code = readme_example()
    start = code.index("class Rendezvous(Law):")
    end = code.index("\n\n\n", start)
    return "import formation\nfrom formation.law import Law\n\n\n" + code[start:end] + "\n"


def test_the_readme_law_defines_only_its_per_agent_form() -> None:
    tree = __import__("ast").parse(readme_law())
    (cls,) = [node for node in tree.body if getattr(node, "name", "") == "Rendezvous"]
    methods = [node.name for node in cls.body if node.__class__.__name__ == "FunctionDef"]
    assert methods == ["agent"]


@pytest.mark.slow
def test_the_readme_law_as_a_file_runs_with_simulate_check_law_and_run(tmp_path: Path) -> None:
    """The per-agent form only: the reference's batch is derived from it, so a lockstep run equals
    the reference bit for bit, and the centroid (1.75, 1.75) is where rendezvous ends (theory)."""
    (tmp_path / "rendezvous.py").write_text(readme_law())
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": "rendezvous.py:Rendezvous", "shape_gain": 2.0}
    doc["run"]["duration"] = 1.5
    doc["orientation"] = []
    spec = tmp_path / "rendezvous.toml"
    spec.write_text(dumps(doc))

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "formation", *args], capture_output=True, text=True,
                              cwd=tmp_path, timeout=240)  # (generous: 4 agent processes on a loaded 2-core machine)

    checked = run("check-law", "rendezvous.py:Rendezvous")
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "per-agent form only" in checked.stdout
    simulated = run("simulate", str(spec), "--out", "ref", "--no-record", "--quiet")
    assert simulated.returncode == 0, simulated.stderr
    ran = run("run", str(spec), "--out", "dist", "--no-record", "--quiet", "--port", str(free_port(within=PORTS)))
    assert ran.returncode == 0, ran.stderr
    ref, dist = np.load(tmp_path / "ref/trajectory.npz"), np.load(tmp_path / "dist/trajectory.npz")
    np.testing.assert_array_equal(dist["p"], ref["p"])
    p0 = np.array([a["position"] for a in doc["agents"]])
    # the world velocities sum to k sum_ij (p_j - p_i) = 0: the centroid stays; the spread decays as
    # exp(-k lambda_2 t) with lambda_2 = 2 (the rectangle's graph, K4 without one edge), k = 2, t = 1.5 s
    centre = p0.mean(axis=0)
    np.testing.assert_allclose(ref["p"][-1].mean(axis=0), centre, atol=1e-12)
    spread = np.abs(ref["p"][-1] - centre).max() / np.abs(p0 - centre).max()
    assert spread < 2 * np.exp(-2 * 2 * 1.5), spread
