"""A real headless Chromium for the browser tests (the viewer page, batch reports).

Chromium and its driver come from the Debian packages (`make test` installs them: see
scripts/ensure_syslibs.sh); WebGL runs on SwiftShader, Chromium's CPU rasteriser, so the pages
draw as they do on a desktop. A machine without them skips the browser tests with the reason.
"""

from __future__ import annotations

import io
import shutil
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
BROWSER_MISSING = ("needs chromium and chromedriver on PATH (Debian: apt-get install chromium chromium-driver; "
                   "make test installs them)")


@contextmanager
def headless_chromium(width: int = 1280, height: int = 900) -> Iterator:
    """A selenium WebDriver on headless Chromium, its browser log kept (driver.get_log('browser'))."""
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip(BROWSER_MISSING)
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                     "--enable-unsafe-swiftshader", f"--window-size={width},{height}", "--disable-gpu-sandbox"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def element_pixels(driver, element) -> np.ndarray:
    """The element as the browser drew it: (H, W, 3) uint8 from a screenshot of it."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB"))


def distinct_colours(pixels: np.ndarray) -> int:
    """How many different RGB values an (H, W, 3) image holds (1: a blank, uniform area)."""
    return len(np.unique(pixels.reshape(-1, 3), axis=0))


def severe_console_errors(driver) -> list[str]:
    """The page's console errors (uncaught exceptions, failed loads) since the last call."""
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]
