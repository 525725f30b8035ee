"""Generated benchmark formations: a triangulated strip of n agents (minimally rigid, 2n - 3 edges).

Agent k (1-based) sits on a triangular lattice of side ``side`` metres; it is joined to agents
k-1 and k-2, a Henneberg construction, so the graph is minimally rigid in 2-D. Edge (1, 2)
carries the orientation constraint. Initial positions are the target perturbed by a seeded
Gaussian of ``jitter`` metres, so the run converges to the prescribed target.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import numpy as np

#: The repository (the parent of ``bench/``).
ROOT = Path(__file__).resolve().parent.parent


def strip_positions(n: int, side: float = 2.0) -> np.ndarray:
    """Target positions (n, 2) of the strip: two rows of a triangular lattice."""
    k = np.arange(n)
    x = side * k / 2.0
    y = np.where(k % 2 == 0, 0.0, side * np.sqrt(3.0) / 2.0)
    return np.stack([x, y], axis=1)


def strip_spec(n: int, ticks: int, dt: float = 0.01, jitter: float = 0.1, seed: int = 0, side: float = 2.0) -> str:
    """TOML text of the strip formation with ``n`` >= 3 agents and ``ticks`` periods."""
    rng = np.random.default_rng(seed)
    target = strip_positions(n, side)
    start = target + jitter * rng.standard_normal(target.shape)
    lines = [f'name = "strip-{n}"', "dimension = 2", ""]
    for i, p in enumerate(start, start=1):
        lines += ["[[agents]]", f"id = {i}", f"position = [{float(p[0])!r}, {float(p[1])!r}]", ""]
    for j in range(1, n):
        for i in (j - 1, j - 2):
            if i >= 0:
                dist = float(np.linalg.norm(target[j] - target[i]))
                lines += ["[[edges]]", f"agents = [{i + 1}, {j + 1}]", f"distance = {dist!r}", ""]
    v = target[1] - target[0]
    lines += ["[[orientation]]", "agents = [1, 2]", f"vector = [{float(v[0])!r}, {float(v[1])!r}]", ""]
    lines += ["[run]", f"dt = {dt}", f"duration = {ticks * dt!r}", f"seed = {seed}", ""]
    return "\n".join(lines)


def ring_positions(n: int, spacing: float = 1.5) -> np.ndarray:
    """Target positions (n, 2) of the ring: ``n`` agents on a circle of radius ``n * spacing / (2 pi)`` m."""
    radius = n * spacing / (2.0 * np.pi)
    angle = 2.0 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


def ring_spec(n: int, ticks: int, dt: float = 0.01, jitter: float = 0.1, seed: int = 0, spacing: float = 1.5) -> str:
    """TOML text of the ring: agent i senses i +- 1 and i +- 2 (4 neighbours each, ``n`` >= 5 agents),
    desired distances from the exact circle positions, edge (1, 2) with the orientation constraint,
    initial positions the target perturbed by a seeded Gaussian of ``jitter`` m; ``ticks`` periods of ``dt`` s.

    Rigid with full rank 2n - 3 (three redundant edges), but soft: its slowest non-trivial mode
    bends the whole ring, so the smallest non-zero singular value of the rigidity matrix falls like
    1/n^3 at a fixed spacing (docs/theory.md)."""
    if n < 5:
        raise ValueError(f"ring: expected at least 5 agents (each senses i +- 1 and i +- 2), got {n}")
    rng = np.random.default_rng(seed)
    target = ring_positions(n, spacing)
    start = target + jitter * rng.standard_normal(target.shape)
    lines = [f'name = "ring-{n}"', "dimension = 2", ""]
    for i, p in enumerate(start, start=1):
        lines += ["[[agents]]", f"id = {i}", f"position = [{float(p[0])!r}, {float(p[1])!r}]", ""]
    for i in range(n):
        for step in (1, 2):
            j = (i + step) % n
            dist = float(np.linalg.norm(target[j] - target[i]))
            lines += ["[[edges]]", f"agents = [{min(i, j) + 1}, {max(i, j) + 1}]", f"distance = {dist!r}", ""]
    v = target[1] - target[0]
    lines += ["[[orientation]]", "agents = [1, 2]", f"vector = [{float(v[0])!r}, {float(v[1])!r}]", ""]
    lines += ["[run]", f"dt = {dt}", f"duration = {ticks * dt!r}", f"seed = {seed}", ""]
    return "\n".join(lines)


def spec_file(n: int, ticks: int, tmp: Path, family: Literal["strip", "ring"], dt: float = 0.01) -> Path:
    """A benchmark spec written into ``tmp``: the paper's rectangle for ``n`` = 4, else the ``family``
    formation of ``n`` agents; ``ticks`` periods of ``dt`` s (the rectangle keeps its own dt)."""
    path = tmp / f"{family}_{n}.toml"
    if n == 4:
        text = (ROOT / "specs" / "rectangle_2d.toml").read_text()
        text = re.sub(r"(?m)^duration = .*$", f"duration = {ticks * dt!r}", text)
    else:
        text = strip_spec(n, ticks, dt) if family == "strip" else ring_spec(n, ticks, dt)
    path.write_text(text)
    return path
