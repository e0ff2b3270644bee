"""report/index.html: the report's Markdown rendered by a real Markdown library (bold, code
spans, lists, tables, code blocks as HTML elements, no Markdown syntax left in the text), its
figures embedded."""

from __future__ import annotations

import base64
import html.parser
import re
from pathlib import Path

from marl_ems.analysis.report import _html

# a 1x1 PNG
PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
)


class Page(html.parser.HTMLParser):
    """Tags counted, and the text outside <code> and <pre> (where Markdown syntax must not
    be left over), and every <img>'s attributes."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: dict[str, int] = {}
        self.stack: list[str] = []
        self.prose: list[str] = []
        self.images: list[dict[str, str | None]] = []

    def handle_starttag(self, tag, attrs):
        self.tags[tag] = self.tags.get(tag, 0) + 1
        if tag == "img":
            self.images.append(dict(attrs))
        elif tag not in ("meta", "br", "hr"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in self.stack:
            while self.stack.pop() != tag:
                pass

    def handle_data(self, data):
        if not {"code", "pre", "style"} & set(self.stack):
            self.prose.append(data)


def parse(text: str) -> Page:
    page = Page()
    page.feed(text)
    return page


def leftovers(page: Page) -> dict[str, int]:
    prose = "".join(page.prose)
    return {"**": prose.count("**"), "`": prose.count("`"),
            "list items": len(re.findall(r"(?m)^\s*[-*] ", prose)),
            "table rows": len(re.findall(r"(?m)^\s*\|", prose))}  # fmt: skip


MD = """# Title

A paragraph with **bold text**, a `code span` and *emphasis*; x_a and T_ev_c keep their
underscores.

- first item with `code`
- second item, **bold**

1. one
2. two

| controller | T_ev (s) |
|---|---|
| `rl:p` | **12.5** |
| idle | 18.0 |

```
{"versions": 1}
```

![heatmap: % better (n.s.: within the interval)](figures/paper_1x1_heatmap_DRL (p)_vs_idle_T_ev.png)

Last line.
"""


def test_markdown_renders_as_html_elements(tmp_path: Path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "paper_1x1_heatmap_DRL (p)_vs_idle_T_ev.png").write_bytes(PNG)
    page = parse(_html(MD, tmp_path))
    t = page.tags
    assert t["h1"] == 1 and t["strong"] == 3 and t["em"] == 1 and t["code"] >= 4
    assert t["ul"] == 1 and t["ol"] == 1 and t["li"] == 4
    assert t["table"] == 1 and t["th"] == 2 and t["td"] == 4 and t["pre"] == 1
    assert leftovers(page) == {"**": 0, "`": 0, "list items": 0, "table rows": 0}
    assert "x_a and T_ev_c keep their" in "".join(page.prose)
    (img,) = page.images
    assert img["src"] == "data:image/png;base64," + base64.b64encode(PNG).decode()
    assert img["alt"] == "heatmap: % better (n.s.: within the interval)"


def test_the_reports_page_has_no_markdown_left(tmp_path: Path):
    """write_report on hand-made results (no SUMO): every table, list, bold and code span of
    index.md is an element of index.html, every figure embedded."""
    from test_analysis import row

    from marl_ems.analysis.report import write_report
    from marl_ems.config import load_scenario
    from marl_ems.results import rows_to_csv

    rs = []
    grid = [(1.0, 16.0), (-191.0, 8.5)]
    for c, t in (("rl:p", 15.0), ("shockwave", 20.0), ("idle", 18.0), ("oracle", 12.0)):
        for s, (x_a, d) in enumerate(grid):
            for seed in range(2):
                rs.append(row(c, s, x_a, d, seed, t + seed, human_delay=5.0))
    res = tmp_path / "results" / "paper_1x1"
    res.mkdir(parents=True)
    (res / "episodes.csv").write_text(rows_to_csv(rs, list(rs[0])))
    sweeps = {"paper_1x1": {"csv": res / "episodes.csv", "grid": grid,
                            "cfg": load_scenario("paper_1x1"),
                            "controllers": ["rl:p", "shockwave", "idle", "oracle"]}}  # fmt: skip
    md_path = write_report(sweeps, tmp_path / "report", "test", 1.0, search_root=tmp_path / "none")
    md = md_path.read_text()
    page = parse((md_path.parent / "index.html").read_text())
    assert leftovers(page) == {"**": 0, "`": 0, "list items": 0, "table rows": 0}
    assert page.tags["table"] == len(re.findall(r"(?m)^\|[-|]+\|$", md))
    assert page.tags.get("strong", 0) == md.count("**") // 2
    assert page.tags["li"] == len(re.findall(r"(?m)^- ", md))
    assert len(page.images) == md.count("\n![")
    assert all(str(i["src"]).startswith("data:image/png;base64,") for i in page.images)
