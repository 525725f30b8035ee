"""Screenshots of a recording in the web viewer, with headless Chromium driven by Playwright.

Needs Debian's ``chromium`` (``/usr/bin/chromium``) and the ``playwright`` Python package (its
own browser download, ``playwright install``, is not used). The viewer renders with WebGL on
SwiftShader (no GPU). Used by the browser test and to make the README's screenshot::

    formation simulate specs/rectangle_2d.toml --out runs/rectangle --quiet
    python -m recording.screenshot runs/rectangle --out docs/img/rerun_rectangle.png
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formation.errors import FormationError, UsageError

CHROMIUM = "/usr/bin/chromium"
#: Chromium flags: no sandbox (root in containers), no network chatter, software WebGL.
CHROMIUM_ARGS = (
    "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
    "--ignore-gpu-blocklist",
)
VIEWPORT = (1600, 1000)
#: Pixel rows of the viewer's top bar (its latency read-out changes every frame).
TOP_BAR = 40


def browser_available() -> str | None:
    """``None`` if screenshots can be taken here, else the reason why not."""
    if shutil.which(CHROMIUM) is None:
        return f"{CHROMIUM} not found (apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed (pip install playwright)"
    return None


def decode_png(data: bytes) -> NDArray[np.uint8]:
    """PNG bytes -> (H, W, 3) RGB array."""
    import io

    from matplotlib.image import imread

    img = imread(io.BytesIO(data), format="png")
    rgb: NDArray[np.uint8] = (np.asarray(img)[..., :3] * 255).round().astype(np.uint8)
    return rgb


def capture(url: str, out: Path, *, timeout_s: float = 120.0, settle_s: float = 4.0,
            viewport: tuple[int, int] = VIEWPORT,
            ready: Callable[[NDArray[np.uint8]], bool] | None = None) -> NDArray[np.uint8]:
    """Open ``url``, wait until the viewer has drawn and stopped changing, save ``out`` (PNG), return its pixels.

    "Stopped changing": two screenshots ``settle_s`` apart are identical below the top bar (the
    recording is fully loaded and drawn), and ``ready(pixels)`` holds when given (what the caller
    waits to see: a loaded but not yet drawn view is stable too). After ``timeout_s`` the last
    screenshot is kept anyway.
    """
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.goto(url)
            page.wait_for_selector("#the_canvas_id.visible", timeout=timeout_s * 1000)
            deadline = time.monotonic() + timeout_s
            previous: NDArray[np.uint8] | None = None
            while True:
                page.wait_for_timeout(settle_s * 1000)
                data = page.screenshot()
                pixels = decode_png(data)
                if previous is not None and np.array_equal(previous[TOP_BAR:], pixels[TOP_BAR:]) and (
                        ready is None or ready(pixels)):
                    break
                if time.monotonic() > deadline:
                    break
                previous = pixels
        finally:
            browser.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    return pixels


def distinct_colours(img: NDArray[np.uint8]) -> int:
    """How many different RGB colours ``img`` (H, W, 3) holds (one packed integer per pixel: 60x
    faster than ``np.unique(..., axis=0)`` on a 1050x900 figure: 0.03 s against 1.7 s)."""
    packed = img.astype(np.uint32)
    return len(np.unique((packed[..., 0] << 16) | (packed[..., 1] << 8) | packed[..., 2]))


def colour_pixels(img: NDArray[np.uint8], colour: tuple[int, ...], tol: int = 12) -> int:
    """How many pixels of ``img`` (H, W, 3) are within ``tol`` (per channel) of RGB ``colour``."""
    diff = np.abs(img.astype(np.int16) - np.array(colour[:3], dtype=np.int16))
    return int(np.count_nonzero(np.all(diff <= tol, axis=-1)))


def main(argv: list[str] | None = None) -> int:
    """``python -m recording.screenshot DIR --out PNG``: screenshot DIR/recording.rrd in the web viewer."""
    from recording.segments import segments_of
    from recording.viewer import serve_web

    ap = argparse.ArgumentParser(prog="python -m recording.screenshot", description=main.__doc__)
    ap.add_argument("dir", metavar="DIR")
    ap.add_argument("--out", required=True, metavar="PNG")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for the viewer (default 180)")
    ap.add_argument("--web-port", type=int, default=27490)
    ap.add_argument("--grpc-port", type=int, default=27491)
    args = ap.parse_args(argv)
    try:
        reason = browser_available()
        if reason is not None:
            raise UsageError(reason)
        rrd = Path(args.dir) / "recording.rrd"
        if not rrd.is_file():
            raise UsageError(f"{args.dir}: no recording.rrd")
        with serve_web(segments_of(rrd), args.web_port, args.grpc_port) as viewer:
            capture(viewer.url, Path(args.out), timeout_s=args.timeout)
    except FormationError as err:
        print(f"screenshot: error: {err}", file=sys.stderr)
        return err.exit_code
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

