"""End to end in a real browser: Debian's chromium driven by Playwright through the system
executable (never Playwright's own browser download), against ``ewrehab console`` in its own
process. Create a patient, set up a sim session, start it, see the live plot advance, press
e-stop and see the safe stop with its time, rate the session, find it in the history, export it.
A screenshot of each page goes to ``$EWREHAB_SCREENSHOTS`` (else the test's temporary folder);
the test prints where."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from console_helpers import QUICK, ConsoleServer
from runtime_helpers import host_timing

sync_api = pytest.importorskip("playwright.sync_api")
from ewrehab.console.browser import CHROMIUM_FLAGS, TOUCH_SCREEN, chromium_path  # noqa: E402

CHROMIUM = chromium_path()
pytestmark = [pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed"), host_timing]


def launch(p, profile: Path):
    """Chromium with the required flags and a fresh ``--user-data-dir`` (``profile``)."""
    return p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, args=list(CHROMIUM_FLAGS),
                                                headless=True, viewport=TOUCH_SCREEN)


def _targets_too_small(page) -> list[str]:
    """Buttons, links and choices smaller than 48 px on a side (touch targets)."""
    return page.evaluate("""() => [...document.querySelectorAll('button, a.btn, a.tab, .seg span, input:not([type=radio]), select')]
        .filter(e => e.offsetParent !== null)
        .map(e => [e.textContent.trim() || e.name || e.tagName, e.getBoundingClientRect()])
        .filter(([_, r]) => r.width < 48 || r.height < 48).map(([t, r]) => `${t} ${r.width}x${r.height}`)""")


def test_a_full_session_in_the_browser(tmp_path):
    shots = Path(os.environ.get("EWREHAB_SCREENSHOTS") or tmp_path / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    srv = ConsoleServer(tmp_path / "data")
    try:
        with sync_api.sync_playwright() as p:
            ctx = launch(p, tmp_path / "profile")
            page = ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(srv.base + "/patients")
            page.click("text=Generate id")
            assert page.input_value("#new-id").startswith("P-")
            page.fill("#new-id", "P-e2e")
            page.click("#create")
            page.wait_for_selector("tr[data-patient='P-e2e'] .tag")
            page.screenshot(path=str(shots / "patients.png"))
            assert not _targets_too_small(page), _targets_too_small(page)

            page.click("a.tab[href='/setup']")
            page.click("#mode label:has-text('Active-assist')")
            page.fill("input[name=duration_s]", "30")
            page.fill("input[name=rest_s]", str(QUICK["rest_s"]))
            page.fill("input[name=contractions]", str(QUICK["contractions"]))
            page.evaluate("window.scrollTo(0, 0)")  # filling scrolled it: the sticky header would be drawn mid-page
            page.screenshot(path=str(shots / "setup.png"), full_page=True)
            assert not _targets_too_small(page), _targets_too_small(page)
            page.fill("input[name=deadband_n]", "99")  # beyond its bound: refused with its message
            page.click("#start")
            page.wait_for_selector("#banner.bad")
            assert "deadband_n" in page.inner_text("#banner")
            page.fill("input[name=deadband_n]", "2")
            page.click("#start")
            page.wait_for_url("**/live", timeout=60_000)

            page.wait_for_function("document.getElementById('live-state').textContent === 'training'", timeout=120_000)
            t0 = page.evaluate("window.ewLiveLastT()")
            n0 = page.evaluate("window.ewLiveFrames()")
            time.sleep(3.0)
            t1, n1 = page.evaluate("window.ewLiveLastT()"), page.evaluate("window.ewLiveFrames()")
            assert t1 > t0 + 2.0 and n1 > n0 + 40  # the plot's data advance (~30 frames a second)
            page.screenshot(path=str(shots / "live.png"))
            assert not _targets_too_small(page), _targets_too_small(page)

            page.click("#estop")
            try:
                page.wait_for_function("window.ewEstopResult !== null", timeout=10_000)
            except Exception:
                page.screenshot(path=str(shots / "estop_failed.png"))
                raise AssertionError(page.inner_text("#banner") + " | " + page.inner_text(".side")) from None
            res = page.evaluate("window.ewEstopResult")
            page.wait_for_selector("#rate:not([hidden])", timeout=30_000)
            assert "Safe stop" in page.inner_text("#banner")
            assert "external e-stop (console e-stop button)" in page.inner_text("#live-stop")
            page.screenshot(path=str(shots / "live_estop.png"))
            print(f"e-stop from the browser: the page showed the safe stop {res['browser_ms']:.0f} ms after the "
                  f"button; the supervisor's time to zero torque {res['supervisor_ms']:.1f} ms")
            assert res["supervisor_ms"] <= 50.0

            page.click("#rate")
            page.wait_for_url("**/after/**")
            for k, v in (("comfort", 7), ("resistance", 4), ("fatigue", 3)):
                page.click(f".seg[data-name={k}] label:has(input[value='{v}'])")
            page.click("#save-rating")
            page.wait_for_selector("#banner:not(.empty)")
            assert "saved" in page.inner_text("#banner")
            page.screenshot(path=str(shots / "after.png"), full_page=True)
            assert not _targets_too_small(page), _targets_too_small(page)

            page.click("text=Go to the history")
            row = page.wait_for_selector("#history tbody tr")
            assert "7/4/3" in row.inner_text() and "Active-assist" in row.inner_text()
            page.wait_for_selector("#trend-range canvas")
            page.screenshot(path=str(shots / "history.png"), full_page=True)
            with page.expect_download() as dl:
                row.query_selector("a:has-text('CSV')").click()
            csv = Path(dl.value.path()).read_text().splitlines()
            assert csv[0].startswith("t_s,") and len(csv) > 1000
            with page.expect_download() as dl:
                row.query_selector("a:has-text('XDF')").click()
            assert Path(dl.value.path()).read_bytes()[:4] == b"XDF:"

            row.query_selector("a:has-text('Report')").click()
            page.wait_for_url("**/report/**")
            assert "P-e2e" in page.inner_text("main")
            page.screenshot(path=str(shots / "report.png"), full_page=True)
            page.pdf(path=str(shots / "report.pdf"))  # what the browser's print to PDF gives
            assert (shots / "report.pdf").read_bytes()[:5] == b"%PDF-"
            assert not errors, errors
            ctx.close()
    finally:
        srv.stop()
    print(f"screenshots in {shots}")
    assert {p.name for p in shots.glob("*.png")} >= {"patients.png", "setup.png", "live.png", "live_estop.png",
                                                     "after.png", "history.png", "report.png"}
