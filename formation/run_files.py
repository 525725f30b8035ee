"""A run's output directory read back: ``summary.json``, ``trajectory.npz`` and its spec.

What ``formation plot``, the figures and ``formation bag`` work on (``formation view`` only needs
the directory). A run whose coordinator died left ``trajectory.stream``: its rows become
``trajectory.npz`` first (:func:`formation.trajectory_stream.salvage`).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.errors import UsageError
from formation.model import FormationModel, compile_model
from formation.outputs import SPEC_COPY, SUMMARY, TRAJECTORY
from formation.plugins import load_spec

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Run:
    """A run read back: ``t`` (T,) s, ``p`` (T, n, d) m world positions, ``state`` (T, n, S) the
    robot's state beyond position (None when S = 0), the summary (``{}`` when the directory has
    none and none was required), and the compiled model."""

    t: FloatArray
    p: FloatArray
    summary: dict[str, Any]
    model: FormationModel
    state: FloatArray | None = None


def run_dir(path: str) -> Path:
    """``path`` as a run directory; a one-line usage error when it is not a directory."""
    d = Path(path)
    if not d.is_dir():
        raise UsageError(f"{path}: no such directory (expected the --out DIR of formation run/simulate)")
    return d


def find_spec(out: Path, summary: dict[str, Any], given: str | None) -> Path:
    """The spec of the run in ``out``: ``given``, else ``out/spec.toml``, else ``summary['spec_path']``."""
    if given is not None:
        return Path(given)
    if (out / SPEC_COPY).is_file():
        return out / SPEC_COPY
    recorded = summary.get("spec_path")
    if isinstance(recorded, str):
        p = Path(recorded)
        return p if p.is_absolute() else out / p
    raise UsageError(f"{out}: cannot find the run's spec (no {SPEC_COPY} and summary.json has no spec_path); "
                     "pass --spec SPEC")


def _summary(out: Path, path: str, required: bool) -> dict[str, Any]:
    try:
        summary: dict[str, Any] = json.loads((out / SUMMARY).read_text())
    except FileNotFoundError:
        if not required:
            return {}
        raise UsageError(f"{path}: no {SUMMARY} (expected the --out DIR of formation run/simulate)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        if not required:
            return {}
        raise UsageError(f"{out / SUMMARY}: not valid JSON ({err})") from None
    return summary


def load_run(path: str, spec_path: str | None = None, *, summary_required: bool = True) -> Run:
    """Read a run directory into a :class:`Run` (one-line errors on bad input): its trajectory with
    the robot's state, and its spec (``spec_path``, else the run's copy, else the summary's path)."""
    out = run_dir(path)
    from formation.trajectory_stream import salvage

    salvage(out)  # a coordinator that died left trajectory.stream: its rows become trajectory.npz
    summary = _summary(out, path, summary_required)
    try:
        with np.load(out / TRAJECTORY) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except FileNotFoundError:
        raise UsageError(f"{path}: no {TRAJECTORY} (expected the --out DIR of a finished formation run/simulate)"
                         ) from None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise UsageError(f"{out / TRAJECTORY}: unreadable ({err})") from None
    missing = [k for k in ("t", "p", "ids") if k not in arrays]
    if missing:
        raise UsageError(f"{out / TRAJECTORY}: no array {missing[0]!r} (expected t, p, ids)")
    t, p, ids = arrays["t"].astype(np.float64), arrays["p"].astype(np.float64), arrays["ids"]
    spec_file = find_spec(out, summary, spec_path)
    model = compile_model(load_spec(spec_file))
    spec = model.spec
    if [int(i) for i in ids] != [int(i) for i in model.ids] or p.ndim != 3 or p.shape[1:] != (model.n, model.d):
        raise UsageError(f"--spec: {spec_file} (agents {list(spec.ids)}, {spec.dimension}-D) does not match the run "
                         f"in {path} (agents {[int(i) for i in ids]}, positions {tuple(p.shape)})")
    if t.shape != (p.shape[0],) or len(t) == 0:
        raise UsageError(f"{out / TRAJECTORY}: t has shape {t.shape}, expected ({p.shape[0]},) with at least one tick")
    state = None
    width, name = model.robot.width, model.robot.dynamics.state_name
    if width:
        if name not in arrays:
            raise UsageError(f"{out / TRAJECTORY}: no array {name!r} (the robot model's state)")
        state = arrays[name].astype(np.float64).reshape(len(t), model.n, width)
    return Run(t=t, p=p, summary=summary, model=model, state=state)
