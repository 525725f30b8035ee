"""The rival laws distributed: lockstep over Zenoh equals the reference bit for bit, and a user's
law in a file outside the project runs with ``formation simulate`` and ``formation run``.

Only through the CLI and the output files (``trajectory.npz``, ``summary.json``), so these tests
hold whatever the runtime looks like inside. Real processes on loopback, ports 25400-25999.
"""

from __future__ import annotations

import subprocess
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import spec_dict
from tests.distributed_support import formation, new_run_id, reference, router, summary, trajectory
from tests.tomlwriter import dumps
from tests.worker_ports import worker_ports
from transport.processes import free_port

pytestmark = pytest.mark.slow

PORTS = worker_ports(25400, 25999)


def law_spec(tmp: Path, name: str, base: str, law: str, ticks: int, **sections: Any) -> Path:
    doc = spec_dict(base)
    doc["control"] = {"law": law}
    doc["run"]["duration"] = ticks * doc["run"]["dt"]
    agents = sections.pop("agents", {})
    for a in doc["agents"]:
        a.update(agents.get(a["id"], {}))
    doc.update(sections)
    path = tmp / f"{name}.toml"
    path.write_text(dumps(doc))
    return path


def run_together(tmp: Path, specs: list[Path]) -> None:
    """``formation run`` of every spec at once on one router (distinct run ids)."""
    with router(PORTS) as endpoint:
        procs = [subprocess.Popen(formation("run", str(s), "--out", str(tmp / s.stem), "--no-record", "--quiet",
                                            "--connect", endpoint, "--run-id", new_run_id(s.stem)),
                                  stderr=subprocess.PIPE, text=True) for s in specs]
        for p in procs:
            _, err = p.communicate(timeout=180)
            assert p.returncode == 0, err


def assert_equals_reference(spec: Path, out: Path) -> None:
    _, p, ids = trajectory(out)
    ref = reference(spec)
    np.testing.assert_array_equal(p, ref.p)  # bit for bit
    s = summary(out)
    assert s["completed"] is True
    assert s["lost_readings"] == {str(int(i)): int(c) for i, c in zip(ids, ref.lost, strict=True)}
    assert float(np.max(np.abs(p[-1] - p[0]))) > 0.05  # the agents did move


def test_displacement_equals_reference_in_2d_and_3d(tmp_path: Path) -> None:
    """2-D with noise, delay, loss and compass errors on every agent; 3-D plain."""
    rect = law_spec(tmp_path, "rect", "rectangle_2d", "displacement", 300,
                    noise={"position_sigma": 0.03}, delay={"steps": 2}, loss={"probability": 0.2},
                    agents={i: {"frame_deg": 4.0 * i - 7.0, "allow_misaligned": True} for i in (1, 2, 3, 4)})
    tetra = law_spec(tmp_path, "tetra", "tetrahedron_3d", "displacement", 250)
    run_together(tmp_path, [rect, tetra])
    assert_equals_reference(rect, tmp_path / "rect")
    assert_equals_reference(tetra, tmp_path / "tetra")
    assert sum(summary(tmp_path / "rect")["lost_readings"].values()) > 0


def test_bearing_equals_reference_in_2d_and_3d(tmp_path: Path) -> None:
    rect = law_spec(tmp_path, "rect", "rectangle_2d", "bearing", 300, noise={"position_sigma": 0.02},
                    delay={"steps": 1}, loss={"probability": 0.1})
    tetra = law_spec(tmp_path, "tetra", "tetrahedron_3d", "bearing", 250)
    run_together(tmp_path, [rect, tetra])
    assert_equals_reference(rect, tmp_path / "rect")
    assert_equals_reference(tetra, tmp_path / "tetra")


def test_orientation_alignment_exchanges_state_and_equals_reference(tmp_path: Path) -> None:
    """The law that exchanges state (orientation estimates and bearings) with every position: with
    delay the exchange is as old as the reading, with loss it is held with it."""
    plain = law_spec(tmp_path, "plain", "rectangle_2d", "orientation-alignment", 300,
                     agents={3: {"frame_deg": 40.0}, 4: {"frame_deg": -25.0}})
    rough = law_spec(tmp_path, "rough", "rectangle_2d", "orientation-alignment", 300, noise={"position_sigma": 0.02},
                     delay={"steps": 2}, loss={"probability": 0.2}, agents={3: {"frame_deg": 40.0}})
    run_together(tmp_path, [plain, rough])
    assert_equals_reference(plain, tmp_path / "plain")
    assert_equals_reference(rough, tmp_path / "rough")
    assert sum(summary(tmp_path / "rough")["lost_readings"].values()) > 0


USER_LAW = '''
"""A user's law, outside the project: displacement consensus with its own parameter."""

from typing import ClassVar

from formation.law import Law, Tables
from formation.laws.displacement import desired_vectors
from formation.registry import Parameter


class Pull(Law):
    summary: ClassVar[str] = "displacement consensus, gain 'pull'"
    parameters: ClassVar[tuple[Parameter, ...]] = (Parameter("pull", 0.5, "positive", "1/s", "gain"),)
    compass: ClassVar[str] = "every-agent"
    needs_target: ClassVar[bool] = True

    def tables(self, model, target):
        return Tables({"desired": desired_vectors(model, target)}, {})

    def batch(self, tables, z, valid, exchange, neighbour_exchange):
        err = z - tables.slots["desired"]
        acc = err[:, 0, :]
        for s in range(1, err.shape[1]):
            acc = acc + err[:, s, :]
        return self.values["pull"] * acc, exchange

    def agent(self, tables, z, exchange, neighbour_exchange):
        want = tables.slots["desired"]
        acc = [z[0][a] - want[0][a] for a in range(len(z[0]))]
        for s in range(1, len(z)):
            acc = [acc[a] + (z[s][a] - want[s][a]) for a in range(len(acc))]
        return [self.values["pull"] * x for x in acc], exchange
'''


def test_a_users_law_in_a_file_outside_the_project_runs_with_simulate_and_run(tmp_path: Path) -> None:
    work = tmp_path / "mywork"
    (work / "laws").mkdir(parents=True)
    (work / "laws" / "pull.py").write_text(textwrap.dedent(USER_LAW))
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": "laws/pull.py:Pull", "pull": 0.8}
    doc["run"]["duration"] = 3.0
    (work / "spec.toml").write_text(dumps(doc))

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(formation(*args), cwd=tmp_path, capture_output=True, text=True, timeout=180,
                              check=False)

    checked = cli("check-law", "mywork/laws/pull.py:Pull")
    assert checked.returncode == 0, checked.stdout + checked.stderr
    done = cli("simulate", "mywork/spec.toml", "--out", "sim", "--no-record", "--quiet")
    assert done.returncode == 0, done.stderr
    port = str(free_port(within=PORTS))
    done = cli("run", "mywork/spec.toml", "--out", "run", "--no-record", "--quiet", "--port", port)
    assert done.returncode == 0, done.stderr
    _, p_sim, _ = trajectory(tmp_path / "sim")
    _, p_run, _ = trajectory(tmp_path / "run")
    np.testing.assert_array_equal(p_run, p_sim)
    # its parameter got through: the same operations as the shipped displacement law at gain 0.8
    doc["control"] = {"law": "displacement", "shape_gain": 0.8}
    (work / "same.toml").write_text(dumps(doc))
    assert cli("simulate", "mywork/same.toml", "--out", "same", "--no-record", "--quiet").returncode == 0
    np.testing.assert_array_equal(p_sim, trajectory(tmp_path / "same")[1])
    assert float(np.max(np.abs(p_sim[-1] - p_sim[0]))) > 0.1
    # the output directories stay self-contained: the copy of the spec still finds the law
    for out in ("sim", "run"):
        assert (tmp_path / out / "laws" / "pull.py").read_text() == (work / "laws" / "pull.py").read_text()
        assert cli("check", f"{out}/spec.toml").returncode == 0


def test_a_law_by_dotted_path_runs_with_simulate_and_run(tmp_path: Path) -> None:
    """``tests.laws_for_tests:HalfDisplacement`` (importable from the working directory, as every
    process of the run is started there): ``formation simulate`` and ``formation run`` give the
    same trajectory, and it is the shipped displacement law's at half the gain (0.5 is a power of
    two, so halving the command or the gain gives the same floats)."""
    from tests.conftest import ROOT

    spec = law_spec(tmp_path, "dotted", "rectangle_2d", "tests.laws_for_tests:HalfDisplacement", 300)
    half = law_spec(tmp_path, "half", "rectangle_2d", "displacement", 300)
    doc = spec_dict("rectangle_2d")
    doc["control"] = {"law": "displacement", "shape_gain": 0.5}
    doc["run"]["duration"] = 300 * doc["run"]["dt"]
    half.write_text(dumps(doc))

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(formation(*args), cwd=ROOT, capture_output=True, text=True, timeout=180, check=False)

    done = cli("simulate", str(spec), "--out", str(tmp_path / "sim"), "--no-record", "--quiet")
    assert done.returncode == 0, done.stderr
    done = cli("run", str(spec), "--out", str(tmp_path / "run"), "--no-record", "--quiet",
               "--port", str(free_port(within=PORTS)))
    assert done.returncode == 0, done.stderr
    assert cli("simulate", str(half), "--out", str(tmp_path / "half"), "--no-record", "--quiet").returncode == 0
    p_sim, p_run, p_half = (trajectory(tmp_path / out)[1] for out in ("sim", "run", "half"))
    np.testing.assert_array_equal(p_run, p_sim)
    np.testing.assert_array_equal(p_sim, p_half)
    assert float(np.max(np.abs(p_sim[-1] - p_sim[0]))) > 0.05  # the agents did move
