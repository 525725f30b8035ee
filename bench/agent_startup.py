#!/usr/bin/env python3
"""What a control law adds to an agent process's start-up: the law's module, and for a law that
needs the realised target (displacement, bearing, orientation alignment) the realisation itself
(scipy, the rigidity checks, Levenberg-Marquardt), which every agent computes from the spec.

Usage::

    python bench/agent_startup.py [--spec specs/rectangle_2d.toml] [--repeat 7]

Each sample is a fresh interpreter that does what ``formation agent`` does before it opens its
Zenoh session: build the CLI parser (which imports every command module), import the agent
process module, load the spec, compile the model and build the agent's controller. The laws are
interleaved round by round; best-of and median per law, and the difference to ``sun2017``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from formation.plugins import load_spec, with_law
from formation.spec_toml import dump_spec

ROOT = Path(__file__).resolve().parent.parent



LAWS = ("sun2017", "displacement", "bearing", "orientation-alignment")

SNIPPET = """
import time
t0 = time.perf_counter()
from formation.cli import build_parser
build_parser()
import agents.process
from protocol.controller import LocalController
from formation.model import compile_model
from formation.plugins import load_spec
spec = load_spec({path!r})
model = compile_model(spec)
LocalController.for_agent(model.neighbourhood(spec.ids[-1]))
print(time.perf_counter() - t0)
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spec", default=str(ROOT / "specs" / "rectangle_2d.toml"))
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    spec = load_spec(args.spec)
    samples: dict[str, list[tuple[float, float]]] = {law: [] for law in LAWS}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for law in LAWS:
            if law == "orientation-alignment" and spec.dimension != 2:
                continue
            paths[law] = Path(tmp) / f"{law}.toml"
            paths[law].write_text(dump_spec(with_law(spec, law)))
        for _ in range(args.repeat):
            for law, path in paths.items():
                import time

                t0 = time.perf_counter()
                out = subprocess.run([sys.executable, "-c", SNIPPET.format(path=str(path))], capture_output=True,
                                     text=True, check=True)
                wall = time.perf_counter() - t0
                samples[law].append((wall, float(out.stdout)))
    base = min(w for w, _ in samples["sun2017"])
    print(f"{'law':<24}{'process best':>14}{'median':>10}{'in-process best':>18}{'added (best)':>15}")
    for law, got in samples.items():
        if not got:
            continue
        walls, inner = [w for w, _ in got], [x for _, x in got]
        print(f"{law:<24}{min(walls) * 1e3:>11.0f} ms{statistics.median(walls) * 1e3:>7.0f} ms"
              f"{min(inner) * 1e3:>15.0f} ms{(min(walls) - base) * 1e3:>12.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
