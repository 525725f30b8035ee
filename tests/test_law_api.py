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
from transport.processes import free_port

PORTS = (25400, 25999)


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
