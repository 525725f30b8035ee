"""``formation sweep --dynamics``: the robot model is an axis, predicted per model, compared in the report.

Real sweeps through the CLI (reference backend). Expected values come from theory: the unicycle's
projected points are single integrators to first order (the same predictions, which its measured
rates must meet), the double integrator's delayed loop goes through its sampled plant (stable
without delay, unstable at one tick with k_v = 10: docs/theory.md), and the single integrator's
rows must not change when other models join the sweep.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from formation.plugins import robot_of
from tests.conftest import SPECS
from tests.test_sweep_laws import rows, sweep


def test_models_side_by_side(tmp_path: Path) -> None:
    every = tmp_path / "every"
    done = sweep(every, "--dynamics", "single-integrator,unicycle,double-integrator", "--delay", "0,1")
    assert done.returncode == 0, done.stderr
    got = rows(every)
    assert len(got) == 3 * 2
    by = {(r["dynamics"], int(r["delay"])): r for r in got}
    for delay in (0, 1):
        single, uni = by["single-integrator", delay], by["unicycle", delay]
        assert uni["predicted_rate"] == single["predicted_rate"]
        assert uni["converged"] == "true"
        assert float(uni["measured_rate"]) == pytest.approx(float(uni["predicted_rate"]), rel=0.05)
    di0, di1 = by["double-integrator", 0], by["double-integrator", 1]
    assert di0["converged"] == "true"
    assert di0["predicted_stable"] == "true"
    assert float(di0["measured_rate"]) == pytest.approx(float(di0["predicted_rate"]), rel=0.05)
    assert di1["predicted_stable"] == "false"
    assert di1["converged"] == "false"
    assert di1["stable"] == "false"
    # the single integrator alone gives the same rows: the other models change nothing of its own
    alone = tmp_path / "alone"
    done = sweep(alone, "--delay", "0,1")
    assert done.returncode == 0, done.stderr
    assert rows(alone) == [r for r in got if r["dynamics"] == "single-integrator"]
    report = (every / "report.md").read_text()
    assert "## 6. Robot models compared" in report
    assert "| 0 | double-integrator" not in report
    assert "(agrees)" in report
    assert "## 6. Robot models compared" not in (alone / "report.md").read_text()


@pytest.mark.parametrize(("spec", "axis", "message"), [
    ("rectangle_2d", "single-integrator,unicycl",
     "formation: error: --dynamics: expected one of single-integrator, unicycle, double-integrator, got 'unicycl'; "
     "did you mean 'unicycle'?\n"),
    ("tetrahedron_3d", "double-integrator,unicycle",
     "formation: error: --dynamics: 'unicycle' cannot run spec 'tetrahedron-3d': model 'unicycle' exists in 2-D "
     "only, got dimension = 3\n"),
])
def test_a_model_that_cannot_run_is_one_line(tmp_path: Path, spec: str, axis: str, message: str) -> None:
    done = sweep(tmp_path / "x", "--dynamics", axis, spec=SPECS / f"{spec}.toml")
    assert done.returncode == 2
    assert done.stderr == message
    assert not (tmp_path / "x").exists()


def test_a_points_model_reaches_the_runs_spec_and_its_toml() -> None:
    """The zenoh backend hands each run its spec as TOML: the model, its parameters (a limit of
    inf included) and the initial headings survive the round trip; a model without a heading
    drops them."""
    import math
    import tomllib
    from dataclasses import replace

    from experiments.grid import NO_PATTERN, Point, apply_point
    from formation.plugins import load_spec, parse_spec, with_dynamics
    from formation.spec_toml import dump_spec

    spec = with_dynamics(load_spec(SPECS / "rectangle_2d.toml"), "unicycle", projection_distance=0.4,
                                                                 max_turn_rate=3.0)
    spec = replace(spec, agents=tuple(replace(a, heading_deg=10.0 * a.id) if a.id > 2 else a for a in spec.agents))
    assert robot_of(spec).values["max_forward_speed"] == math.inf
    back = parse_spec(tomllib.loads(dump_spec(spec)))
    assert replace(back, source=None) == replace(spec, source=None)
    point = Point(0.0, 0, 0.0, 0.0, NO_PATTERN, 1.0, 0.01, "sun2017", "double-integrator")
    run = apply_point(spec, point, 3, None)
    assert run.dynamics.model == "double-integrator"
    assert all(a.heading_deg is None for a in run.agents)
    same = apply_point(spec, replace(point, dynamics="unicycle"), 3, None)
    assert same.dynamics == spec.dynamics  # the spec's own model keeps its parameters
    assert [a.heading_deg for a in same.agents] == [None, None, 30.0, 40.0]
