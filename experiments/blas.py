"""Keep OpenBLAS single-threaded in sweep processes.

The matrices here are tiny (a few hundred rows at most); OpenBLAS's threads only compete with the
sweep's own worker processes, and on a busy 2-core machine an eigen-decomposition of a 170 x 170
matrix was measured 100x slower with them than without. Child processes get the environment
variables (read when numpy loads); the current process, where numpy is already loaded, is switched
through OpenBLAS's own ``set_num_threads`` entry points, if they are found.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from pathlib import Path

_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_SYMBOLS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
            "openblas_set_num_threads")


def _loaded_openblas() -> list[str]:
    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and line.split()[-1].startswith("/")}
    return sorted(paths)


def single_threaded_blas() -> int:
    """Set the variables for children and limit loaded OpenBLAS libraries to one thread.

    Returns how many loaded libraries were switched (0 when none is found; harmless).
    """
    for name in _VARIABLES:
        os.environ[name] = "1"
    switched = 0
    for path in _loaded_openblas():
        with contextlib.suppress(OSError):
            lib = ctypes.CDLL(path)
            for symbol in _SYMBOLS:
                fn = getattr(lib, symbol, None)
                if fn is not None:
                    fn(ctypes.c_int(1))
                    switched += 1
                    break
    return switched
