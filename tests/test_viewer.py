"""The viewer (GET /viewer): its API side over real HTTP, and the page in a real headless Chromium.

The server is `amr serve` on the shipped bundle, with an API key, in its own process: the page
must load without the key, ask for it, and register the bunny example with it. With
AMR_VIEWER_TEST_URL set, the tests run against that server instead (one started with
AMR_API_KEY=viewer-test-key): scripts/container_smoke.sh checks the container's viewer this way.
"""

import base64
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from browser import distinct_colours, element_pixels, headless_chromium, severe_console_errors
from conftest import REPO_ROOT
from live_server import wait_ready
from test_api import _free_port

from amr.runtime.bundle import DEFAULT_BUNDLE

KEY = "viewer-test-key"
AUTH = {"X-API-Key": KEY}
EXAMPLE = REPO_ROOT / "examples" / "bunny"
DISPLAY_POINTS = 3000
# The page's cloud colours (viewer.js COLOURS), RGB
SOURCE_RGB, TARGET_RGB = (0xF2, 0x8E, 0x2B), (0x4E, 0x79, 0xA7)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """`amr serve` on the shipped bundle with an API key; yields its base URL."""
    if os.environ.get("AMR_VIEWER_TEST_URL"):
        yield os.environ["AMR_VIEWER_TEST_URL"].rstrip("/")
        return
    if not (DEFAULT_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"needs the shipped bundle in {DEFAULT_BUNDLE}")
    port = _free_port()
    log = tmp_path_factory.mktemp("viewer") / "server.log"
    env = {**os.environ, "AMR_API_KEY": KEY, "OMP_NUM_THREADS": "1"}
    with open(log, "w") as out:
        process = subprocess.Popen([sys.executable, "-m", "amr.cli", "serve", "--port", str(port), "--bundle",
                                    str(DEFAULT_BUNDLE)], cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, timeout_s=120, process=process)
        yield url
    finally:
        process.terminate()
        process.wait(timeout=30)


def _cloud(encoded: dict) -> np.ndarray:
    assert encoded["dtype"] == "float32"
    return np.frombuffer(base64.b64decode(encoded["data"]), dtype="<f4").reshape(encoded["shape"])


def _register_example(url: str, **fields) -> dict:
    files = {side: (f"{side}.npy", (EXAMPLE / f"{side}.npy").read_bytes()) for side in ("source", "target")}
    response = httpx.post(f"{url}/v1/register/files", files=files, data=fields, headers=AUTH, timeout=120)
    assert response.status_code == 200, response.text
    return response.json()


# ---------------------------------------------------------------- the API side
def test_the_page_its_scripts_and_the_examples_need_no_key_but_registration_does(server):
    page = httpx.get(f"{server}/viewer")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "/viewer/static/viewer.js" in page.text and "cdn" not in page.text.lower()
    for script in ("viewer.js", "vendor/three/three.module.min.js", "vendor/three/OrbitControls.js",
                   "vendor/three/LICENSE"):
        assert httpx.get(f"{server}/viewer/static/{script}").status_code == 200, script
    listing = httpx.get(f"{server}/viewer/examples").json()["examples"]
    bunny = next(example for example in listing if example["name"] == "bunny")
    fetched = httpx.get(server + bunny["files"]["source"])
    assert fetched.content == (EXAMPLE / "source.npy").read_bytes()
    assert httpx.get(f"{server}/viewer/examples/bunny/README.md").status_code == 404
    assert httpx.get(f"{server}/viewer/examples/..%2Fbunny/source.npy").status_code == 404
    assert httpx.get(f"{server}/v2/models").status_code == 401


def test_display_points_return_the_clouds_subsampled_and_each_steps_anchors(server):
    result = _register_example(server, display_points=str(DISPLAY_POINTS))
    display = result["display"]
    source, target = np.load(EXAMPLE / "source.npy"), np.load(EXAMPLE / "target.npy")
    assert display["source_total"] == len(source) and display["target_total"] == len(target)
    shown = _cloud(display["source"])
    assert shown.shape == (DISPLAY_POINTS, 3)
    # a subset of the cloud as sent, not a resampling of it
    assert np.isin(shown.view([("", "<f4")] * 3), source.astype("<f4").view([("", "<f4")] * 3)).all()
    assert len(display["steps"]) == len(result["steps"])
    assert display["steps"][0]["source_anchors"] is None  # the prior reads no anchors
    for step, drawn in zip(result["steps"][1:], display["steps"][1:], strict=True):
        anchors = _cloud(drawn["source_anchors"])
        assert anchors.shape == (step["src_anchors"], 3)
        assert _cloud(drawn["target_anchors"]).shape == (step["tgt_anchors"], 3)
        # superpoints of the source, in its own frame: each lies within a few voxels of a source point
        nearest = np.min(np.linalg.norm(anchors[:, None, :] - source[None, ::7, :], axis=2), axis=1)
        assert nearest.max() < 5 * result["scale"]["voxel_size"]
    assert _register_example(server)["display"] is None


def test_display_points_out_of_range_are_refused_with_the_limit_named(server):
    files = {side: (f"{side}.npy", (EXAMPLE / f"{side}.npy").read_bytes()) for side in ("source", "target")}
    for bad in ("0", "200001", "many"):
        response = httpx.post(f"{server}/v1/register/files", files=files, data={"display_points": bad},
                              headers=AUTH, timeout=60)
        assert response.status_code == 422, (bad, response.text)
        assert response.json()["error"]["code"] == "invalid_request"
        assert "display_points" in response.text


# ---------------------------------------------------------------- the page
def _wait_for(driver, predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}; status: " + \
            driver.find_element("id", "status").text
        time.sleep(0.2)


def _colour_share(pixels: np.ndarray, rgb: tuple[int, int, int]) -> float:
    return float((np.abs(pixels.astype(int) - rgb).max(axis=2) < 24).mean())


def test_the_viewer_registers_the_bunny_example_and_draws_it_in_a_real_browser(server):
    from selenium.webdriver.support.ui import Select

    with headless_chromium() as driver:
        driver.get(f"{server}/viewer")
        body = driver.find_element("tag name", "body")
        _wait_for(driver, lambda: body.get_attribute("data-state") in ("needs-key", "ready", "error"), 30, "the page")
        assert body.get_attribute("data-state") == "needs-key"  # the server has a key: the page asks
        driver.find_element("id", "api-key").send_keys(KEY)
        driver.find_element("id", "key-submit").click()
        _wait_for(driver, lambda: body.get_attribute("data-state") == "ready", 30, "the key")
        # the one error so far is the 401 that made the page ask for the key
        assert [message for message in severe_console_errors(driver) if "401" not in message] == []
        assert "indoor" in driver.find_element("id", "model").text
        blank = element_pixels(driver, driver.find_element("id", "view"))
        assert distinct_colours(blank) <= 2  # nothing drawn yet

        Select(driver.find_element("id", "example")).select_by_value("bunny")
        driver.find_element("id", "register").click()
        _wait_for(driver, lambda: body.get_attribute("data-state") in ("registered", "error"), 120, "registration")
        assert body.get_attribute("data-state") == "registered", driver.find_element("id", "status").text
        time.sleep(0.5)  # a few animation frames
        canvas = driver.find_element("id", "view")
        after = element_pixels(driver, canvas)
        assert distinct_colours(after) > 20
        assert _colour_share(after, SOURCE_RGB) > 0.002 and _colour_share(after, TARGET_RGB) > 0.002

        # the transform shown is the API's for the same request (the registration is deterministic)
        shown = np.array(json.loads(driver.find_element("id", "transform").get_attribute("data-transform")))
        api = _register_example(server, display_points="40000")
        np.testing.assert_array_equal(shown, np.array(api["transform"]))
        printed = np.array([[float(v) for v in line.split()] for line in
                            driver.find_element("id", "transform").text.splitlines()])
        np.testing.assert_allclose(printed, api["transform"], atol=1e-6)
        expected = "yes" if api["registered"] else "no"
        assert driver.find_element("id", "registered").text == expected
        assert "of 40" in driver.find_element("id", "display-note").text or "all" in \
            driver.find_element("id", "display-note").text

        # the step slider: the last step is shown first, with its anchors; "before" moves the source back
        slider = driver.find_element("id", "step")
        positions = int(slider.get_attribute("max")) + 1
        assert positions >= len(api["steps"]) + 1
        label = driver.find_element("id", "step-label")
        if api["steps"][-1]["src_anchors"] is not None and positions == len(api["steps"]) + 1:
            assert label.get_attribute("data-anchors") == \
                f"{api['steps'][-1]['src_anchors']},{api['steps'][-1]['tgt_anchors']}"
        driver.execute_script("arguments[0].value = 0; arguments[0].dispatchEvent(new Event('input'));", slider)
        time.sleep(0.5)
        assert body.get_attribute("data-shown-step") == "0" and "before" in label.text
        before = element_pixels(driver, canvas)
        assert np.abs(before.astype(int) - after.astype(int)).max(axis=2).astype(bool).mean() > 0.001
        assert severe_console_errors(driver) == []

        screenshots = os.environ.get("AMR_SCREENSHOT_DIR")
        if screenshots:
            driver.execute_script("arguments[0].value = arguments[0].max; arguments[0].dispatchEvent(new Event('input'));",
                                  slider)
            time.sleep(0.5)
            driver.save_screenshot(str(Path(screenshots) / "viewer.png"))


def test_the_viewer_uploads_the_users_files_and_shows_the_apis_error_for_a_bad_one(server, tmp_path):
    tiny = tmp_path / "tiny.npy"
    np.save(tiny, np.random.default_rng(0).uniform(size=(50, 3)).astype(np.float32))
    room = REPO_ROOT / "examples" / "synth_room"
    with headless_chromium() as driver:
        driver.get(f"{server}/viewer")
        body = driver.find_element("tag name", "body")
        _wait_for(driver, lambda: body.get_attribute("data-state") in ("needs-key", "ready"), 30, "the page")
        if body.get_attribute("data-state") == "needs-key":
            driver.find_element("id", "api-key").send_keys(KEY)
            driver.find_element("id", "key-submit").click()
            _wait_for(driver, lambda: body.get_attribute("data-state") == "ready", 30, "the key")
        driver.find_element("id", "source-file").send_keys(str(tiny))
        driver.find_element("id", "target-file").send_keys(str(room / "target.npy"))
        driver.find_element("id", "register").click()
        _wait_for(driver, lambda: body.get_attribute("data-state") in ("registered", "error"), 60, "the answer")
        assert body.get_attribute("data-state") == "error"
        status = driver.find_element("id", "status").text
        assert "invalid_point_cloud" in status and "50" in status, status

        driver.find_element("id", "source-file").send_keys(str(room / "source.npy"))
        driver.find_element("id", "register").click()
        _wait_for(driver, lambda: body.get_attribute("data-state") in ("registered", "error"), 120, "the answer")
        assert body.get_attribute("data-state") == "registered", driver.find_element("id", "status").text
        assert "source.npy onto target.npy" in driver.find_element("id", "status").text
        truth = np.loadtxt(room / "T_target_source.txt")
        shown = np.array(json.loads(driver.find_element("id", "transform").get_attribute("data-transform")))
        assert np.abs(shown[:3, 3] - truth[:3, 3]).max() < 0.1  # the example room registers
