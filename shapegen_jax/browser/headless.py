"""A headless Chromium driven by selenium: how the tests use the tools in a real browser,
and how `--screenshot` writes a PNG of a tool's page.

    with HeadlessBrowser() as browser:
        browser.open(server)                  # waits until the page is connected
        browser.click_canvas(412, 300)        # a click on the 3D view, canvas pixels
        browser.click_button("Save")
        browser.screenshot("annotate.png")

The browser is Debian's `chromium` with its `chromium-driver` (launch/setup.sh installs
both). WebGL runs on SwiftShader, Chromium's CPU renderer, so no GPU is needed. Selenium
is given the driver's path, so it never tries to download one.
"""

from __future__ import annotations

import os
from pathlib import Path
import shutil
import time

import numpy as np
from selenium import webdriver
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By

from shapegen_jax.browser.scene import url
from shapegen_jax.errors import ShapeGenError
from shapegen_jax.geometry import transforms as T

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
DRIVERS = ("chromedriver", "chromium-driver")
# Debian puts the driver beside the browser's own files.
DRIVER_PATHS = ("/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver")


class BrowserUnavailable(ShapeGenError):
    """Chromium or its driver is missing or does not start."""


def _find(names, paths=()) -> str | None:
    for name in names:
        found = shutil.which(name)
        if found:
            return found
    return next((p for p in paths if os.path.exists(p)), None)


class HeadlessBrowser:
    """A headless Chromium window of width x height CSS pixels (module docstring)."""

    def __init__(self, width: int = 1280, height: int = 800):
        browser, driver = _find(BROWSERS), _find(DRIVERS, DRIVER_PATHS)
        if browser is None or driver is None:
            missing = " and ".join(n for n, p in (("chromium", browser),
                                                  ("chromium-driver", driver)) if p is None)
            raise BrowserUnavailable(f"{missing} not found on PATH; run launch/setup.sh "
                                     "(apt-get install chromium chromium-driver)")
        options = Options()
        options.binary_location = browser
        for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                         "--hide-scrollbars", f"--window-size={width},{height}",
                         "--force-device-scale-factor=1"):
            options.add_argument(argument)
        # Selenium Manager would look for a driver online; ours is given.
        os.environ.setdefault("SE_AVOID_STATS", "true")
        try:
            self.driver = webdriver.Chrome(service=Service(executable_path=driver),
                                           options=options)
        except WebDriverException as error:
            first = (error.msg or str(error)).strip().splitlines()[0]
            raise BrowserUnavailable(f"{browser} did not start through {driver}: "
                                     f"{first}") from None
        self.driver.set_window_size(width, height)

    def __enter__(self) -> "HeadlessBrowser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.driver.quit()

    def open(self, server, timeout: float = 60.0) -> None:
        """Loads a viser server's page and waits until it is connected and its canvas
        has a size (the scene is drawing)."""
        before = len(server.get_clients())
        self.driver.get(url(server))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            canvas = self.driver.find_elements(By.TAG_NAME, "canvas")
            if (len(server.get_clients()) > before and canvas
                    and canvas[0].size["width"] > 0):
                self._dismiss_notifications()
                return
            time.sleep(0.1)
        raise BrowserUnavailable(f"{url(server)}: the page did not connect within "
                                 f"{timeout:.0f} s")

    def _dismiss_notifications(self) -> None:
        """Closes viser's "software WebGL" notice, which would cover part of the view."""
        time.sleep(0.5)   # it appears just after connecting
        for button in self.driver.find_elements(By.CSS_SELECTOR,
                                                ".mantine-Notification-closeButton"):
            try:
                button.click()
            except WebDriverException:
                pass

    def canvas_size(self) -> tuple[int, int]:
        """(width, height) of the 3D view in CSS pixels."""
        size = self._canvas().size
        return int(size["width"]), int(size["height"])

    def _canvas(self):
        return self.driver.find_element(By.TAG_NAME, "canvas")

    def click_canvas(self, x: float, y: float) -> None:
        """A left click at canvas pixel (x, y), origin at the top-left corner."""
        width, height = self.canvas_size()
        # Selenium 4 offsets are from the element's centre.
        ActionChains(self.driver).move_to_element_with_offset(
            self._canvas(), int(round(x - width / 2)), int(round(y - height / 2))
        ).click().perform()

    def click_button(self, text: str, timeout: float = 20.0) -> None:
        """Clicks the GUI button whose label is `text`, waiting for it to appear (the
        server sends GUI elements after the page asks for them)."""
        deadline = time.monotonic() + timeout
        while True:
            for button in self.driver.find_elements(By.TAG_NAME, "button"):
                try:
                    if button.text.strip() == text:
                        button.click()
                        return
                except WebDriverException:   # re-rendered while we looked: look again
                    break
            if time.monotonic() > deadline:
                raise BrowserUnavailable(f"no button labelled {text!r} on the page after "
                                         f"{timeout:.0f} s")
            time.sleep(0.1)

    def page_text(self) -> str:
        """Everything the page shows as text (GUI labels, messages)."""
        return self.driver.find_element(By.TAG_NAME, "body").text

    def wait_for_text(self, text: str, timeout: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.page_text():
                return True
            time.sleep(0.1)
        return False

    def screenshot(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.driver.save_screenshot(str(path))
        return path


def project(points: np.ndarray, position: np.ndarray, wxyz: np.ndarray, fov: float,
            width: int, height: int) -> np.ndarray:
    """Pixels [N, 2] (x right, y down, origin top-left) of world points [N, 3] seen by a
    viser camera (client.camera's position, wxyz and vertical field of view in radians:
    P_world = R P_camera + t, the camera looking along its +z with +y down, as OpenCV)
    on a width x height canvas."""
    rotation = T.quaternion_to_matrix(np.asarray(wxyz, float))
    camera = (np.asarray(points, float) - np.asarray(position, float)) @ rotation
    focal = 0.5 * height / np.tan(0.5 * fov)
    return np.stack([0.5 * width + focal * camera[:, 0] / camera[:, 2],
                     0.5 * height + focal * camera[:, 1] / camera[:, 2]], -1)


__all__ = ["BrowserUnavailable", "HeadlessBrowser", "project"]
