"""Headless Chromium (Debian's `chromium`, driven by playwright) on the viewer's page: open it, take screenshots,
compare them. Shared by the viewer's tests and benchmarks/bench_viewer_first_mesh.py."""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
try:
    from playwright.sync_api import sync_playwright
except ImportError:  # the [test] extra brings it
    sync_playwright = None
MISSING = "no headless browser: apt-get install chromium, pip install playwright"
# Headless Chromium as root on a closed network: no sandbox, no background fetches, WebGL in software.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEW = (960, 640)  # viewport; viser's control panel covers the right ~330 px, the scene is measured left of it
SCENE = (slice(170, 640), slice(0, 600))  # rows, columns of the screenshot compared (below the notification)
MESH_PIXELS = 0.01  # a mesh must change at least 1 % of that region


def available() -> bool:
    return CHROMIUM is not None and sync_playwright is not None


@contextlib.contextmanager
def browser_page(url: str, ready: str):
    """A page of headless Chromium at ``url`` once it shows the text ``ready`` (playwright gives the browser a
    fresh profile)."""
    if not available():
        raise RuntimeError(MISSING)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": VIEW[0], "height": VIEW[1]})
            page.goto(url)
            page.get_by_text(ready).wait_for(timeout=90_000)
            yield page
        finally:
            browser.close()


def shot(page, path: Path) -> np.ndarray:
    """A screenshot [H, W, 3] int (also saved at ``path`` to look at when a test fails)."""
    png = page.screenshot(timeout=180_000)  # the first frame with a new kind of node can take long in software
    path.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the scene region whose colour differs by more than 30 levels in some channel."""
    return float((np.abs(a[SCENE] - b[SCENE]).max(axis=-1) > 30).mean())


def wait_for(page, path: Path, test: Callable[[np.ndarray], bool], timeout: float) -> tuple[np.ndarray, float]:
    """Screenshots until ``test(image)`` holds; (the image, seconds it took); fails after ``timeout``."""
    start = time.monotonic()
    while True:
        img = shot(page, path)
        if test(img):
            return img, time.monotonic() - start
        if time.monotonic() - start > timeout:
            raise TimeoutError(f"the page did not change as expected within {timeout} s ({path})")
        time.sleep(0.2)
