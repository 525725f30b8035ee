"""``formation plot``: the paper's three examples as figures, checked element by element."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.cli import main
from formation.run_files import load_run
from recording.figures import error_figure, trajectory_figure
from recording.screenshot import decode_png, distinct_colours
from tests.recording_support import ROOT

PAPER = ("rectangle_2d", "rectangle_2d_shape_only", "tetrahedron_3d")


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Full-length reference runs of the paper's examples (no recording: figures only)."""
    tmp = tmp_path_factory.mktemp("paper")
    out = {}
    for name in PAPER:
        d = tmp / name
        assert main(["simulate", str(ROOT / "specs" / f"{name}.toml"), "--out", str(d), "--quiet", "--no-record"]) == 0
        out[name] = d
    return out


@pytest.mark.parametrize("name", PAPER)
def test_plot_writes_the_figures(paper_runs: dict[str, Path], name: str, tmp_path: Path,
                                 cli: Callable[..., tuple[int, str, str]]) -> None:
    code, out, err = cli("plot", str(paper_runs[name]), "--spec", str(ROOT / "specs" / f"{name}.toml"),
                         "--out", str(tmp_path / "fig"))
    assert (code, err) == (0, "")
    assert out.splitlines() == [str(tmp_path / "fig" / "trajectories.png"), str(tmp_path / "fig" / "errors.png")]
    for png in ("trajectories.png", "errors.png"):
        img = decode_png((tmp_path / "fig" / png).read_bytes())
        assert img.shape[0] > 500
        assert img.shape[1] > 900
        assert distinct_colours(img) > 200  # drawn, not blank
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["errors.png", "trajectories.png"]


def _legend(ax: Any) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def _by_label(ax: Any, label: str) -> Any:
    for artist in [*ax.lines, *ax.collections]:
        if artist.get_label() == label:
            return artist
    raise AssertionError(f"no artist labelled {label!r}")


@pytest.mark.parametrize("name", ["rectangle_2d", "rectangle_2d_shape_only"])
def test_2d_trajectory_figure_follows_the_paper(paper_runs: dict[str, Path], name: str) -> None:
    run = load_run(str(paper_runs[name]), str(ROOT / "specs" / f"{name}.toml"))
    summary = json.loads((paper_runs[name] / "summary.json").read_text())
    fig = trajectory_figure(run)
    (ax,) = fig.axes
    labels = _legend(ax)
    for want in ("agent 1", "agent 4", "initial formation", "final formation", "initial position",
                 "final position", "centroid"):
        assert want in labels
    assert ("orientation edge" in labels) == (name == "rectangle_2d")
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
    assert ax.get_aspect() == 1.0
    initial = _by_label(ax, "initial position")
    final = _by_label(ax, "final position")
    assert initial.get_paths()[0].vertices.shape != final.get_paths()[0].vertices.shape  # circle vs square
    np.testing.assert_allclose(initial.get_offsets(), [[0, 0], [-1, 4], [5, 3], [3, 0]])  # the paper's start
    np.testing.assert_allclose(final.get_offsets(), summary["final_positions"])
    # Lemma 1: the centroid does not move; the star sits at the initial centroid (1.75, 1.75)
    np.testing.assert_allclose(_by_label(ax, "centroid").get_offsets(), [[1.75, 1.75]], atol=1e-9)
    dotted = _by_label(ax, "initial formation")
    assert dotted.get_linestyle() == ":"
    assert _by_label(ax, "final formation").get_linestyle() == "-"
    np.testing.assert_allclose(np.c_[dotted.get_xdata(), dotted.get_ydata()], [[0, 0], [-1, 4]])  # edge (1, 2)


def test_3d_trajectory_figure(paper_runs: dict[str, Path]) -> None:
    run = load_run(str(paper_runs["tetrahedron_3d"]), str(ROOT / "specs" / "tetrahedron_3d.toml"))
    (ax,) = trajectory_figure(run).axes
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("x (m)", "y (m)", "z (m)")
    spans = [np.diff(lim)[0] for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())]
    assert max(spans) == pytest.approx(min(spans))  # equal aspect
    labels = _legend(ax)
    assert {"initial formation", "final formation", "centroid", "centroid path", "initial position",
            "final position", "orientation edge"} <= set(labels)


@pytest.mark.parametrize("name", PAPER)
def test_error_figure_has_log_scale_and_the_predicted_rate(paper_runs: dict[str, Path], name: str) -> None:
    run = load_run(str(paper_runs[name]), str(ROOT / "specs" / f"{name}.toml"))
    rate = run.summary["predicted_rate_discrete"]
    fig = error_figure(run)
    oriented = name != "rectangle_2d_shape_only"
    assert len(fig.axes) == (2 if oriented else 1)
    for ax in fig.axes:
        assert ax.get_yscale() == "log"
        ref = next(line for line in ax.lines if line.get_label().startswith("predicted rate"))
        t, y = ref.get_xdata(), ref.get_ydata()
        assert (math.log(y[-1]) - math.log(y[0])) / (t[-1] - t[0]) == pytest.approx(-rate, rel=1e-9)
        assert ref.get_linestyle() == "--"
    edges = [line for line in fig.axes[0].lines if line.get_label().startswith("$|e_")]
    assert len(edges) == len(run.model.edges)


def test_plot_finds_the_spec_copy_in_the_run_dir(paper_runs: dict[str, Path], tmp_path: Path,
                                                 cli: Callable[..., tuple[int, str, str]]) -> None:
    run = tmp_path / "run"
    shutil.copytree(paper_runs["rectangle_2d"], run)
    shutil.copy(ROOT / "specs" / "rectangle_2d.toml", run / "spec.toml")
    code, out, err = cli("plot", str(run))
    assert (code, err) == (0, "")
    assert out.splitlines()[0] == str(run / "figures" / "trajectories.png")
    (run / "spec.toml").unlink()
    summary = json.loads((run / "summary.json").read_text())
    summary["spec_path"] = str(ROOT / "specs" / "rectangle_2d.toml")
    (run / "summary.json").write_text(json.dumps(summary))
    code, out, err = cli("plot", str(run), "--out", str(tmp_path / "f2"))
    assert (code, err) == (0, "")
    assert (tmp_path / "f2" / "errors.png").is_file()


def test_plot_errors_are_one_line(paper_runs: dict[str, Path], tmp_path: Path,
                                  cli: Callable[..., tuple[int, str, str]]) -> None:
    missing = tmp_path / "missing"
    code, out, err = cli("plot", str(missing))
    assert (code, out) == (2, "")
    assert err == f"formation: error: {missing}: no such directory (expected the --out DIR of formation run/simulate)\n"
    run = paper_runs["rectangle_2d"]
    bare = tmp_path / "bare"  # a run directory without its spec copy or recorded spec path
    shutil.copytree(run, bare)
    (bare / "spec.toml").unlink(missing_ok=True)
    summary = json.loads((bare / "summary.json").read_text())
    summary.pop("spec_path", None)
    (bare / "summary.json").write_text(json.dumps(summary))
    code, _, err = cli("plot", str(bare))
    assert code == 2
    assert err == (f"formation: error: {bare}: cannot find the run's spec (no spec.toml and summary.json has no "
                   "spec_path); pass --spec SPEC\n")
    code, _, err = cli("plot", str(run), "--spec", str(ROOT / "specs" / "tetrahedron_3d.toml"))
    assert code == 2
    assert err.startswith("formation: error: --spec: ")
    assert "does not match the run" in err
    assert err.count("\n") == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli("plot", str(empty))
    assert (code, err) == (2, f"formation: error: {empty}: no summary.json (expected the --out DIR of formation "
                                 "run/simulate)\n")
    code, _, err = cli("plot", str(run), "--spec", str(tmp_path / "nope.toml"))
    assert (code, err) == (2, f"formation: error: {tmp_path / 'nope.toml'}: no such file\n")
    assert not (run / "figures").exists()
