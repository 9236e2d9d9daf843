"""Screenshots of a pd-eval report for the docs, taken in headless Chromium (Debian's chromium via Playwright):
its index, one route page (and its first collision) and the route-by-route comparison.

    python docs/screenshot_report.py REPORT --route EVAL/ROUTE_ID     # writes docs/img/report-*.png
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from playwright.sync_api import sync_playwright

OUT = Path(__file__).resolve().parent / "img"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("report", type=Path)
    p.add_argument("--route", required=True, help="EVAL/ROUTE_ID: the route page to show")
    p.add_argument("--height", type=int, default=2400, help="pixels of each page kept, from its top")
    args = p.parse_args()
    pages = {"report-index.png": args.report / "index.html",
             "report-route.png": args.report / "routes" / f"{args.route}.html",
             "report-compare.png": args.report / "compare.html"}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=FLAGS)
        for name, path in pages.items():
            page = browser.new_page(viewport={"width": 1300, "height": args.height})
            page.goto(path.resolve().as_uri())
            page.wait_for_load_state("load")
            page.screenshot(path=str(OUT / name))
            print(f"wrote {OUT / name}")
            if name == "report-route.png":  # and its first collision, with the camera and LiDAR views
                shot = OUT / "report-route-infraction.png"
                page.locator("div.infraction", has_text="collision").first.screenshot(path=str(shot))
                print(f"wrote {shot}")
        browser.close()


if __name__ == "__main__":
    main()
