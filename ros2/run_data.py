"""A finished run read back for ``formation bag``: ``trajectory.npz`` and the run's spec.

(``recording.run_files`` reads the same files for the figures; this package may not import it,
being of the same layer, so it reads them here, with the state beyond position too.)
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formation.errors import UsageError
from formation.model import FormationModel, compile_model
from formation.outputs import SPEC_COPY, SUMMARY, TRAJECTORY
from formation.plugins import load_spec

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RunData:
    """``t`` (T,) s, ``p`` (T, n, d) m world positions, ``state`` (T, n, S) the robot's state beyond
    position (None when S = 0), and the run's compiled model."""

    t: FloatArray
    p: FloatArray
    state: FloatArray | None
    model: FormationModel


def _spec_path(out: Path, given: str | None) -> Path:
    if given is not None:
        return Path(given)
    if (out / SPEC_COPY).is_file():
        return out / SPEC_COPY
    try:
        recorded = json.loads((out / SUMMARY).read_text()).get("spec_path")
    except (OSError, ValueError, AttributeError):
        recorded = None
    if isinstance(recorded, str):
        p = Path(recorded)
        return p if p.is_absolute() else out / p
    raise UsageError(f"{out}: cannot find the run's spec (no {SPEC_COPY}, no spec_path in {SUMMARY}); pass --spec SPEC")


def load_run_data(path: str, spec: str | None = None) -> RunData:
    """Read run directory ``path``; one-line :class:`UsageError` on bad input."""
    out = Path(path)
    if not out.is_dir():
        raise UsageError(f"{path}: no such directory (expected the --out DIR of formation run/simulate)")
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
    spec_file = _spec_path(out, spec)
    model = compile_model(load_spec(spec_file))
    t, p, ids = arrays["t"].astype(np.float64), arrays["p"].astype(np.float64), arrays["ids"]
    if [int(i) for i in ids] != [int(i) for i in model.ids] or p.ndim != 3 or p.shape[1:] != (model.n, model.d):
        raise UsageError(f"--spec: {spec_file} (agents {[int(i) for i in model.ids]}, {model.d}-D) does not match "
                         f"the run in {path} (agents {[int(i) for i in ids]}, positions {tuple(p.shape)})")
    if t.shape != (p.shape[0],) or len(t) == 0:
        raise UsageError(f"{out / TRAJECTORY}: t has shape {t.shape}, expected ({p.shape[0]},) with at least one tick")
    from ros2.messages import RobotView

    state = None
    view = RobotView(model)
    if view.width:
        name = view.state_name or ""
        if name not in arrays:
            raise UsageError(f"{out / TRAJECTORY}: no array {name!r} (the robot model's state)")
        state = arrays[name].astype(np.float64).reshape(len(t), model.n, view.width)
    return RunData(t=t, p=p, state=state, model=model)
