"""The live view: its state over real HTTP on loopback, and the page in a real headless
Chromium (Debian's, driven by selenium): it loads, updates, and its screenshot shows the
belief. Without Chromium the browser test is skipped, except where ONBOARD_REQUIRE_BROWSER is
set (CI installs it)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import threading
import urllib.request

import numpy as np
import pytest

from onboard.config import Config, build
from onboard.pipeline import Measurement, Pipeline
from onboard.sensors import Pose
from onboard.webview import LOG_FLOOR, LiveView, belief_bytes

EMITTER = (130.0, 60.0)


def searched_pipeline(rng) -> Pipeline:
    """A pipeline whose belief has narrowed on ``EMITTER`` from a few bearings."""
    config = build(Config, {"sensor": {"modality": "bearing"}, "mission_id": "view-test"})
    p = Pipeline(config, planner=None)
    sensor = config.sensor_for()
    for k in range(12):
        pose = Pose(20.0 + 14.0 * k, 20.0 + 5.0 * k, 0.0)
        p.ingest.belief.update(sensor.sample(pose, EMITTER, rng), pose)
        p.ingest.measurements.append(Measurement(1000 * k, pose, 0.0, p.estimate()))
    return p


def get(url: str) -> bytes:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(url, timeout=5) as r:
        return r.read()


def test_belief_bytes_are_the_log_scale_written_out(rng):
    b = rng.random((7, 7)) ** 20
    got = np.frombuffer(belief_bytes(b), dtype=np.uint8).reshape(7, 7)
    for i in range(7):
        for j in range(7):
            ratio = max(b[i, j] / b.max(), LOG_FLOOR)
            want = round(255 * (1 + np.log(ratio) / -np.log(LOG_FLOOR)))
            assert got[i, j] == want


def test_the_state_is_the_pipelines(rng):
    p = searched_pipeline(rng)
    view = LiveView("127.0.0.1:0").start()
    try:
        assert get(view.url).startswith(b"<!doctype html>")
        assert get(view.url + "state.json") == b"{}"
        view.publish(p, 0.0)
        view.publish(p, 0.5)  # within the second: not a new snapshot
        s = json.loads(get(view.url + "state.json"))
        assert s["seq"] == 1 and s["mission_id"] == "view-test" and s["readings"] == 0
        cells = np.frombuffer(base64.b64decode(s["belief_b64"]), dtype=np.uint8)
        assert cells.size == s["n"] ** 2
        assert int(np.argmax(cells)) == int(np.argmax(p.filter.belief))
        e = p.estimate()
        assert s["estimate"]["north_m"] == e.mean_north_m
        assert len(s["track"]) == 12 and s["region90"]
        with pytest.raises(urllib.error.HTTPError):
            get(view.url + "nothing")
    finally:
        view.stop()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
needs_browser = pytest.mark.skipif(
    not (CHROMIUM and DRIVER) and not os.environ.get("ONBOARD_REQUIRE_BROWSER"),
    reason="Chromium and chromedriver not installed (Debian: chromium chromium-driver)")


@needs_browser
def test_the_page_loads_updates_and_shows_the_belief(rng, tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service as DriverService
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    p = searched_pipeline(rng)
    view = LiveView("127.0.0.1:0").start()
    halt = threading.Event()

    def publish():  # as the service's loop does, once a second, a few times faster here
        t = 0.0
        while not halt.wait(0.25):
            t += 1.0
            view.publish(p, t)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1000,900",
                 f"--user-data-dir={tmp_path / 'profile'}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=DriverService(executable_path=DRIVER))
    try:
        driver.set_page_load_timeout(20)
        driver.get(view.url)
        wait = WebDriverWait(driver, 20)
        wait.until(lambda d: int(d.find_element(By.ID, "updates").text) >= 3)
        assert driver.find_element(By.ID, "state").text == "waiting"
        assert "north" in driver.find_element(By.ID, "estimate").text
        shot = tmp_path / "live.png"
        driver.find_element(By.ID, "map").screenshot(str(shot))
    finally:
        driver.quit()
        halt.set()
        publisher.join(5)
        view.stop()
    import matplotlib.image

    img = matplotlib.image.imread(shot)[..., :3]
    h, w, _ = img.shape
    # The emitter's place on the canvas (north up, east right) is bright (viridis' yellow
    # end), a far corner is dark (its purple end): the belief is drawn where it is.
    y, x = int((1 - EMITTER[0] / 200.0) * h), int(EMITTER[1] / 200.0 * w)
    peak = img[max(y - 15, 0):y + 15, max(x - 15, 0):x + 15]
    assert (peak[..., 0] + peak[..., 1] > 1.4).any(), "no bright cell near the emitter"
    corner = img[h - 20:, w - 20:]
    assert corner[..., 2].mean() > corner[..., 1].mean(), "the far corner is not dark purple"
    if os.environ.get("ONBOARD_SCREENSHOT"):
        shutil.copy(shot, os.environ["ONBOARD_SCREENSHOT"])
