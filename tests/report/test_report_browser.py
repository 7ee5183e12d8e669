"""The report of a real bench run, rendered in headless Chromium, off the network.

Skipped where Chromium is not installed, unless the ``CI`` environment variable is set (then
a missing browser fails: ``.ci/run`` installs the Debian package ``chromium``).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from report_page import parse
from test_report_real_run import bench_dir

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-default-apps",
    "--no-default-browser-check",
    "--host-resolver-rules=MAP * ~NOTFOUND",  # nothing resolves: no network at all
)
#: The page's sections, results first.
SECTIONS = ["headline", "matrices", "scores", "safety", "gallery", "sanity", "training", "run"]

pytestmark = pytest.mark.slow  # a real bench run and a browser


def chromium() -> str:
    found = shutil.which("chromium") or (
        "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
    )
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (CI is set; .ci/run installs it)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return found


def run_chromium(browser: str, profile: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.fixture(scope="module")
def moved_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report alone in a folder of its own: nothing of the bench output beside it."""
    browser = chromium()
    assert browser
    source = bench_dir(tmp_path_factory) / "report.html"
    folder = tmp_path_factory.mktemp("moved-report")
    target = folder / "robustness.html"
    shutil.copy(source, target)
    assert [p.name for p in folder.iterdir()] == ["robustness.html"]
    return target


def test_dom_has_every_table_and_image_loaded(moved_report: Path, tmp_path: Path) -> None:
    browser = chromium()
    result = run_chromium(
        browser,
        tmp_path / "profile",
        "--virtual-time-budget=5000",
        "--dump-dom",
        moved_report.as_uri(),
    )
    assert result.returncode == 0, result.stderr[-2000:]
    dom = result.stdout
    source = parse(moved_report.read_text(encoding="utf-8"))
    rendered = parse(dom)
    images = len(source.imgs())
    assert images > 0
    # The inline script ran after load and counted the decoded images.
    match = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert match, "the load script did not run"
    loaded, total = int(match.group(1)), int(match.group(2))
    assert total == images
    assert loaded == total, f"{total - loaded} broken image(s)"
    assert len(rendered.tables) == len(source.tables) > 0
    svgs = len([t for t, _ in source.tags if t == "svg"])
    assert svgs >= 3  # curves, heatmap, training curves: matplotlib SVG inline
    assert len([t for t, _ in rendered.tags if t == "svg"]) == svgs
    assert [a.get("id") for t, a in rendered.tags if t == "section"] == SECTIONS


def test_screenshot_is_not_blank(moved_report: Path, tmp_path: Path) -> None:
    browser = chromium()
    shot = tmp_path / "report.png"
    result = run_chromium(
        browser,
        tmp_path / "profile",
        "--virtual-time-budget=5000",
        "--hide-scrollbars",
        f"--screenshot={shot}",
        "--window-size=1280,4000",
        moved_report.as_uri(),
    )
    assert result.returncode == 0, result.stderr[-2000:]
    image = Image.open(shot)
    image.load()
    assert image.format == "PNG" and image.size == (1280, 4000)
    pixels = np.asarray(image.convert("RGB"), dtype=np.float64)
    assert pixels.std() > 20  # text, tables, colour scale and charts, not a blank page
    # The colour-scaled cells and plots put plenty of non-grey colour on the page.
    saturation = pixels.max(axis=-1) - pixels.min(axis=-1)
    assert (saturation > 60).mean() > 0.01


def test_prints_to_pdf_with_page_breaks(moved_report: Path, tmp_path: Path) -> None:
    browser = chromium()
    pdf = tmp_path / "report.pdf"
    result = run_chromium(
        browser,
        tmp_path / "profile",
        "--virtual-time-budget=5000",
        "--no-pdf-header-footer",
        f"--print-to-pdf={pdf}",
        moved_report.as_uri(),
    )
    assert result.returncode == 0, result.stderr[-2000:]
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF")
    pages = len(re.findall(rb"/Type\s*/Page[^s]", data))
    # Every section starts on a new page (the print stylesheet's page breaks).
    assert pages >= 7
