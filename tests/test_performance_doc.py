"""docs/performance.md is what the committed benchmark results render to (``bench/performance.py``):
a figure on that page always comes with the JSON, machine, date and commit it was measured with."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import ROOT


def test_the_performance_page_is_rendered_from_the_results() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "performance.py"), "--check"], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
