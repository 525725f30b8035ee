"""Sweep axes, points, spec round trip and the resumable results store (no processes)."""

from __future__ import annotations

import csv
import fcntl
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from experiments.grid import NO_PATTERN, Point, apply_point, misalign, parse_axes
from experiments.results import COLUMNS, KEY_COLUMNS, LOCK, ResultStore, RunKey, format_cell
from formation.errors import UsageError
from formation.plugins import load_spec, parse_spec
from formation.spec_toml import dump_spec

SPECS = Path(__file__).resolve().parent.parent / "specs"
RECTANGLE = SPECS / "rectangle_2d.toml"
AXES = ("noise", "delay", "loss", "misalign_deg", "misalign_pattern", "gain", "dt")
NONE: dict[str, str | None] = dict.fromkeys(AXES)


def _axes(**given: str) -> list[Point]:
    return parse_axes(load_spec(RECTANGLE), **{**NONE, **given}).points()


def test_grid_is_the_cartesian_product_with_spec_defaults() -> None:
    points = _axes(noise="0,0.01,0.1", delay="0,5", misalign_deg="0,2", misalign_pattern="alternating,uniform")
    # compass error 0 is one run whatever the pattern: 3 noises x 2 delays x (1 + 2 x 1) compass settings
    assert len(points) == 3 * 2 * 3
    assert points == sorted(points)
    assert {p.misalign_pattern for p in points if p.misalign_deg == 0.0} == {NO_PATTERN}
    assert {(p.loss, p.gain, p.dt) for p in points} == {(0.0, 1.0, 0.01)}  # the spec's values
    assert _axes(noise="0.1,0.1,0.01") == _axes(noise="0.01,0.1")  # duplicates dropped


@pytest.mark.parametrize(("given", "message"), [
    ({"noise": "0,-0.1"}, r"^--noise: expected noise std-devs >= 0 \(m\), got -0.1$"),
    ({"noise": "0,,1"}, r"^--noise: expected a comma-separated list of noise std-devs >= 0 \(m\), got '0,,1'$"),
    ({"noise": "nan"}, r"^--noise: expected noise std-devs >= 0 \(m\), got nan$"),
    ({"delay": "0,2.5"}, r"^--delay: expected a comma-separated list of delays in ticks, .*got '2.5'$"),
    ({"delay": "-1"}, r"^--delay: expected delays in ticks, integers in \[0, 10000\], got -1$"),
    ({"loss": "1.5"}, r"^--loss: expected loss probabilities in \[0, 1\], got 1.5$"),
    ({"gain": "0"}, r"^--gain: expected gain factors > 0, got 0$"),
    ({"dt": "x"}, r"^--dt: expected a comma-separated list of control periods > 0 \(s\), got 'x'$"),
    ({"misalign_pattern": "random"}, r"^--misalign-pattern: expected one of alternating, uniform, got 'random'$"),
    ({"misalign_pattern": "uniform,alternatin"},
     r"^--misalign-pattern: expected one of alternating, uniform, got 'alternatin'; did you mean 'alternating'\?$"),
])
def test_bad_axis_values_are_one_line_usage_errors(given: dict[str, str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        _axes(**given)


def test_compass_error_on_a_shape_only_spec_is_refused() -> None:
    with pytest.raises(UsageError, match=r"^--misalign-deg: under sun2017 no agent of spec 'rectangle-2d-shape-only' "
                                         r"has a compass \(shape-only control\)"):
        parse_axes(load_spec(SPECS / "rectangle_2d_shape_only.toml"), **{**NONE, "misalign_deg": "0,2"})


def test_a_point_becomes_a_validated_spec() -> None:
    spec = load_spec(RECTANGLE)
    point = Point(0.05, 3, 0.2, 2.0, "alternating", 1.5, 0.005, "sun2017")
    run = apply_point(spec, point, seed=7, duration=12.0)
    assert (run.noise.position_sigma, run.delay.steps, run.loss.probability) == (0.05, 3, 0.2)
    assert (run.control.shape_gain, run.control.orientation_gain) == (1.5, 1.5)
    assert (run.run.dt, run.run.seed, run.run.duration, run.run.ticks) == (0.005, 7, 12.0, 2400)
    assert {a.id: a.frame_deg for a in run.agents} == {1: 2.0, 2: -2.0, 3: None, 4: None}
    assert apply_point(spec, replace(point, misalign_deg=0.0), 0, None).run.duration == spec.run.duration
    with pytest.raises(UsageError, match=r"^--dt: dt = 20 s is longer than the run \(10 s\)$"):
        apply_point(spec, replace(point, dt=20.0), 0, 10.0)


@pytest.mark.parametrize("name", ["rectangle_2d.toml", "rectangle_2d_shape_only.toml", "tetrahedron_3d.toml"])
def test_spec_written_back_to_toml_reads_as_the_same_spec(name: str) -> None:
    spec = load_spec(SPECS / name)
    if spec.orientation:
        spec = misalign(spec, 1.25, "alternating")
    spec = replace(spec, description='quotes " and \\ and ünïcode', source=None)
    assert parse_spec(tomllib.loads(dump_spec(spec))) == spec


def _key(seed: int, noise: float = 0.0) -> RunKey:
    return RunKey("reference", Point(noise, 0, 0.0, 0.0, NO_PATTERN, 1.0, 0.01, "sun2017"), 60.0, seed)


def _cells(value: float) -> dict[str, str]:
    return {c: format_cell(value) for c in COLUMNS if c not in KEY_COLUMNS and c != "spec"}


def test_results_are_appended_at_once_resumed_and_sorted(tmp_path: Path) -> None:
    spec = load_spec(RECTANGLE)
    with ResultStore(tmp_path, spec) as store:
        store.add(_key(2), _cells(0.5), 1.0)
        store.add(_key(0, noise=0.1), _cells(0.25), 1.0)
        # flushed row by row: another reader sees both rows before the store is closed
        lines = (tmp_path / "results.csv").read_text().splitlines()
        assert len(lines) == 3
        assert lines[0] == ",".join(COLUMNS)
    with (tmp_path / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["noise"], r["seed"]) for r in rows] == [("0.0", "2"), ("0.1", "0")]  # sorted by key
    assert [r["rms_distance_error"] for r in rows] == ["0.5", "0.25"]
    assert (tmp_path / "timings.csv").read_text().splitlines()[0] == ",".join((*KEY_COLUMNS, "wall_time_s", "worker"))
    # an interrupted write leaves a partial last line: it is dropped, the rest is kept
    with (tmp_path / "results.csv").open("a") as f:
        f.write("rectangle-2d,reference,0.0,0,0.0")
    with ResultStore(tmp_path, spec) as store:
        assert store.done == {_key(2).as_tuple(), _key(0, noise=0.1).as_tuple()}
        store.add(_key(2), _cells(9.0), 1.0)  # already there: ignored
    assert (tmp_path / "results.csv").read_text().count("\n") == 3


def test_timings_of_an_older_sweep_get_the_worker_column_and_resume(tmp_path: Path) -> None:
    spec = load_spec(RECTANGLE)
    with ResultStore(tmp_path, spec) as store:
        store.add(_key(0), _cells(1.0), 1.5, "w1@host")
    # the file as the sweep wrote it before timings.csv named workers
    old_header = ",".join((*KEY_COLUMNS, "wall_time_s"))
    row = ",".join([*_key(0).cells().values(), "1.5"])
    (tmp_path / "timings.csv").write_text(f"{old_header}\n{row}\n")
    with ResultStore(tmp_path, spec) as store:
        assert store.done == {_key(0).as_tuple()}
        store.add(_key(1), _cells(2.0), 2.5, "w2@host")
    lines = (tmp_path / "timings.csv").read_text().splitlines()
    assert lines == [old_header + ",worker", row + ",", ",".join([*_key(1).cells().values(), "2.5", "w2@host"])]


def test_key_columns_and_typed_keys_come_from_the_point_fields() -> None:
    from experiments.results import key_of

    # the public columns (docs/sweeps.md), in the order rows sort by
    documented = ("backend", "noise", "delay", "loss", "misalign_deg", "misalign_pattern", "gain", "dt", "law",
                  "dynamics", "duration", "seed")
    assert documented == KEY_COLUMNS
    key = RunKey("zenoh", Point(0.05, 3, 0.2, 2.0, "uniform", 1.5, 0.005, "bearing", "unicycle"), 12.0, 7)
    assert key_of(key.cells()) == key.as_tuple() == ("zenoh", 0.05, 3, 0.2, 2.0, "uniform", 1.5, 0.005, "bearing",
                                                     "unicycle", 12.0, 7)
    assert [type(v) for v in key.as_tuple()] == [str, float, int, float, float, str, float, float, str, str, float,
                                                 int]


def test_a_directory_of_another_spec_or_in_use_is_refused(tmp_path: Path) -> None:
    with ResultStore(tmp_path, load_spec(RECTANGLE)) as store:
        store.add(_key(0), _cells(1.0), 1.0)
    other = load_spec(SPECS / "rectangle_2d_shape_only.toml")
    with pytest.raises(UsageError, match=r"^--out: .* holds a sweep of another spec or version \('rectangle-2d'\)"):
        ResultStore(tmp_path, other).__enter__()
    with (tmp_path / LOCK).open("w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(UsageError, match=r"^--out: another formation sweep is writing "):
            ResultStore(tmp_path, load_spec(RECTANGLE)).__enter__()
    (tmp_path / "results.csv").write_text("a,b\n1,2\n")
    with pytest.raises(UsageError, match=r"results.csv: unexpected header 'a,b'"):
        ResultStore(tmp_path, load_spec(RECTANGLE)).__enter__()


def test_a_run_that_blows_up_is_marked_diverged() -> None:
    from experiments.predict import predict
    from experiments.runner import RunTask, run_reference
    from formation.analysis import analyse

    spec = load_spec(RECTANGLE)
    target = analyse(spec).target
    point = Point(0.0, 0, 0.0, 0.0, NO_PATTERN, 3.0, 0.01, "sun2017")  # dt * gain far beyond 2 / lambda_max
    varied = apply_point(spec, point, 0, None)
    predicted = predict(varied, target)
    assert predicted.stable is False
    assert predicted.rho is not None
    assert predicted.rho > 2.0
    outcome = run_reference(RunTask(RunKey("reference", point, 60.0, 0), varied, target, predicted))
    cells = outcome.cells
    assert (cells["diverged"], cells["stable"], cells["converged"]) == ("true", "false", "false")
    assert cells["rms_distance_error"] == "inf"
    assert cells["measured_rate"] == ""
