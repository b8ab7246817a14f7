"""`keyplaces report`: a self-contained HTML page whose every figure is an embedded PNG that decodes,
the paper's Tables I and II beside ours, and a page that renders in headless Chromium."""

import base64
import shutil
import subprocess
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest
from test_report_eval import write_results_folder

from keyplaces.app.figures import write_png
from keyplaces.app.report import build_report, topic_update_times


class Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.tables, self._row, self._cell = [], [], None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs)
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = ""

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag == "td" and self._row is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            if self._row:
                self.tables[-1].append(self._row)
            self._row = None


def parse(path):
    page = Page()
    page.feed(path.read_text())
    return page


def decoded_images(page):
    out = []
    for attrs in page.images:
        prefix = "data:image/png;base64,"
        assert attrs["src"].startswith(prefix), attrs["src"][:40]  # embedded: nothing to fetch
        image = cv2.imdecode(np.frombuffer(base64.b64decode(attrs["src"][len(prefix):]), np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[0] > 50 and image.shape[1] > 50, attrs.get("alt")
        out.append((attrs["alt"], image))
    return out


def made_up_run(tmp_path):
    run = write_results_folder(tmp_path / "run")
    rng = np.random.default_rng(0)
    write_png(run / "topics.png", rng.integers(0, 255, (120, 200, 3), dtype=np.uint8))
    write_png(run / "keyplaces.png", rng.integers(0, 255, (90, 300), dtype=np.uint8))
    return run


def test_report_embeds_every_figure_and_the_papers_tables_beside_ours(tmp_path):
    run = made_up_run(tmp_path)
    path = build_report(run)
    assert path == run / "report.html"
    page = parse(path)
    images = dict(decoded_images(page))
    assert set(images) == {"trajectory", "precision-recall", "topics.png", "keyplaces.png", "time per stage"}
    assert images["topics.png"].shape[:2] == (120, 200) and images["keyplaces.png"].shape[:2] == (90, 300)
    summary, table_one, table_two = ({row[0]: row[1:] for row in table} for table in page.tables)
    assert table_one == {"Level 7 (paper)": ["7030", "51", "131", "0.73", "0.39"],
                         "New College (paper)": ["3300", "35", "56", "1.06", "0.62"],
                         "two-laps (ours)": ["200", "6", "4", "3.00", "1.50"]}
    assert table_two["Level 7 (paper)"] == ["6.74", "11.65"] and table_two["New College (paper)"] == ["8.58", "11.22"]
    # the made-up summary has stage times but no topics stage: no figures rather than made-up ones
    assert table_two["two-laps (ours, window None, fold-in None)"] == ["-", "-"]
    assert summary["loop precision / recall (cameras within the revisit thresholds)"] == ["0.6667 / 0.6667"]
    assert summary["frames"] == ["200"] and float(summary["ATE rmse trajectory (m)"][0]) < 1e-6
    assert "http" not in path.read_text().replace("http-equiv", "")


def test_report_of_a_run_without_loops_or_figures_says_so_instead_of_a_broken_image(tmp_path):
    run = write_results_folder(tmp_path / "run")
    (run / "loops.json").write_text('{"candidates": []}\n')
    page = parse(build_report(run, tmp_path / "out.html"))
    assert {alt for alt, _ in decoded_images(page)} == {"trajectory", "time per stage"}
    text = (tmp_path / "out.html").read_text()
    assert "no loop candidates in loops.json" in text and "no topics.png" in text and "no keyplaces.png" in text


def test_table_two_times_from_topic_updates_or_estimated_from_stage_times():
    config = {"topics": {"window": 500, "fold_in": 50}}
    exact = topic_update_times({"topic_updates": [{"kind": "initial", "seconds": 2.0, "places_seconds": 0.5},
                                                  {"kind": "fold_in", "seconds": 1.0}, {"kind": "fold_in", "seconds": 3.0}]},
                               config)
    assert exact["initial_s"] == 2.5 and exact["window_update_s"] == 2.0 and exact["window"] == 500
    stages = {"topics": {"calls": 100, "total_s": 5.0, "max_ms": 3000.0}, "places": {"calls": 5, "total_s": 0.5}}
    estimate = topic_update_times({"time_per_stage": stages, "topic_windows": 5}, config)
    assert estimate["initial_s"] == pytest.approx(3.1) and estimate["window_update_s"] == pytest.approx(0.6)
    assert "estimated" in estimate["source"]


def chromium_screenshot(html_path, png_path, profile):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("headless Chromium not installed (Debian: apt-get install -y chromium)")
    proc = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--disable-component-update", "--disable-sync", "--no-first-run",
                           f"--user-data-dir={profile}", f"--screenshot={png_path}", "--window-size=1200,3000",
                           f"file://{html_path.resolve()}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    shot = cv2.imread(str(png_path))
    assert shot is not None and shot.shape[:2] == (3000, 1200)
    return shot


def test_report_renders_in_headless_chromium(tmp_path):
    run = made_up_run(tmp_path)
    shot = chromium_screenshot(build_report(run), tmp_path / "shot.png", tmp_path / "profile")
    drawn = np.flatnonzero((shot < 250).any(axis=(1, 2)))  # rows with anything but white
    assert len(drawn) > 1000 and drawn.max() > 1500  # the figures fill the page, not just a heading


@pytest.mark.slow
def test_report_of_a_tiny_synthetic_run_renders_in_chromium(tmp_path):
    from keyplaces.mapping.config import config_from_dict
    from keyplaces.app.pipeline import Pipeline

    config = config_from_dict({"dataset": {"format": "synthetic"}, "frontend": {"features": {"n_features": 300}},
                               "synthetic": {"width": 160, "height": 120, "frames": 40},
                               "topics": {"window": 30, "fold_in": 10}})
    Pipeline("synthetic", tmp_path / "run", config, progress=False).run()
    path = build_report(tmp_path / "run")
    images = dict(decoded_images(parse(path)))
    assert {"trajectory", "time per stage"} <= set(images)
    for figure in ("topics.png", "keyplaces.png"):
        assert (figure in images) == (tmp_path / "run" / figure).exists()
    chromium_screenshot(path, tmp_path / "shot.png", tmp_path / "profile")


def test_report_command_writes_the_page_and_reports_a_folder_that_is_not_a_run(tmp_path):
    import sys

    run = made_up_run(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "keyplaces", "report", str(run), "--out", str(tmp_path / "r.html")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert len(decoded_images(parse(tmp_path / "r.html"))) == 5
    proc = subprocess.run([sys.executable, "-m", "keyplaces", "report", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and "no summary.json" in proc.stderr and "Traceback" not in proc.stderr


def test_the_top_view_drops_the_axis_the_path_hardly_moves_along():
    from keyplaces.app.report import plan_axes

    walk = np.random.default_rng(1).normal(size=(50, 3)).cumsum(axis=0)
    kitti_like, z_up = walk * [1.0, 0.01, 1.0], walk * [1.0, 1.0, 0.01]
    assert plan_axes(kitti_like) == (0, 2) and plan_axes(z_up) == (0, 1)
