"""Review in a real browser: ``formation view --web`` opened in headless Chromium (Playwright).

Needs Debian's chromium (``apt-get install -y chromium``) and ``pip install playwright``; skipped
with the reason otherwise. The viewer draws on a canvas, so the panels of the default blueprint
are recognised by their colours: every agent's colour (and the orientation edge's red) in the
spatial view on the left, the two log10 error series' colours in the time-series panel on the
right; a loading screen has none of them.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from formation.cli import main
from recording import entities as ent
from recording.screenshot import browser_available, capture, colour_pixels, distinct_colours
from tests.recording_support import PORT_RANGE, ROOT, alive, children_of, formation, served_url
from transport.processes import free_ports

REASON = browser_available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(REASON is not None, reason=f"no browser: {REASON}")]


def spatial_view(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The spatial view of the default blueprint: the left 58 % below the top bar."""
    return img[60:, : int(0.58 * img.shape[1])]


def every_agent_drawn(img: NDArray[np.uint8]) -> bool:
    return all(colour_pixels(spatial_view(img), ent.agent_colour(k)) > 30 for k in range(4))


def test_default_blueprint_in_headless_chromium(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["simulate", str(ROOT / "specs" / "rectangle_2d.toml"), "--out", str(run), "--quiet",
                 "--ticks", "300"]) == 0
    web, grpc = free_ports(2, within=PORT_RANGE)
    proc = subprocess.Popen(formation("view", str(run), "--web", "--web-port", str(web), "--grpc-port", str(grpc)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = served_url(proc)
        kids = children_of(proc.pid)
        # a software-rendered screenshot itself takes about 4 s here, so two identical ones are already
        # seconds apart: a 1 s settle is enough (the test took 43 s with 3 s, 36 s with 1 s)
        # (stable is not enough on a loaded machine: a loaded but not yet drawn view is stable too,
        # so the capture also waits for the agents, up to its generous timeout)
        img = capture(url, tmp_path / "viewer.png", timeout_s=90.0, settle_s=1.0, ready=every_agent_drawn)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)
    assert proc.returncode == 130
    deadline = time.monotonic() + 5
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(k) for k in kids)

    h, w, _ = img.shape
    assert (w, h) == (1600, 1000)
    assert distinct_colours(img) > 500, "a blank or loading screen"
    space = spatial_view(img)
    for k in range(4):
        assert colour_pixels(space, ent.agent_colour(k)) > 30, f"agent {k + 1} not drawn in the spatial view"
    assert colour_pixels(space, ent.ORIENTATION_COLOUR) > 30, "orientation edge not drawn"
    series = img[60 : int(0.4 * h), int(0.62 * w) :]
    assert colour_pixels(series, ent.LOG10_DISTANCE_COLOUR) > 50, "time-series panel missing"
    assert colour_pixels(series, ent.LOG10_TARGET_COLOUR) > 50, "time-series panel missing"
    assert colour_pixels(img[:, int(0.62 * w) :], ent.agent_colour(0)) < colour_pixels(space, ent.agent_colour(0))
