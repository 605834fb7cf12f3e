"""The lab's dashboard in a real headless browser (Debian's Chromium driven by
Selenium): every page loads on real captures of simulated nights, a roster
edit is saved, an invalid one is refused with its problems and leaves the file
as it was; screenshots are kept in test-artifacts/dashboard/. Access from
another address is checked through Flask's test client (no traffic leaves
the machine), and a real `selfcam serve` refuses to serve beyond loopback
without the lab's token."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from scheduler.cli import main
from scheduler.dashboard import Access, create_app, grab_frame
from scheduler.locks import RIG_LOCK, exclusive
from scheduler.runner import state_dir
from scheduler.site import load_site
from tests.conftest import REPO
from tests.night_sites import shrink

ARTIFACTS = REPO / "test-artifacts" / "dashboard"
TOKEN = "lab-token-for-tests"
CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def imaged_site(tmp_path_factory) -> Path:
    """A 3-plant simulated site with two nights imaged."""
    from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE

    folder = tmp_path_factory.mktemp("dashboard")
    (folder / "site.toml").write_text(SITE_TEMPLATE)
    (folder / "roster.toml").write_text(ROSTER_TEMPLATE)
    site_path = shrink(folder / "site.toml")
    for day in ("0", "4"):
        assert main(["night", "--site", str(site_path), "--day", day, "--quiet"]) in (0, 1)
    return site_path


@pytest.fixture(scope="module")
def server(imaged_site):
    """The dashboard on a free loopback port, served by a real WSGI server thread."""
    from werkzeug.serving import make_server

    app = create_app(load_site(imaged_site), Access(TOKEN, from_lab=True))
    http = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=http.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{http.server_port}", imaged_site
    http.shutdown()


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("needs Debian's chromium and chromium-driver (scripts/install-system-deps.sh installs them)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (pip install -e '.[dev]')")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1300,1000",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    yield driver
    driver.quit()


def visit(browser, url: str, shot: str) -> str:
    browser.get(url)
    browser.save_screenshot(str(ARTIFACTS / f"{shot}.png"))
    return browser.page_source


def field(browser, plant_id: str, name: str, tag: str = "input"):
    """An input (or the button) of a plant's row: they belong to its form by the form attribute."""
    selector = f'{tag}[form="edit-{plant_id}"]' + (f'[name="{name}"]' if name else "")
    return browser.find_element("css selector", selector)


def answer(browser, element_id: str):
    """An element of the page a form's submit leads to: the click returns
    before that page has loaded, so it is waited for (a loaded machine takes
    longer), and a page without it fails after 20 s."""
    from selenium.webdriver.support import expected_conditions
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(browser, 20).until(expected_conditions.presence_of_element_located(("id", element_id)))


def test_every_page_loads_in_the_browser(server, browser):
    base, site_path = server
    night = sorted(p.name for p in (site_path.parent / "captures").iterdir() if p.name[:4].isdigit())[-1]
    assert "Latest night" in visit(browser, base + "/", "overview")
    assert night in visit(browser, base + "/nights", "nights")
    page = visit(browser, f"{base}/nights/{night}", "night")
    assert page.count("<figure>") == 3
    assert "<h2>Consistency</h2>" in visit(browser, f"{base}/nights/{night}/report", "report")
    page = visit(browser, base + "/plants/A1", "plant")
    images = browser.find_elements("tag name", "img")
    assert len(images) == 3, "the growth curve and two nights"
    assert all(browser.execute_script("return arguments[0].naturalWidth", img) > 0 for img in images)
    visit(browser, base + "/live", "live")
    live = browser.find_element("tag name", "img")
    assert browser.execute_script("return arguments[0].naturalWidth", live) == 320


def test_roster_edit_is_saved_and_an_invalid_one_refused(server, browser):
    base, site_path = server
    roster = site_path.parent / "roster.toml"
    browser.get(f"{base}/roster?token={TOKEN}")  # the printed link: sets the cookie
    name = field(browser, "A2", "name")
    name.clear()
    name.send_keys("second, moved to the window")
    field(browser, "A2", "", "button").click()
    assert "Saved A2" in answer(browser, "saved").text
    browser.save_screenshot(str(ARTIFACTS / "roster-saved.png"))
    text = roster.read_text()
    assert 'name = "second, moved to the window"' in text and "# a comment that must survive edits" in text

    zoom = field(browser, "B3", "zoom")
    zoom.clear()
    zoom.send_keys("99")
    field(browser, "B3", "", "button").click()
    problems = answer(browser, "problems").text
    browser.save_screenshot(str(ARTIFACTS / "roster-refused.png"))
    assert "refused" in problems and "zoom = 99" in problems and "must be in 0..16" in problems
    assert roster.read_text() == text, "a refused edit leaves the file as it was"


def test_another_address_needs_the_token(imaged_site):
    app = create_app(load_site(imaged_site), Access(TOKEN, from_lab=True))
    remote = app.test_client()
    elsewhere = {"REMOTE_ADDR": "192.0.2.7"}  # an address of the documentation range, never contacted
    for path in ("/", "/nights", "/roster", "/plants/A1", "/live.jpg"):
        assert remote.get(path, environ_base=elsewhere).status_code == 403, path
    assert (
        remote.get("/nights", environ_base=elsewhere, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    )
    before = (imaged_site.parent / "roster.toml").read_text()
    assert (
        remote.post(
            "/roster/A1", data={"name": "x", "pan": "1", "tilt": "-30", "zoom": "3"}, environ_base=elsewhere
        ).status_code
        == 403
    )
    local = app.test_client()
    assert local.get("/roster").status_code == 200, "reading from this computer needs no token"
    assert local.post("/roster/A1", data={"name": "x", "pan": "1", "tilt": "-30", "zoom": "3"}).status_code == 403, (
        "every write needs the token, even from this computer"
    )
    assert (imaged_site.parent / "roster.toml").read_text() == before


def test_no_live_frame_while_a_night_holds_the_rig(imaged_site):
    site = load_site(imaged_site)
    client = create_app(site, Access(TOKEN, from_lab=True), grab=grab_frame).test_client()
    with exclusive(state_dir(site) / RIG_LOCK, "a night"):
        answer = client.get("/live.jpg")
    assert answer.status_code == 409 and b"busy" in answer.data


def test_serving_beyond_loopback_needs_the_labs_token(imaged_site):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "scheduler.cli",
            "serve",
            "--site",
            str(imaged_site),
            "--host",
            "0.0.0.0",
            "--port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin"},
        cwd=REPO,
    )
    assert result.returncode == 2
    assert "--host = '0.0.0.0': serving beyond this computer needs the lab's token" in result.stderr
