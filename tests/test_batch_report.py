"""`amr batch ... --report report.html` (amr.batch.report): the page real batches write through
the command line, opened from file:// in a real headless Chromium (tests/browser.py): its canvas
drawn and answering pan and zoom, one table row per pair with the results file's values, no
console error, nothing fetched from outside the file.

The batches run the shipped bundle (models/indoor): it is fast on these small scans and, being
calibrated, gives real `registered` verdicts and confidences, with a threshold to draw. Set
AMR_SCREENSHOT_DIR to keep a screenshot of the whole page there (batch_report.png).
"""

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from browser import distinct_colours, element_pixels, headless_chromium, severe_console_errors
from conftest import write_sliding_scans

from amr.batch.report import DisplayCloud, display_cloud, report_batch, write_report
from amr.cli import main

pytest.importorskip("onnxruntime")

NUM_SCANS = 5
BATCH = ["--workers", "1", "--threads", "1", "--hypotheses", "1", "--quiet"]
ROWS_SCRIPT = """return Array.from(document.querySelectorAll('#pairs tbody tr')).map(function (tr) {
    return {id: tr.dataset.pairId, classes: tr.className, registered: tr.dataset.registered,
            confidence: tr.dataset.confidence, cells: Array.from(tr.cells).map(function (c) { return c.textContent; })};
});"""


def read_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def amr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "amr.cli", *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    """Five overlapping crops of one room and a sixth scan of 8 points: its pair fails."""
    folder = write_sliding_scans(tmp_path_factory.mktemp("report_scans"), seed=7, count=NUM_SCANS)
    np.save(folder / f"scan_{NUM_SCANS:02d}.npy", np.random.default_rng(0).normal(size=(8, 3)))
    return folder


@pytest.fixture(scope="module")
def batch(scan_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_batch")
    run = amr("batch", str(scan_dir), "--out", str(out / "results.jsonl"), "--report", str(out / "report.html"),
              *BATCH)
    assert run.returncode == 1, run.stderr  # the pair onto the 8-point scan failed; the others ran
    assert json.loads(run.stdout)["report"] == str(out / "report.html")
    return out


@pytest.fixture(scope="module")
def driver():
    with headless_chromium() as chromium:
        yield chromium


def open_report(driver, page: Path) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(page.resolve().as_uri())
    WebDriverWait(driver, 20).until(
        lambda d: d.execute_script("return document.body.dataset.ready === '1' || !!document.body.dataset.error"))
    assert driver.execute_script("return document.body.dataset.error || null") is None


def canvas_pixels(driver) -> np.ndarray:
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "map")
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'})", canvas)  # all of it in the window
    return element_pixels(driver, canvas)


def assert_points_drawn(pixels: np.ndarray) -> None:
    """Many colours (a blank canvas has one) over more of the canvas than the trajectory, the
    scan dots and the scale bar cover alone (under 1%: the points are drawn)."""
    colours, counts = np.unique(pixels.reshape(-1, 3), axis=0, return_counts=True)
    background = colours[np.argmax(counts)].astype(int)
    covered = (np.abs(pixels.astype(int) - background).sum(axis=-1) > 30).mean()
    assert distinct_colours(pixels) > 50 and covered > 0.015, (distinct_colours(pixels), covered)


def save_page_screenshot(driver, path: Path) -> Path:
    """The whole page (the window stretched to its height), as a 256-colour PNG: a small file."""
    from PIL import Image

    size = driver.get_window_size()
    height, inner = driver.execute_script("return [document.documentElement.scrollHeight, window.innerHeight]")
    driver.set_window_size(size["width"], height + size["height"] - inner)  # + the window's frame
    try:
        image = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    finally:
        driver.set_window_size(size["width"], size["height"])
    path.parent.mkdir(parents=True, exist_ok=True)
    image.quantize(256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def assert_rows_match(rows: list[dict], records: list[dict]) -> None:
    by_id = {r["id"]: r for r in records}
    assert len(rows) == len(records) and {row["id"] for row in rows} == set(by_id)
    for row in rows:
        record = by_id[row["id"]]
        assert row["cells"][1:3] == [record["source"], record["target"]]
        if "error" in record:
            assert "failed" in row["classes"].split() and row["registered"] == "null"
            assert row["cells"][3] == f"failed: {record['error']['code']}: {record['error']['message']}"
            continue
        assert row["registered"] == json.dumps(record["registered"])
        assert float(row["confidence"]) == record["confidence"]  # the value itself, not a rounding
        assert row["cells"][4] == f"{record['confidence']:.3f}"
        assert row["cells"][5] == f"{record['timings']['total_s']:.3f}"
        marked = "not-registered" in row["classes"].split()
        assert marked == (not record["registered"])
        assert row["cells"][3] == ("not registered" if marked else "registered")


def test_the_report_is_one_offline_page(batch):
    page = (batch / "report.html").read_text()
    # nothing to fetch: every src/href is inline data or a fragment, no stylesheet or script file
    assert all(link.startswith(("data:", "#")) for link in re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', page))
    assert "http://" not in page and "https://" not in page and "url(" not in page and "@import" not in page
    blocks = re.findall(r'<script type="application/json" id="report-data">(.*?)</script>', page, re.S)
    assert len(blocks) == 1 and "</" not in blocks[0]
    data = json.loads(blocks[0])
    assert [s["name"] for s in data["scans"]] == [f"scan_{i:02d}.npy" for i in range(NUM_SCANS + 1)]
    # the chain places the five scans; the failed last pair leaves the sixth out
    assert [s["position"] is not None for s in data["scans"]] == [True] * NUM_SCANS + [False]
    assert np.allclose(data["scans"][0]["position"], 0)  # the world is the first scan's frame
    assert data["cloud"]["shown"] == data["cloud"]["merged"] > 1000 and data["threshold"] is not None
    assert f"all {data['cloud']['shown']:,} points of the merged cloud" in page


def test_the_report_draws_the_batch_and_lists_its_pairs_in_a_browser(batch, driver):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    records = read_lines(batch / "results.jsonl")
    assert len(records) == NUM_SCANS and sum("error" in r for r in records) == 1
    open_report(driver, batch / "report.html")
    drawn = canvas_pixels(driver)
    assert_points_drawn(drawn)
    assert int(driver.find_element(By.ID, "map").get_attribute("data-drawn-points")) > 1000

    body = driver.execute_script("return Object.assign({}, document.body.dataset)")
    assert int(body["pairs"]) == len(records)
    assert int(body["registered"]) == sum(r.get("registered") is True for r in records)
    assert int(body["notRegistered"]) == sum(r.get("registered") is False for r in records)
    assert int(body["failed"]) == 1
    assert_rows_match(driver.execute_script(ROWS_SCRIPT), records)
    assert len(driver.find_elements(By.CSS_SELECTOR, "#confidence-plot .mark")) == len(records)
    assert driver.find_element(By.ID, "threshold-line").get_attribute("data-threshold")

    canvas = driver.find_element(By.ID, "map")
    ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -400).perform()  # wheel: zoom
    zoomed = canvas_pixels(driver)
    assert not np.array_equal(zoomed, drawn)
    ActionChains(driver).click_and_hold(canvas).move_by_offset(120, 60).release().perform()  # drag: pan
    assert not np.array_equal(canvas_pixels(driver), zoomed)
    assert severe_console_errors(driver) == []

    if os.environ.get("AMR_SCREENSHOT_DIR"):
        open_report(driver, batch / "report.html")
        save_page_screenshot(driver, Path(os.environ["AMR_SCREENSHOT_DIR"]) / "batch_report.png")


def test_a_map_batch_report_shows_the_edges_and_their_fates(scan_dir, tmp_path, driver):
    pytest.importorskip("open3d")
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(NUM_SCANS):  # the good scans alone: a map folder of 5 registers every pair
        (folder / f"scan_{i:02d}.npy").symlink_to(scan_dir / f"scan_{i:02d}.npy")
    out = tmp_path / "map"
    run = amr("batch", str(folder), "--map", str(out), "--report", str(tmp_path / "map.html"), *BATCH)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["outputs"]["report"] == str(tmp_path / "map.html")

    records = read_lines(out / "pairs.jsonl")
    fates = {f"{e['source']}->{e['target']}": e["fate"] for e in read_lines(out / "edges.jsonl")}
    open_report(driver, tmp_path / "map.html")
    assert_points_drawn(canvas_pixels(driver))
    rows = driver.execute_script(ROWS_SCRIPT)
    assert len(records) == NUM_SCANS * (NUM_SCANS - 1) // 2
    assert_rows_match(rows, records)
    assert {row["id"]: row["cells"][6] for row in rows} == fates
    poses = json.loads((out / "poses.json").read_text())["poses"]
    assert int(driver.execute_script("return document.body.dataset.placed")) == sum(
        pose is not None for pose in poses.values())
    assert severe_console_errors(driver) == []


def test_the_embedded_data_cannot_end_its_script_and_names_are_shown_as_text(tmp_path, driver):
    hostile = "</script><script>document.body.dataset.error = 'injected'</script><!--"
    records = [{"id": "a.npy->b.npy", "source": "a.npy", "target": "b.npy", "confidence": 0.25, "registered": False,
                "timings": {"total_s": 0.5}},
               {"id": "b.npy->c.npy", "source": "b.npy", "target": "c.npy",
                "error": {"code": "invalid_point_cloud", "message": hostile}}]
    points = np.random.default_rng(1).uniform(-1, 1, (20000, 3)).astype(np.float32)
    cloud = DisplayCloud(points, np.arange(20000) % 2, 20000, 20000, None)
    page = write_report(tmp_path / "r.html", records, ["a.npy", "b.npy", "c.npy"],
                        [np.eye(4), np.eye(4), None], cloud, notes=[hostile])
    assert page.read_text().count("</script>") == 2  # the data block's end and the script's
    open_report(driver, page)
    rows = driver.execute_script(ROWS_SCRIPT)
    assert rows[1]["cells"][3] == f"failed: invalid_point_cloud: {hostile}"
    assert_points_drawn(canvas_pixels(driver))
    assert severe_console_errors(driver) == []


def test_a_large_cloud_is_subsampled_for_display_and_the_page_says_so(batch, scan_dir, tmp_path):
    page = report_batch(tmp_path / "small.html", scan_dir, batch / "results.jsonl", max_points=1000)
    text = page.read_text()
    merged = int(re.search(r'data-points-merged="(\d+)"', text).group(1))
    assert 'data-points-shown="1000"' in text and merged > 1000
    assert f"Subsampled for display: 1,000 of the {merged:,} points of the merged cloud" in text


def test_a_scan_that_cannot_be_read_is_named_and_the_others_drawn(tmp_path):
    points = np.random.default_rng(2).uniform(0, 1, (500, 3))
    np.save(tmp_path / "a.npy", points)
    points[:50] = np.nan
    np.save(tmp_path / "b.npy", points)
    (tmp_path / "c.npy").write_bytes(b"not an array")
    cloud = display_cloud([tmp_path / n for n in ("a.npy", "b.npy", "c.npy")], [np.eye(4)] * 3, 0.05)
    assert 0 < len(cloud.points) == cloud.merged <= 500 and cloud.read == 500
    assert list(cloud.unreadable) == ["b.npy", "c.npy"] and "NaN" in cloud.unreadable["b.npy"]


def test_a_report_that_is_not_an_html_file_is_refused_before_the_batch_runs(scan_dir, tmp_path, capsys):
    results = tmp_path / "results.jsonl"
    assert main(["batch", str(scan_dir), "--out", str(results), "--report", str(results), *BATCH]) == 2
    assert "name it .html" in capsys.readouterr().err and not results.exists()
