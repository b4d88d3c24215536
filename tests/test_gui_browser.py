"""dexmpc gui in a real browser: headless Chromium (Debian's chromium and chromium-driver) driven by
Selenium against the GUI on a free loopback port."""

from __future__ import annotations

import io
import shutil
import socket
import time

import numpy as np
import pytest

pytest.importorskip("viser")
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the test extra) is not installed")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or DRIVER is None,
    reason="headless Chromium needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)",
)

from PIL import Image  # noqa: E402
from selenium.common.exceptions import TimeoutException  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402

from dexmpc.cost.weights import load_cost_config  # noqa: E402
from dexmpc.gui.app import GuiSession  # noqa: E402
from dexmpc.runtime.spec import RunSpec  # noqa: E402

WAIT_S = 60.0  # software WebGL on a busy 2-core machine renders a frame in seconds


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_for(condition, what: str, state=None) -> None:
    """Poll `condition` until WAIT_S; `state()` says what the session was doing, for the failure."""
    end = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"gave up after {WAIT_S} s waiting for {what}" + (f" ({state()})" if state else ""))
        time.sleep(0.1)


@pytest.fixture(scope="module")
def session():
    gui = GuiSession(RunSpec("rolling", seed=0, realtime=True, nthread=1), port=_free_port()).start()
    yield gui
    gui.close()


@pytest.fixture(scope="module")
def browser(session):
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    # software WebGL (SwiftShader): a headless machine has no GPU
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--window-size=640,480"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.get(session.url)
    _wait_for(lambda: driver.find_elements(By.TAG_NAME, "canvas"), "the 3D canvas")
    yield driver
    driver.quit()


def _canvas(browser) -> np.ndarray:
    """The 3D canvas (the largest) as grey levels; a screenshot the busy renderer does not answer
    within chromedriver's 10 s is asked for again, until WAIT_S."""
    end = time.monotonic() + WAIT_S
    while True:
        canvas = max(browser.find_elements(By.TAG_NAME, "canvas"), key=lambda c: c.size["width"] * c.size["height"])
        try:
            return np.asarray(Image.open(io.BytesIO(canvas.screenshot_as_png)).convert("L"), dtype=float)
        except TimeoutException:
            if time.monotonic() > end:
                raise


def _drawn(browser) -> bool:
    return _canvas(browser).std() > 10.0  # a blank canvas is one colour


def test_the_canvas_draws_the_scene(browser) -> None:
    _wait_for(lambda: _drawn(browser), "the hand drawn on the canvas")


def test_the_view_changes_as_the_plant_moves(browser, session) -> None:
    _wait_for(lambda: _drawn(browser), "the hand drawn on the canvas")
    before = _canvas(browser)
    updates = session.view_updates
    session.request_replace_ball()  # the ball goes back to the palm (and the hand moves on)

    def state() -> str:
        return (f"view updates {updates} -> {session.view_updates}, plant t = {session.loop.plant.time:.2f} s, "
                f"message {session.message!r}, error {session.error!r}")

    _wait_for(lambda: np.abs(_canvas(browser) - before).mean() > 0.5, "the view to change", state)


def test_a_weight_typed_in_the_browser_reaches_the_planner(browser, session) -> None:
    label = browser.find_element(By.XPATH, "//label[normalize-space(text())='orientation']")
    field = browser.find_element(By.ID, label.get_attribute("for"))
    field.send_keys(Keys.CONTROL, "a")
    field.send_keys("77", Keys.ENTER)
    _wait_for(lambda: session.task.objective.cost.weights.orientation == 77.0, "the weight in the planner")


def test_save_weights_clicked_in_the_browser_writes_a_file_that_loads(browser, session, tmp_path) -> None:
    path = tmp_path / "saved.toml"
    # viser's text field is the first input after its label (it has no id the label names)
    field = browser.find_element(By.XPATH, "(//label[normalize-space(text())='File']/following::*"
                                           "[self::input or self::textarea])[1]")  # fmt: skip
    field.send_keys(Keys.CONTROL, "a")
    field.send_keys(str(path), Keys.ENTER)
    _wait_for(lambda: session._save_path.value == str(path), "the file name in the session")
    browser.find_element(By.XPATH, "//button[normalize-space()='Save weights']").click()
    _wait_for(path.exists, "the saved file")
    assert load_cost_config(path, session.task.cost).weights == session.task.cost.weights
