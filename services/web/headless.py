"""Debian's chromium, headless through chromedriver (selenium, a development dependency): the
live page as a browser shows it, for the browser test and the page bench."""

from __future__ import annotations

import shutil
from typing import Any

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         "--window-size=1600,820")  # fmt: skip
"""A headless window of the page's full layout, runnable as root in a container."""


def available() -> bool:
    """Whether chromium and chromedriver are installed."""
    return bool(CHROMIUM and CHROMEDRIVER)


def open_browser(console_log: bool = False, page_load_timeout_s: float = 60.0) -> Any:
    """A selenium Chrome driver on headless chromium (RuntimeError when it is not installed);
    with ``console_log``, the page's console is kept for ``get_log("browser")``."""
    if not available():
        raise RuntimeError("chromium and chromedriver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    if console_log:
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(page_load_timeout_s)
    return driver
