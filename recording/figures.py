"""Paper-style figures of a run (``formation plot``), drawn with matplotlib's Agg backend.

From ``DIR/summary.json`` and ``DIR/trajectory.npz`` (plus the spec, for the edges):

* ``trajectories.png``: each agent's path, initial positions as circles and final ones as
  squares, the initial formation dotted blue and the final one solid red (magenta in 3-D, as in
  the paper's Fig. 6), orientation edges of the final formation thicker, the centroid as a
  black star (its path as a red line in 3-D); legend, axis labels, equal aspect.
* ``errors.png``: ``|e_k(t)|`` of every edge and ``|phi(t)|`` (degrees) of every orientation edge
  on a log scale, with the predicted exponential rate (``summary.json``'s
  ``predicted_rate_discrete``) drawn as a dashed reference line.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.metrics import distance_errors, orientation_errors_deg
from formation.outputs import atomic_output
from formation.run_files import Run

FloatArray = NDArray[np.float64]

#: Colours of the paper's figures.
INITIAL_FORMATION = "tab:blue"
FINAL_FORMATION_2D = "tab:red"
FINAL_FORMATION_3D = "magenta"
CENTROID = "black"
#: Errors below this are rounding noise; the log plots are clipped there.
FLOOR = 1e-16
#: Errors (m or deg) this small are rounding: the error plot's time axis stops soon after.
ROUNDING = 1e-13


def _save(fig: Any, path: Path) -> Path:
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=150, format="png")
    return path


def _agent_colour(k: int) -> tuple[float, float, float]:
    from recording.entities import PALETTE

    r, g, b = PALETTE[k % len(PALETTE)]
    return (r / 255, g / 255, b / 255)


def _formation_lines(ax: Any, p: FloatArray, edges: NDArray[np.int64], **style: Any) -> None:
    for k, (a, b) in enumerate(edges):
        seg = p[[a, b]].T
        ax.plot(*seg, **(style if k == 0 else {**style, "label": None}))


def plot_trajectories(run: Run, path: Path) -> Path:
    """Write the trajectory figure (2-D or 3-D) to ``path``."""
    return _save(trajectory_figure(run), path)


def trajectory_figure(run: Run) -> Any:
    """The trajectory figure (a :class:`matplotlib.figure.Figure`, 2-D or 3-D axes)."""
    from matplotlib.figure import Figure

    model, p = run.model, run.p
    d = model.d
    ids = [int(i) for i in model.ids]
    fig = Figure(figsize=(7.0, 6.0) if d == 2 else (7.5, 7.0), layout="constrained")
    ax: Any = fig.add_subplot(projection="3d" if d == 3 else None)
    final_colour = FINAL_FORMATION_2D if d == 2 else FINAL_FORMATION_3D
    for k, agent_id in enumerate(ids):
        ax.plot(*p[:, k].T, color=_agent_colour(k), lw=1.2, label=f"agent {agent_id}")
    _formation_lines(ax, p[0], model.edges, color=INITIAL_FORMATION, ls=":", lw=1.5, label="initial formation")
    _formation_lines(ax, p[-1], model.edges, color=final_colour, ls="-", lw=1.5, label="final formation")
    if model.orient_edges.shape[0]:
        _formation_lines(ax, p[-1], model.orient_edges, color=final_colour, ls="-", lw=3.5,
                         label="orientation edge")
    ax.scatter(*p[0].T, s=60, marker="o", facecolors="white", edgecolors="black", zorder=5, label="initial position")
    ax.scatter(*p[-1].T, s=60, marker="s", facecolors="black", edgecolors="black", zorder=5, label="final position")
    centroid = p.mean(axis=1)
    if d == 3:
        ax.plot(*centroid.T, color="red", lw=2.0, label="centroid path")
    ax.scatter(*centroid[-1], s=220, marker="*", color=CENTROID, zorder=6, label="centroid")
    for k, agent_id in enumerate(ids):
        ax.text(*(p[0, k]), f" {agent_id}", color=_agent_colour(k), fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if d == 3:
        ax.set_zlabel("z (m)")
        lo, hi = p.reshape(-1, 3).min(axis=0), p.reshape(-1, 3).max(axis=0)
        mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-9) * 1.05
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_box_aspect((1, 1, 1))
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    ax.set_title(f"{run.summary.get('spec', model.spec.name)}: trajectories ({run.summary.get('backend', '?')})")
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    return fig


def rate_anchor(t: FloatArray, err: FloatArray) -> tuple[float, float] | None:
    """``(t0, err(t0))`` where the reference line starts: the first sample below 1e-2 of the initial error.

    That is where the linear (exponential) regime begins (the window of
    :func:`formation.metrics.measured_rate`); ``None`` if the error never gets that small.
    """
    if err.size == 0 or not np.isfinite(err[0]) or err[0] <= 0:
        return None
    below = np.flatnonzero(err < 1e-2 * err[0])
    if below.size == 0:
        return None
    k = int(below[0])
    return float(t[k]), float(err[k])


def _reference_line(ax: Any, t: FloatArray, err: FloatArray, rate: float | None) -> None:
    if rate is None or not np.isfinite(rate) or rate <= 0:
        return
    anchor = rate_anchor(t, err)
    if anchor is None:
        return
    t0, e0 = anchor
    line = e0 * np.exp(-rate * (t - t0))
    keep = line >= FLOOR
    ax.plot(t[keep], line[keep], "k--", lw=1.3, label=f"predicted rate {rate:.4g} 1/s")


def plot_errors(run: Run, path: Path) -> Path:
    """Write the error figure (distance errors; orientation errors if any) to ``path``."""
    return _save(error_figure(run), path)


def error_figure(run: Run) -> Any:
    """The error figure: log-scale distance errors (and orientation errors) with the predicted rate."""
    from matplotlib.figure import Figure

    model, t, p = run.model, run.t, run.p
    ids = [int(i) for i in model.ids]
    rate = run.summary.get("predicted_rate_discrete")
    oriented = model.orient_edges.shape[0] > 0
    fig = Figure(figsize=(7.5, 6.5 if oriented else 4.0), layout="constrained")
    axes = fig.subplots(2 if oriented else 1, 1, sharex=True, squeeze=False)[:, 0]
    e = np.abs(distance_errors(model, p))  # (T, m)
    ax = axes[0]
    for k, (a, b) in enumerate(model.edges):
        ax.semilogy(t, np.maximum(e[:, k], FLOOR), lw=1.2, label=f"$|e_{{{ids[a]}{ids[b]}}}|$")
    _reference_line(ax, t, e.max(axis=1), rate)
    ax.set_ylabel("distance error |e_k| (m)")
    ax.set_title(f"{run.summary.get('spec', model.spec.name)}: distance errors $e_k = |p_j - p_i| - d_k$")
    phi: FloatArray | None = None
    if oriented:
        phi = np.abs(orientation_errors_deg(model, p))  # (T, mo)
        ax = axes[1]
        for k, (a, b) in enumerate(model.orient_edges):
            ax.semilogy(t, np.maximum(phi[:, k], FLOOR), lw=1.2, label=rf"$|\phi_{{{ids[a]}{ids[b]}}}|$")
        _reference_line(ax, t, phi.max(axis=1), rate)
        ax.set_ylabel("orientation error |phi| (deg)")
        ax.set_title("orientation error: angle between $p_j - p_i$ and the desired vector")
    measured = run.summary.get("measured_rate")
    lowest = [float(np.min(np.maximum(e, FLOOR)))]
    if phi is not None:
        lowest.append(float(np.min(np.maximum(phi, FLOOR))))
    for ax, low in zip(axes, lowest, strict=True):
        ax.grid(True, which="both", alpha=0.3)
        ax.set_ylim(bottom=max(FLOOR, low / 10))
        ax.legend(loc="upper right", fontsize=8, title=None if measured is None else
                  f"measured rate {float(measured):.4g} 1/s", title_fontsize=8)
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(0.0, _time_span(t, e, phi))
    return fig


def _time_span(t: FloatArray, e: FloatArray, phi: FloatArray | None) -> float:
    """The x range worth showing: until every error has reached rounding level (plus 30 %), else all."""
    worst = e.max(axis=1) if phi is None else np.maximum(e.max(axis=1), phi.max(axis=1))
    done = np.flatnonzero(worst <= ROUNDING)
    end = float(t[-1])
    if done.size and t[done[0]] > 0:
        end = min(end, 1.3 * float(t[done[0]]))
    return end


def write_figures(run: Run, out: Path) -> Sequence[Path]:
    """All figures of ``run`` into the directory ``out`` (created); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    out.mkdir(parents=True, exist_ok=True)
    return [plot_trajectories(run, out / "trajectories.png"), plot_errors(run, out / "errors.png")]


#: The paper's examples (spec files under specs/) that ``python -m recording.figures`` draws.
PAPER_SPECS = ("rectangle_2d", "rectangle_2d_shape_only", "tetrahedron_3d")


def paper_figures(specs_dir: Path, out: Path) -> list[Path]:
    """Simulate the paper's examples (full length, no recording) and write ``out/<spec>_{trajectories,errors}.png``."""
    import tempfile

    from formation.cli import main as formation_main
    from formation.run_files import load_run

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in PAPER_SPECS:
            spec = specs_dir / f"{name}.toml"
            run_dir = Path(tmp) / name
            code = formation_main(["simulate", str(spec), "--out", str(run_dir), "--quiet", "--no-record"])
            if code != 0:
                raise SystemExit(code)
            run = load_run(str(run_dir), str(spec))
            written.append(plot_trajectories(run, out / f"{name}_trajectories.png"))
            written.append(plot_errors(run, out / f"{name}_errors.png"))
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m recording.figures [--specs specs] [--out docs/img]``: the README's figures."""
    import argparse

    import matplotlib

    matplotlib.use("Agg")
    ap = argparse.ArgumentParser(prog="python -m recording.figures", description=main.__doc__)
    ap.add_argument("--specs", default="specs", help="directory of the paper's spec files (default specs)")
    ap.add_argument("--out", default="docs/img", help="where to write the PNGs (default docs/img)")
    args = ap.parse_args(argv)
    for path in paper_figures(Path(args.specs), Path(args.out)):
        print(path)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
