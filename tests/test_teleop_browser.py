"""End to end: the teleoperation page in headless Chromium, driven with key presses.

Needs Debian's `chromium` and `chromium-driver` (`.ci/run` installs them where it can) and the
`selenium` package (the `test` extra); without them the test is skipped, saying what is
missing. No browser is ever downloaded. Set ARBJAX_TELEOP_SCREENSHOT=PATH to keep a
screenshot from a decision point, else mid-episode (docs/teleop.png is made so), and
ARBJAX_TELEOP_RUN=DIR to drive a real trained run instead of the tiny one.
"""

import io
import os
import pathlib
import shutil
import struct
import time

import numpy as np
import pytest
from teleop_fixtures import loaded_run

from arbjax.teleop import recording, server

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-quic",
         "--no-first-run", "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]
WINDOW = (1120, 1000)


def _missing() -> str | None:
    for path, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not os.access(path, os.X_OK):
            return f"{path} not found: install Debian's {package} (apt-get install -y chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the selenium package is not installed (pip install -e '.[test]')"
    return None


@pytest.fixture()
def browser(tmp_path):
    reason = _missing()
    if reason:
        pytest.skip(f"browser test skipped: {reason}")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS + [f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={WINDOW[0]},{WINDOW[1]}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def frame(driver):
    return driver.execute_script("return window.teleop.frame")


class Keys:
    """Holds arrow keys toward the goal, pressing and releasing only the ones that change."""

    NAMES = {"up": "ARROW_UP", "down": "ARROW_DOWN", "left": "ARROW_LEFT", "right": "ARROW_RIGHT"}

    def __init__(self, driver):
        from selenium.webdriver.common.action_chains import ActionChains
        from selenium.webdriver.common.keys import Keys as K

        self.driver, self.chains, self.k, self.held = driver, ActionChains, K, set()

    def hold(self, wanted: set[str]) -> None:
        chain = self.chains(self.driver)
        for name in self.held - wanted:
            chain.key_up(getattr(self.k, self.NAMES[name]))
        for name in wanted - self.held:
            chain.key_down(getattr(self.k, self.NAMES[name]))
        if wanted != self.held:
            chain.perform()
        self.held = set(wanted)


def toward(f) -> set[str]:
    (gx, gy), (x, y) = f["scene"]["goals"][f["goal"]], f["gripper"]
    wanted = set()
    if abs(gx - x) > 0.01:
        wanted.add("up" if gx > x else "down")
    if abs(gy - y) > 0.01:
        wanted.add("left" if gy > y else "right")  # +y is the robot's left, drawn to the left
    return wanted or {"up"}


def drive_episode(driver, keys, on_step=None, timeout=30.0):
    """Keys toward the page's goal until the episode it started ends; returns the last frame."""
    episode = frame(driver)["episode"]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        f = frame(driver)
        if f["episode"] != episode or f["phase"] == "ended":
            keys.hold(set())
            return f
        keys.hold(toward(f))
        if on_step:
            on_step(f)
        time.sleep(0.03)
    raise AssertionError(f"episode {episode} did not end within {timeout} s")


def test_a_person_drives_the_page_to_the_end_of_episodes(browser, tmp_path_factory, tmp_path):
    if os.environ.get("ARBJAX_TELEOP_RUN"):
        loaded = server.load_run(pathlib.Path(os.environ["ARBJAX_TELEOP_RUN"]))
        compiled = None
    else:
        _, loaded, compiled = loaded_run(tmp_path_factory)
    config = server.TeleopConfig(port=0, method="combined", assign_goals=True, record_dir=str(tmp_path / "rec"),
                                 end_pause_s=0.8)
    session = server.Session(loaded, config, compiled)
    srv, thread = server.serve_in_thread(session)
    try:
        browser.get(srv.url)
        deadline = time.monotonic() + 20
        while not (browser.execute_script("return window.teleop.connected") and frame(browser)):
            assert time.monotonic() < deadline, "the page never connected to the event stream"
            time.sleep(0.05)
        first = frame(browser)
        assert first["phase"] == "ready" and first["goal_source"] == "assigned" and first["method"] == "combined"
        keys = Keys(browser)
        shots = {}

        def mid_episode(f):
            if "mid" not in shots and f["step"] >= 25:
                shots["mid"] = browser.get_screenshot_as_png()
            if "decision" not in shots and f["step"] >= 1 and f["multimodal"]:
                shots["decision"] = browser.get_screenshot_as_png()

        end = drive_episode(browser, keys, mid_episode)
        assert end["phase"] == "ended" and end["outcome"] in ("success", "timeout"), end["outcome"]
        shots["end"] = browser.get_screenshot_as_png()

        # The person switches to Linear blending on the page: they lead, the robot helps, they arrive.
        browser.find_element("id", "method-blend").click()
        deadline = time.monotonic() + 10
        while not (frame(browser)["phase"] == "ready" and frame(browser)["method"] == "blend"):
            assert time.monotonic() < deadline, "the method switch never reached the server"
            time.sleep(0.05)
        end2 = drive_episode(browser, keys, mid_episode)
        assert end2["outcome"] == "success"
        size = browser.execute_script("return [window.innerWidth * devicePixelRatio, window.innerHeight * devicePixelRatio]")
        assert browser.execute_script("return window.teleop.rejected") == 0

        # A gamepad (the Gamepad API, stubbed: headless Chromium has no pad): the left stick pushed
        # up drives away from the robot (+x), through the page's dead zone and mapping; the episode
        # in progress at shutdown is recorded as aborted with the stick's action.
        deadline = time.monotonic() + 10
        while frame(browser)["phase"] != "ready":
            assert time.monotonic() < deadline, "no new episode after the second"
            time.sleep(0.05)
        browser.execute_script("""
            const pad = (a, axes) => [{connected: true, axes: axes,
                                       buttons: Array.from({length: 16}, (_, i) => ({pressed: a && i === 0}))}];
            window.__pad = pad(true, [0, 0]);
            navigator.getGamepads = () => window.__pad;
            setTimeout(() => { window.__pad = pad(false, [0, -0.8]); }, 300);""")
        deadline = time.monotonic() + 15
        while frame(browser)["step"] < 5 or frame(browser)["phase"] != "running":
            assert time.monotonic() < deadline, f"the gamepad never drove: {frame(browser)['phase']}"
            time.sleep(0.05)
        pad_frame = frame(browser)
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)

    files = recording.episode_files(tmp_path / "rec")
    assert len(files) == 3, files
    pad = recording.load_episode(files[2])
    assert pad.meta["outcome"] == "aborted" and pad.meta["goal_source"] == "assigned"
    assert pad.true_goal == pad_frame["goal"] and pad.steps >= 5
    np.testing.assert_allclose(pad.arrays["human_action"][:5], [[0.8, 0.0]] * 5, atol=1e-3)
    for path, want, f in ((files[0], "combined", end), (files[1], "blend", end2)):
        ep = recording.load_episode(path)
        assert ep.meta["method"] == want and ep.meta["goal_source"] == "assigned"
        assert ep.true_goal == f["goal"] and ep.meta["outcome"] == f["outcome"] and ep.steps == f["step"]
        # The keys really drove: key directions, never silence, at a tick rate near 20 Hz.
        norms = np.linalg.norm(ep.arrays["human_action"], axis=-1)
        assert np.mean(np.abs(norms - 1) < 1e-3) > 0.9, norms
        assert np.median(np.diff(ep.arrays["wall_time_s"])) == pytest.approx(0.05, abs=0.02)
    assert recording.load_episode(files[1]).arrays["gripper_pos"][-1] == pytest.approx(
        recording.load_episode(files[1]).arrays["goal_pos"][end2["goal"]], abs=0.03)

    import matplotlib.image as mpimg

    for name, png in shots.items():
        assert tuple(png_size(png)) == tuple(int(v) for v in size), (name, png_size(png), size)
        pixels = mpimg.imread(io.BytesIO(png), format="png")
        scene = pixels[60:660, 16:636, :3]  # the scene canvas: table, goals, arm, path
        assert scene.std() > 0.05 and len(np.unique(scene.reshape(-1, 3).round(2), axis=0)) > 50, name
        (tmp_path / f"{name}.png").write_bytes(png)
    keep = os.environ.get("ARBJAX_TELEOP_SCREENSHOT")
    if keep:  # a decision point if one came, else mid-episode
        shutil.copy(tmp_path / ("decision.png" if "decision" in shots else "mid.png"), keep)
