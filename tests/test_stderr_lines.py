"""Error lines of processes that share one stderr never run together: :func:`formation.errors.stderr_line`
writes a line and its newline in one write, also where stderr is unbuffered (``-u``, as under
``PYTHONUNBUFFERED``), where ``print`` writes them separately. Four forked children of a real
``python -u`` write 500 lines each to one pipe at once."""

from __future__ import annotations

import re
import subprocess
import sys

from tests.conftest import ROOT

CHILDREN = '''
import os, sys
from formation.errors import stderr_line
kids = []
for k in range(4):
    pid = os.fork()
    if pid == 0:
        for i in range(500):
            stderr_line(f"formation: error: agent {k}: line {i} of a run whose agents share this stderr")
        os._exit(0)
    kids.append(pid)
for pid in kids:
    os.waitpid(pid, 0)
'''


def test_lines_of_forked_processes_on_one_unbuffered_stderr_stay_whole() -> None:
    done = subprocess.run([sys.executable, "-u", "-c", CHILDREN], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, check=True)
    lines = done.stderr.splitlines()
    assert len(lines) == 2000
    pattern = re.compile(r"formation: error: agent [0-3]: line \d+ of a run whose agents share this stderr")
    assert all(pattern.fullmatch(ln) for ln in lines), [ln for ln in lines if not pattern.fullmatch(ln)][:3]
    for k in range(4):
        assert sum(ln.startswith(f"formation: error: agent {k}:") for ln in lines) == 500
