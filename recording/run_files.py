"""A run's output directory read back: ``summary.json``, ``trajectory.npz`` and its spec.

What ``formation plot`` and the figures work on (``formation view`` only needs the directory).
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
    """A run read back: ``t`` (T,) s, ``p`` (T, n, d) world positions, the summary dict, the model."""

    t: FloatArray
    p: FloatArray
    summary: dict[str, Any]
    model: FormationModel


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


def load_run(path: str, spec_path: str | None = None) -> Run:
    """Read a run directory into a :class:`Run` (one-line errors on bad input)."""
    out = run_dir(path)
    from formation.trajectory_stream import salvage

    salvage(out)  # a coordinator that died left trajectory.stream: its rows become trajectory.npz
    try:
        summary: dict[str, Any] = json.loads((out / SUMMARY).read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no {SUMMARY} (expected the --out DIR of formation run/simulate)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UsageError(f"{out / SUMMARY}: not valid JSON ({err})") from None
    try:
        with np.load(out / TRAJECTORY) as data:
            t, p, ids = np.asarray(data["t"], float), np.asarray(data["p"], float), np.asarray(data["ids"])
    except FileNotFoundError:
        raise UsageError(f"{path}: no {TRAJECTORY}") from None
    except (KeyError, ValueError, OSError, zipfile.BadZipFile) as err:
        raise UsageError(f"{out / TRAJECTORY}: unreadable ({err})") from None
    spec_file = find_spec(out, summary, spec_path)
    model = compile_model(load_spec(spec_file))
    spec = model.spec
    if [int(i) for i in ids] != [int(i) for i in model.ids] or p.ndim != 3 or p.shape[1:] != (model.n, model.d):
        raise UsageError(f"--spec: {spec_file} (agents {list(spec.ids)}, {spec.dimension}-D) does not match the run "
                         f"in {path} (agents {[int(i) for i in ids]}, positions {tuple(p.shape)})")
    if t.shape != (p.shape[0],):
        raise UsageError(f"{out / TRAJECTORY}: t has shape {t.shape}, expected ({p.shape[0]},)")
    return Run(t=t, p=p, summary=summary, model=model)
