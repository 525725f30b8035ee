"""Child processes that do not outlive their parent.

On Linux a child can ask the kernel for a signal when its parent dies (``PR_SET_PDEATHSIG``):
pass :func:`die_with_parent` as ``preexec_fn`` and the child gets SIGTERM if the parent is
killed (even with SIGKILL, when it cannot clean up itself). Elsewhere it is a no-op.
"""

from __future__ import annotations

import ctypes
import signal
from typing import Any

PR_SET_PDEATHSIG = 1


def _prctl() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux
        return None


#: Looked up once in the parent, so the child only makes the system call between fork and exec.
_PRCTL = _prctl()


def die_with_parent() -> None:
    """``preexec_fn`` of a child that must get SIGTERM when its parent dies.

    The kernel ties the signal to the *thread* that started the child: start such children from
    a thread that lives as long as the parent does (the main thread).
    """
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)
