"""The built docs site in a real browser: headless chromium (Debian's) opens the landing page and
the MDP page from disk, takes a screenshot of each and dumps the MDP page's rendered DOM, whose
text must hold the observation table. Skipped where chromium is not on PATH."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from test_docs_reference import OBS_ROWS, build_site, observation_table

CHROMIUM = shutil.which("chromium")

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not on PATH"),
]

WIDTH, HEIGHT = 1280, 1600


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("docs") / "site"
    res = build_site(out)
    assert res.returncode == 0, res.stderr[-4000:]
    return out


def chromium(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    # No sandbox (CI runs as root), no GPU, nothing fetched from the network; a profile of its
    # own under tmp, not the user's.
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           "--disable-background-networking", "--disable-extensions",
           f"--user-data-dir={tmp / 'profile'}", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def check_screenshot(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    assert len(data) > 20_000, f"{path.name}: {len(data)} bytes, a near-empty page"
    try:
        from PIL import Image
    except ImportError:  # the byte size above stands for it
        return
    with Image.open(path) as img:
        assert img.size == (WIDTH, HEIGHT)
        colours = img.convert("RGB").getcolors(maxcolors=1 << 20)
        # text, the header bar, the navigation: many colours, not one blank colour
        assert colours is None or len(colours) > 50, f"{path.name}: {len(colours)} colours"


@pytest.mark.parametrize("page", ["index.html", "concepts/mdp.html"], ids=["landing", "mdp"])
def test_a_page_renders_in_chromium(site, tmp_path, page):
    shot = tmp_path / (page.replace("/", "_") + ".png")
    res = chromium(tmp_path, f"--screenshot={shot}", f"--window-size={WIDTH},{HEIGHT}",
                   (site / page).as_uri())  # fmt: skip
    assert shot.exists(), res.stderr[-2000:]
    check_screenshot(shot)


def test_the_mdp_page_shows_the_observation_table(site, tmp_path):
    res = chromium(tmp_path, "--dump-dom", (site / "concepts" / "mdp.html").as_uri())
    dom = res.stdout
    assert "<table" in dom, res.stderr[-2000:]
    # the rendered text, tags stripped: the table's rows in order, each with its index
    text = " ".join(re.sub(r"<[^>]+>", " ", dom).split())
    for i, name in enumerate(OBS_ROWS):
        assert re.search(rf"\b{i} {name} ", text), name
    assert observation_table(re.sub(r"<table[^>]*>", "<table>", dom)) is not None
