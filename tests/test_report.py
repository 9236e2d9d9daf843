"""pd-eval report: the same inputs give the same bytes, a missing log degrades with a note, bad inputs are refused,
and the site renders in a real headless Chromium (Debian's chromium through Playwright) with the numbers of
results.json and the infraction frames on a route page."""

import json
import os
import shutil
from pathlib import Path

import pytest

from promptdrive.evaluator.pd_eval import main
from promptdrive.evaluator.run import _write_results

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Chromium's own network chatter is refused by a closed network; these flags keep it quiet (and offline).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def report(crossing_evals, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "site"
    assert main(["report", *map(str, crossing_evals), "--out", str(out), "--quiet"]) == 0
    return out


def test_the_same_evaluations_give_the_same_report(crossing_evals, report, tmp_path):
    again = tmp_path / "again"
    assert main(["report", *map(str, crossing_evals), "--out", str(again), "--quiet"]) == 0
    assert files(again) == files(report)
    # Rewriting a report in place works (the old one goes once the new one is whole); a user's folder is refused.
    assert main(["report", *map(str, crossing_evals), "--out", str(again), "--quiet"]) == 0
    assert files(again) == files(report)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["report", str(crossing_evals[0]), "--out", str(mine), "--quiet"]) == 2
    assert (mine / "notes.txt").read_text() == "keep"
    assert main(["report", str(crossing_evals[0]), "--out", str(crossing_evals[0] / "r"), "--quiet"]) == 2


def test_a_missing_log_is_noted_and_other_benchmarks_are_refused(crossing_evals, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(crossing_evals[1], copy)
    data = json.loads((copy / "results.json").read_text())
    gone = data["_checkpoint"]["records"][0]
    (copy / gone["log"]).unlink()
    out = tmp_path / "site"
    assert main(["report", str(copy), "--out", str(out), "--quiet"]) == 0
    page = (out / "routes" / "copy" / f"{gone['route_id']}.html").read_text()
    assert "log missing: logs/" in page
    assert "log missing" in (out / "index.html").read_text()
    other = tmp_path / "other"
    shutil.copytree(crossing_evals[0], other)
    data = json.loads((other / "results.json").read_text())
    data["promptdrive"]["benchmark_checksum"] = "0" * 16
    _write_results(other, data)
    capsys.readouterr()
    assert main(["report", str(copy), str(other), "--out", str(tmp_path / "mixed"), "--quiet"]) == 2
    assert "different benchmarks" in capsys.readouterr().err
    assert not (tmp_path / "mixed").exists()


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        if os.environ.get("PROMPTDRIVE_REQUIRE_BROWSER"):
            pytest.fail("PROMPTDRIVE_REQUIRE_BROWSER is set and no chromium is installed (apt-get install chromium)")
        pytest.skip("no chromium here (Debian: apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, path: Path):
    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("requestfailed", lambda r: problems.append(f"failed to load {r.url}"))
    page.goto(path.as_uri())
    page.wait_for_load_state("load")
    return page, problems


def test_the_report_renders_in_a_browser_with_the_results_numbers(browser, report, crossing_evals, tmp_path):
    page, problems = open_page(browser, report / "index.html")
    rows = page.locator("#table-main tr").all()[1:]
    assert len(rows) == 2
    for row, folder in zip(rows, crossing_evals):
        g = json.loads((folder / "results.json").read_text())["_checkpoint"]["global_record"]
        cells = [c.inner_text() for c in row.locator("td").all()]
        m, s = g["scores_mean"], g["scores_std_dev_over_seeds"]
        assert cells[0] == folder.name
        assert f"{m['score_composed']:.2f} ± {s['score_composed']:.2f}" in cells
        assert f"{m['score_route']:.2f} ± {s['score_route']:.2f}" in cells
    # Every route of both evaluations is linked, and the links lead to pages that exist.
    links = page.locator("a[href^='routes/']").all()
    assert len(links) == 8
    assert all((report / a.get_attribute("href")).is_file() for a in links)
    page.screenshot(path=str(tmp_path / "index.png"), full_page=True)
    assert (tmp_path / "index.png").stat().st_size > 20_000
    assert problems == []
    page.close()


def test_a_route_page_shows_its_map_and_the_frames_of_its_infractions(browser, report, crossing_evals, tmp_path):
    data = json.loads((crossing_evals[1] / "results.json").read_text())
    record = next(r for r in data["_checkpoint"]["records"] if sum(r["infraction_counts"].values()) >= 2)
    page, problems = open_page(browser, report / "routes" / crossing_evals[1].name / f"{record['route_id']}.html")
    assert page.locator("svg.map polyline.driven").count() == 1
    assert page.locator("svg.map g.infraction").count() == sum(record["infraction_counts"].values())
    blocks = page.locator("div.infraction")
    assert blocks.count() == sum(record["infraction_counts"].values())
    first = blocks.first.inner_text()
    assert "3 s before" in first and "at it" in first
    # Each infraction: the camera and the LiDAR view, at it and 3 s before, decoded and shown.
    images = page.locator("div.infraction img").all()
    assert len(images) == 4 * blocks.count()
    assert all(img.evaluate("i => i.complete && i.naturalWidth > 0") for img in images)
    widths = {img.evaluate("i => i.naturalWidth") for img in images}
    assert widths == {704, 256}  # the three-view camera image, the 256 × 256 bird's-eye view
    page.screenshot(path=str(tmp_path / "route.png"), full_page=True)
    assert problems == []
    page.close()
    compare, problems = open_page(browser, report / "compare.html")
    assert compare.locator("#compare-matrix a.fail").count() >= 1 and compare.locator("#compare-matrix a.pass").count()
    assert problems == []
    compare.close()
