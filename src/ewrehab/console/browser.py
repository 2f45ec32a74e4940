"""Opening the console in Debian's chromium (the control box's kiosk browser, and the tests' and
bench's): the system executable and the flags without which it tries to reach outside hosts.
Use a fresh ``--user-data-dir`` (Playwright's persistent context takes it as its folder)."""

from __future__ import annotations

import shutil

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")
TOUCH_SCREEN = {"width": 1280, "height": 800}


def chromium_path() -> str | None:
    """The system chromium, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")
