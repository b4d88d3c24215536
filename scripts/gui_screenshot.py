"""Make the README's GUI screenshot (docs/images/gui.png) in headless Chromium, as the browser tests
drive it: rolling -y in real time, the page at 1280x1000 after the plots have filled.
Usage: python scripts/gui_screenshot.py [OUT.png]   (needs Debian's chromium and chromium-driver)"""

from __future__ import annotations

import shutil
import socket
import sys
import time

from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service

from dexmpc.gui.app import GuiSession
from dexmpc.runtime.spec import RunSpec

SETTLE_S = 25.0  # software WebGL on 2 cores: the first frames take seconds

if __name__ == "__main__":
    out = sys.argv[1] if len(sys.argv) > 1 else "docs/images/gui.png"
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    session = GuiSession(RunSpec("rolling", realtime=True), port=port).start()
    options = Options()
    options.binary_location = shutil.which("chromium") or shutil.which("chromium-browser")
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--window-size=1280,1000"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(session.url)
        time.sleep(SETTLE_S)
        driver.save_screenshot(out)
        print(f"wrote {out}")
    finally:
        driver.quit()
        session.close()
