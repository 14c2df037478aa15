"""The live page in a real headless browser (Debian's chromium through selenium), with `magstep up`
and its emulated MTi running and `magstep web` on the same bus.

One system and one browser serve every test of the module (in order: the operator's session runs
while the emulated MTi turns through its calibration motion, then the walk grows the track). The
screenshots go to tests/output/ (not committed).
"""

from __future__ import annotations

import os
import pathlib
import signal
import time

import pytest
from conftest import (
    PROJECT_ROOT,
    free_port,
    missing_here,
    start_magstep,
    status_entries,
    stop_process,
    wait_until,
)
from test_web import http_ok

from services.calibration.store import CalibrationStore
from services.web import headless

pytestmark = pytest.mark.e2e

DEV = "077005A1"
TOKEN = "browser-test-token"
OUTPUT = PROJECT_ROOT / "tests" / "output"


def _need_browser() -> None:
    if headless.available():
        return
    missing_here("chromium and chromedriver are not installed (.ci/run installs them)")


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    """`magstep up` (router, emulated MTi, every service) and `magstep web` with a token."""
    _need_browser()
    tmp = tmp_path_factory.mktemp("web-browser")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    store = tmp / "data" / "cal.sqlite"
    up = start_magstep(
        "up", "--listen", endpoint, "--store", str(store), "--record-dir", str(tmp / "rec"),
        "--log-dir", str(tmp / "logs"), log_path=tmp / "up.log",
    )  # fmt: skip
    web = start_magstep(
        "web", "--connect", endpoint, "--listen", f"127.0.0.1:{port}", "--token", TOKEN,
        log_path=tmp / "web.log",
    )  # fmt: skip
    try:
        assert wait_until(lambda: http_ok(f"http://127.0.0.1:{port}/api/state"), 60), (
            tmp / "web.log"
        ).read_text()
        yield {
            "url": f"http://127.0.0.1:{port}/",
            "endpoint": endpoint,
            "store": store,
            "tmp": tmp,
        }
    finally:
        stop_process(web)
        stop_process(up, grace_s=30)


@pytest.fixture(scope="module")
def browser(system):
    driver = headless.open_browser(console_log=True)
    try:
        yield driver
    finally:
        driver.quit()


def js(driver, script: str):
    return driver.execute_script(script)


def load(driver, url: str, credential: str = "") -> None:
    """Open the page afresh with an operator credential (or none); the console log starts empty
    (a reader's refused click earlier logs its 401 as an error, as it should)."""
    driver.get(url)
    driver.get_log("browser")
    js(driver, f"sessionStorage.setItem('magstep-credential', {credential!r});")
    driver.get(url)
    assert wait_until(lambda: js(driver, "return window.magstepView.frames") > 0, 60), (
        "no frame reached the page"
    )


def device_row(driver, name: str = DEV) -> bool:
    return js(driver, f"return !!document.querySelector('#devices tr[data-device=\"{name}\"]')")


def cell(driver, css: str) -> str:
    return js(driver, f"const e = document.querySelector({css!r}); return e ? e.textContent : ''")


def message(driver) -> tuple[str, str]:
    text = js(driver, "return document.getElementById('message').textContent")
    kind = js(driver, "return document.getElementById('message').className")
    return text, kind


def click(driver, css: str) -> None:
    driver.find_element("css selector", css).click()


def severe_console_entries(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def screenshot(driver, name: str) -> pathlib.Path:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    path = OUTPUT / name
    driver.save_screenshot(str(path))
    return path


def test_an_operators_start_and_stop_run_a_session_that_the_store_then_holds(system, browser):
    load(browser, system["url"], TOKEN)
    assert wait_until(lambda: device_row(browser), 120), "the device never appeared"
    calibration_up = '#services tr[data-service="calibration"] td.state'
    assert wait_until(lambda: cell(browser, calibration_up) == "up", 60), "no calibration service"
    session_cell = f'#devices tr[data-device="{DEV}"] td.session'
    click(browser, f'button.start[data-device="{DEV}"]')
    assert wait_until(lambda: "collecting" in message(browser)[0], 60), message(browser)

    def collected() -> bool:
        session = js(browser, f"return window.magstepView.devices[{DEV!r}].session")
        return bool(session) and session.get("samples", 0) >= 2000 and session["coverage"] >= 0.45

    assert wait_until(collected, 240, 1.0), cell(browser, session_cell)
    assert "samples" in cell(browser, session_cell) and "%" in cell(browser, session_cell)
    click(browser, f'button.stop[data-device="{DEV}"]')
    assert wait_until(lambda: "stored and activated" in message(browser)[0], 120), message(browser)
    text, kind = message(browser)
    assert kind == "done", text
    version = int(text.split("version ")[1].split()[0])
    with CalibrationStore(system["store"]) as store:
        active = store.active(DEV)
        assert active is not None and active.version == version
        assert [f.version for f in store.history(DEV)] == [version]
    calibration = f'#devices tr[data-device="{DEV}"] td.calibration'
    assert wait_until(lambda: f"v{version}" in cell(browser, calibration), 30)
    assert "spread" in cell(browser, calibration)


def test_the_page_loads_with_no_console_error_and_the_track_grows(system, browser):
    load(browser, system["url"])
    points = "return Number(document.getElementById('map').dataset.points)"
    assert wait_until(lambda: js(browser, points) > 5, 180), "no track on the page"
    first = js(browser, points)
    assert wait_until(lambda: js(browser, points) > first + 20, 120), "the track did not grow"
    pose = js(browser, f"return window.magstepView.devices[{DEV!r}].pose")
    assert pose["position_std"] > 0 and "heading" in pose and "stance" in pose
    latency = js(browser, "return window.magstepView.latency")
    assert latency["arrived"] and latency["drawn"], "the page kept no pose ages"
    assert 0 < min(latency["drawn"]) and max(latency["drawn"]) < 60, latency["drawn"][-20:]
    row = f'#devices tr[data-device="{DEV}"]'
    assert cell(browser, f"{row} td.stance") in ("stance", "swing")
    assert cell(browser, f"{row} td.mag") in ("accepted", "gated", "no mag")
    assert severe_console_entries(browser) == []
    path = screenshot(browser, "web-live.png")
    assert path.stat().st_size > 10_000


def test_a_readers_click_is_refused_and_runs_nothing(system, browser):
    load(browser, system["url"], "")
    assert wait_until(lambda: device_row(browser), 60)
    before = js(browser, f"return window.magstepView.devices[{DEV!r}].session.state")
    click(browser, f'button.start[data-device="{DEV}"]')
    assert wait_until(lambda: message(browser)[1] == "refused", 30), message(browser)
    assert message(browser)[0] == "refused: operator credential required"
    time.sleep(2.5)  # two status polls: a session started by the click would show by now
    assert js(browser, f"return window.magstepView.devices[{DEV!r}].session.state") == before
    assert before == "idle"
    assert "operator_refused" in (system["tmp"] / "web.log").read_text()


def test_a_killed_service_is_marked_gone(system, browser):
    load(browser, system["url"])
    entries = status_entries(system["endpoint"])
    victim = next(e for e in entries if e["service"] == "navigation")
    row = f'#services tr[data-service="navigation"][data-instance="{victim["instance"]}"]'
    assert wait_until(lambda: cell(browser, f"{row} td.state") == "up", 30)
    os.kill(victim["pid"], signal.SIGKILL)
    assert wait_until(lambda: cell(browser, f"{row} td.state") == "GONE", 30), cell(browser, row)
    assert "gone" in js(browser, f"return document.querySelector({row!r}).className")
    assert severe_console_entries(browser) == []
    screenshot(browser, "web-service-gone.png")


def test_the_page_fetches_nothing_but_its_own_files(system, browser):
    load(browser, system["url"])
    origin = system["url"].rstrip("/")
    resources = js(browser, "return performance.getEntriesByType('resource').map(e => e.name)")
    assert resources, "the page loaded no resource at all?"
    assert [r for r in resources if not r.startswith(origin)] == []


@pytest.fixture
def tile_server():
    """A local map tile server that counts the tiles asked of it."""
    import io
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    import matplotlib.pyplot as plt
    import numpy as np

    png = io.BytesIO()
    plt.imsave(png, np.full((256, 256, 3), 0.85), format="png")
    asked: list[str] = []

    class Tiles(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server interface
            asked.append(self.path)
            self.send_response(200)
            self.send_header("Content-Type", "image/png")
            self.end_headers()
            self.wfile.write(png.getvalue())

        def log_message(self, *args) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Tiles)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_port}/{{z}}/{{x}}/{{y}}.png", asked
    finally:
        server.shutdown()
        thread.join(5)


def test_a_replay_on_a_configured_map_follows_its_time_slider(tmp_path, browser, tile_server):
    from test_web import write_walk_recording

    tiles, asked = tile_server
    port = free_port()
    web = start_magstep(
        "web", "--replay", write_walk_recording(tmp_path), "--listen", f"127.0.0.1:{port}",
        "--origin", "52.0,4.37", "--tiles", tiles, log_path=tmp_path / "web.log",
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}/"
    points = "return Number(document.getElementById('map').dataset.points)"
    try:
        assert wait_until(lambda: http_ok(url), 60), (tmp_path / "web.log").read_text()
        load(browser, url)
        assert "replay" in cell(browser, "#mode")
        assert js(browser, "return document.getElementById('replay').hidden") is False
        assert js(browser, "return document.querySelectorAll('button.start').length") == 0
        whole = js(browser, points)
        assert whole > 10
        js(
            browser,
            "const s = document.getElementById('slider'); s.value = '250';"
            "s.dispatchEvent(new Event('input'));",
        )
        assert wait_until(lambda: 0 < js(browser, points) < whole, 20)
        assert "1.0 s of 4.0 s" in cell(browser, "#replay-time")
        assert wait_until(lambda: asked, 20), "no map tile was asked for"
        assert all(p.endswith(".png") and p.count("/") == 3 for p in asked), asked
        assert severe_console_entries(browser) == []
        screenshot(browser, "web-replay-map.png")
    finally:
        stop_process(web)
