"""Pictures of viewer pages: ``python -m h3o.viz.viewer_shot PAGE.html --out PNG [--layer gt|pred|err] [--size W H]``.

Opens a page written by ``python -m h3o.view`` in headless chromium (through selenium and chromedriver, the
test suite's browser) with software WebGL (SwiftShader, so every machine draws the same pixels), waits until
the page has drawn, switches to the layer asked for and saves the window as a PNG, written atomically. The
pictures of the viewer in the docs come from this command.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from h3o.core.io import atomic_write_bytes

LAYERS = ("gt", "pred", "err")
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


class ShotError(RuntimeError):
    """A page, browser or driver problem, with what to do about it."""


def find_browser() -> tuple[str, str]:
    """(chromium binary, chromedriver) on PATH; raises ShotError naming what is missing."""
    chrome = next((shutil.which(n) for n in BROWSERS if shutil.which(n)), None)
    driver = shutil.which("chromedriver")
    if chrome is None or driver is None:
        missing = " and ".join(n for n, p in (("chromium", chrome), ("chromedriver", driver)) if p is None)
        raise ShotError(f"{missing} not found on PATH: install them (apt-get install -y chromium chromium-driver)")
    return chrome, driver


def open_browser(size: tuple[int, int] = (1200, 720)):
    """A headless chromium WebDriver whose page area is ``size`` (width, height) pixels, with software WebGL."""
    try:
        # deferred: the browser driver (a dev extra) loads only to take a picture
        from selenium import webdriver

        # deferred: the same driver's service, only to take a picture
        from selenium.webdriver.chrome.service import Service
    except ImportError as e:
        raise ShotError("selenium is not installed (pip install -e '.[dev]')") from e
    chrome, driver = find_browser()
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={size[0]},{size[1]}",
              "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-extensions", "--mute-audio",
              "--hide-scrollbars"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the page's console, for get_log("browser")
    d = webdriver.Chrome(options=opts, service=Service(driver))
    d.set_script_timeout(60)
    # the page's own area at exactly ``size`` (the window's size includes the browser's frame)
    d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False})
    return d


def wait_ready(d, timeout_s: float = 60.0) -> None:
    """Wait until the page reports it is ready; raises ShotError on a timeout or on errors the page reported."""
    deadline = time.time() + timeout_s
    while not d.execute_script("return document.documentElement.dataset.h3oReady"):
        if time.time() > deadline:
            raise ShotError(f"the page did not finish loading in {timeout_s:.0f} s")
        time.sleep(0.05)
    errors = d.execute_script("return window.h3oErrors || []")
    if errors:
        raise ShotError(f"the page reported errors: {errors}")


def next_frame(d) -> None:
    """Wait until the frame of the last change has been drawn."""
    d.execute_async_script("const done = arguments[arguments.length - 1]; requestAnimationFrame(() => requestAnimationFrame(() => done()));")


def wait_drawn(d, timeout_s: float = 60.0) -> None:
    """Wait until the page reports it is ready, then for the frame after the last change."""
    wait_ready(d, timeout_s)
    next_frame(d)


def shoot(d, page: Path, layer: str = "err") -> bytes:
    """The PNG of ``page`` in the open browser ``d`` with ``layer`` shown."""
    if layer not in LAYERS:
        raise ShotError(f"--layer must be one of {', '.join(LAYERS)}, got {layer!r}")
    d.get(page.resolve().as_uri())
    wait_drawn(d)
    d.find_element("id", f"layer-{layer}").click()
    wait_drawn(d)
    return d.get_screenshot_as_png()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.viz.viewer_shot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("page", type=Path, help="a page written by python -m h3o.view")
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--layer", default="err", choices=LAYERS, help="the layer shown (default: err)")
    p.add_argument("--size", type=int, nargs=2, default=(1200, 720), metavar=("W", "H"), help="window size in pixels")
    args = p.parse_args(argv)
    if not args.page.is_file():
        p.error(f"{args.page}: no such page")
    try:
        d = open_browser(tuple(args.size))
        try:
            png = shoot(d, args.page, args.layer)
        finally:
            d.quit()
    except ShotError as e:
        p.error(f"{args.page}: {e}")
    atomic_write_bytes(args.out, png)
    print(f"[h3o] wrote {args.out} ({args.layer} layer of {args.page})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
