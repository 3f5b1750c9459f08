"""The viewer in a real browser: headless Chromium (installed by .ci/run) draws the splats where the objects are
and scrubbing changes the picture."""

import shutil
import time

import cv2
import numpy as np
import pytest
from conftest import FIXTURE_ROOT, make_fixture_run
from test_view import serving

import warpgs as wg

selenium = pytest.importorskip("selenium")
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(CHROMIUM is None or DRIVER is None, reason="chromium / chromedriver not installed")

# The page's initial orbit camera (warpgs/view/frontend/src/main.js): yaw, pitch, distance about the
# ground truth's frame-0 centroid, 50 degree vertical field of view, a 960 x 640 canvas.
YAW, PITCH, DISTANCE, FOV, WIDTH, HEIGHT = 0.8, 0.5, 1.2, np.radians(50), 960, 640
BACKGROUND = np.array([26, 20, 20])  # the page's clear colour (0.08, 0.08, 0.1), in OpenCV's BGR order


def _project(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    eye = target + DISTANCE * np.array([np.cos(PITCH) * np.cos(YAW), np.cos(PITCH) * np.sin(YAW), np.sin(PITCH)])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - eye
    x, y, z = rel @ right, rel @ up, rel @ forward
    f = HEIGHT / (2 * np.tan(FOV / 2))
    return np.stack([WIDTH / 2 + f * x / z, HEIGHT / 2 - f * y / z], 1)


@pytest.fixture(scope="module")
def browser_page(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader", "--window-size=1500,900"):
        options.add_argument(arg)
    with serving(make_fixture_run(tmp_path_factory.mktemp("run"))) as server:
        driver = webdriver.Chrome(service=Service(DRIVER), options=options)
        driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
        yield driver
        driver.quit()


def _canvas(driver) -> np.ndarray:
    from selenium.webdriver.common.by import By

    png = driver.find_element(By.ID, "view").screenshot_as_png
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST)


def _wait_loaded(driver, timeout=300):
    from selenium.webdriver.common.by import By

    end = time.time() + timeout
    while time.time() < end:
        status = driver.find_element(By.ID, "status").text
        if "Gaussians" in status:
            time.sleep(1.0)  # a few animation frames
            return status
        assert not status.startswith("error"), status
        time.sleep(0.5)
    pytest.fail("the page did not load a scene")


def test_splats_are_drawn_where_the_objects_are_and_scrubbing_changes_the_picture(browser_page):
    driver = browser_page
    status = _wait_loaded(driver)
    assert "bowling/scene_00000" in status
    first = _canvas(driver)
    drawn = np.abs(first.astype(int) - BACKGROUND).sum(2) > 30
    assert drawn.mean() > 0.002, "no splats were drawn"
    scene = wg.data.Scene(FIXTURE_ROOT / "bowling" / "test" / "scene_00000")
    means = scene.gaussians(0).means.numpy()  # the page orbits their centroid
    centres = scene.ground_truth()["poses"][0, :, :3, 3]  # every object's true centre at frame 0
    pixels = np.round(_project(centres, means.mean(0))).astype(int)
    hits = [bool(drawn[max(0, y - 2):y + 3, max(0, x - 2):x + 3].any()) for x, y in pixels
            if 0 <= x < WIDTH and 0 <= y < HEIGHT]
    assert len(hits) >= 3 and np.mean(hits) >= 0.8, (pixels, hits)
    # Scrub to a later frame: the ball has rolled on, so the picture changes.
    driver.execute_script("const s = document.getElementById('frame'); s.value = '20';"
                          "s.dispatchEvent(new Event('input'));")
    time.sleep(1.5)
    later = _canvas(driver)
    changed = (np.abs(later.astype(int) - first.astype(int)).sum(2) > 30).mean()
    assert changed > 0.001, "scrubbing did not change the picture"
