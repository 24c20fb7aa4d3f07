"""Screenshots of the built site in headless Chromium, to look at before a release.

    python docs/screenshots.py [SITE] [OUT_DIR]

``SITE`` is the built HTML (default ``docs/_build/html``), ``OUT_DIR`` where the PNGs go
(default ``docs/_build/screenshots``). It shoots the front page, getting started, a
concepts page with equations and figures, a tutorial, an example with its output, and
an API page, at 1280 px wide, from ``file://`` URLs with the network off: what renders is
what a reader offline sees. Needs ``chromium`` (Debian) or ``chromium-browser`` /
``google-chrome`` on the path.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

PAGES = {
    "front": "index.html",
    "getting_started": "getting_started.html",
    "concepts_growth_distance": "concepts/growth_distance.html",
    "tutorial_own_meshes": "tutorials/own_meshes.html",
    "example_growth_distance": "auto_examples/demo_growth_distance.html",
    "api_gauss_newton": "generated/torchgpe.estimation.GaussNewtonEstimator.html",
}


def browser() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("no chromium on the path (Debian: apt-get install chromium)")


def shoot(site: Path, out: Path, width: int = 1280, height: int = 2400) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    exe, shots = browser(), []
    for name, page in PAGES.items():
        target = site / page
        if not target.is_file():
            raise SystemExit(f"{target} is not in the built site")
        png = out / f"{name}.png"
        subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu",
                        "--hide-scrollbars", "--proxy-server=127.0.0.1:9",  # no network
                        "--virtual-time-budget=8000",  # MathJax typesets before the shot
                        f"--window-size={width},{height}", f"--screenshot={png}",
                        target.resolve().as_uri()],
                       check=True, capture_output=True, timeout=120)
        shots.append(png)
    return shots


if __name__ == "__main__":
    site = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/_build/html")
    out = Path(sys.argv[2] if len(sys.argv) > 2 else os.path.join("docs", "_build",
                                                                  "screenshots"))
    for png in shoot(site, out):
        print(png)
