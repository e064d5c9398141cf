"""The README's screenshots of the report: each page kind of a built report, as headless Chromium
(tests/browser.py) shows it at a laptop's window size.

    .venv/bin/python scripts/report_screenshots.py OUT/report/index.html EVAL_OUT/report/index.html
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.browser import Chromium  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("set_index", help="the shard set's report, OUT/report/index.html")
    parser.add_argument("model_index", help="the model's page, EVAL_OUT/report/index.html")
    parser.add_argument("--out", default=str(ROOT / "docs"), help="folder for the PNGs")
    args = parser.parse_args()
    report = Path(args.set_index).resolve().parent
    pages = {
        "report_set": report / "index.html",
        "report_labels": report / "labels.html",
        "report_frame": sorted((report / "frames").glob("*.html"))[0],
        "report_model": Path(args.model_index).resolve(),
    }
    with tempfile.TemporaryDirectory() as profile, Chromium(Path(profile)) as browser:
        for name, page in pages.items():
            view = browser.open(page.as_uri())
            if view.errors:
                raise SystemExit(f"{page}: {view.errors}")
            print(browser.screenshot(Path(args.out) / f"{name}.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
