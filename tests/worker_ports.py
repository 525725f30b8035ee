"""Each pytest-xdist worker draws test ports from its own slice of a range.

The suite runs on two workers (``-n 2`` in pyproject.toml). A port is free when it is drawn and
taken a moment later by the process the test starts; two workers drawing from one range could both
draw the same free port in that moment. Slicing the range by worker makes that impossible between
workers; within a worker the tests run one at a time, as before. Outside xdist the whole range is
used.
"""

from __future__ import annotations

import os


def worker_ports(low: int, high: int) -> tuple[int, int]:
    """This worker's slice ``(low', high')`` (inclusive) of the inclusive port range ``low``-``high``."""
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    index = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    size = (high - low + 1) // count
    if size < 1 or not 0 <= index < count:
        raise ValueError(f"ports {low}-{high} cannot be sliced for worker {index} of {count}")
    start = low + index * size
    return start, start + size - 1
