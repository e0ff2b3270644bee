"""The tutorials in docs/tutorials/ run as written: each page is one test.

Convention (what a page's author writes, what this test executes):

- Fenced blocks marked ```bash and ```python are executed, in page order, in one fresh
  temporary working directory per page: bash blocks with ``bash -euo pipefail``, python blocks
  with this interpreter (the project's venv) reading the block from stdin (so the working
  folder is on sys.path), each block a separate process (libsumo runs one
  simulation per process). Blocks of one page share the working directory, so a later block
  reads what an earlier one wrote.
- Blocks meant only to be read are ```text or ```console (commands for a cluster, output
  shown for reference). A file the reader should see is written by a bash block with a
  heredoc (``cat > my.yaml <<'EOF'``), so the file shown is the file that runs. Any other
  fence language fails the test (a ```sh block would otherwise silently stop running).
- A block that runs Ray, RLlib or Tune (``--backend ray``/``rllib``, ``marl-ems tune``, ``ray
  start``, ``import ray``; comments aside) needs the ``[ray]`` extra: where ``ray`` cannot be
  imported, the page skips there with the reason (the blocks before it have run and passed).
- The environment: this venv's bin first on PATH (``marl-ems``, ``ray``), ``MARL_EMS_REPO``
  set to the checkout (pages refer to shipped files as ``$MARL_EMS_REPO/train/...``),
  ``MPLBACKEND=Agg``. The package is the checkout (editable install).

Sizes are the pages' own business: a few thousand training steps, one or two settings and
seeds, so that every page runs in well under two minutes on two cores.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TUTORIALS = REPO / "docs" / "tutorials"
# The pages of the docs plan (issue 16); a page added later is run too (PAGES globs).
PLANNED = ("reproduce", "train", "controller", "scenario", "penetration", "tune",
           "ray-cluster", "signals")  # fmt: skip
EXECUTED = ("bash", "python")
READ_ONLY = ("text", "console")
BLOCK_TIMEOUT_S = 600

_FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,})(?P<info>[^`]*)$")


@dataclass(frozen=True)
class Block:
    lang: str  # the fence's language ("" when none)
    code: str
    line: int  # 1-based line of the opening fence


def fenced_blocks(markdown: str) -> list[Block]:
    """Every fenced code block of a page, in order (a fence closes with at least as many
    backticks as it opened with and no info string)."""
    blocks: list[Block] = []
    lines = markdown.splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang = m["fence"], m["info"].strip().split(" ")[0]
        start, body = i + 1, []
        i += 1
        while i < len(lines):
            close = _FENCE.match(lines[i])
            if close and len(close["fence"]) >= len(fence) and not close["info"].strip():
                break
            body.append(
                lines[i][len(m["indent"]) :] if lines[i].startswith(m["indent"]) else lines[i]
            )
            i += 1
        else:
            raise ValueError(f"line {start}: the fence {fence}{lang} is never closed")
        blocks.append(Block(lang, "\n".join(body) + "\n", start))
        i += 1
    return blocks


def executed_blocks(markdown: str) -> list[Block]:
    return [b for b in fenced_blocks(markdown) if b.lang in EXECUTED]


PAGES = sorted(p.stem for p in TUTORIALS.glob("*.md"))

# A block needs the [ray] extra when it runs Ray, RLlib or Tune.
_NEEDS_RAY = re.compile(
    r"--backend[ =](ray|rllib)\b|\bmarl-ems\s+tune\b|^\s*ray\s+(start|stop|status)\b"
    r"|^\s*(import|from)\s+ray\b"
    r"|\bmarl_ems\.(trainers\.tune|trainers\.rllib|evaluate_ray|bench\.ray)\b",
    re.M,
)
_COMMENT = re.compile(r"(^|\s)#.*$", re.M)


def needs_ray(block: Block) -> bool:
    """Whether the block runs Ray, RLlib or Tune (words in comments do not count)."""
    return bool(_NEEDS_RAY.search(_COMMENT.sub("", block.code)))


@functools.cache
def ray_missing() -> str | None:
    """Why the [ray] extra cannot be used in this install (None: it can)."""
    try:
        import ray  # noqa: F401
    except ImportError as e:
        return f"{type(e).__name__}: {e}"
    return None


# --- the parser (pure) ------------------------------------------------------------------


def test_fenced_blocks_are_read_in_order_with_their_language_and_line():
    page = (
        "# Title\n"          # 1
        "\n"                 # 2
        "```bash\n"          # 3
        "echo one\n"
        "cat > a.yaml <<'EOF'\n"
        "x: 1\n"
        "EOF\n"
        "```\n"              # 8
        "text\n"
        "````python\n"       # 10: a longer fence may hold ``` inside
        "print('```')\n"
        "````\n"
        "```console\n"       # 13
        "$ ray start --head\n"
        "```\n"
        "  ```text\n"        # 16: indented up to three spaces
        "  shown\n"
        "  ```\n"
    )  # fmt: skip
    blocks = fenced_blocks(page)
    assert [(b.lang, b.line) for b in blocks] == [
        ("bash", 3), ("python", 10), ("console", 13), ("text", 16),
    ]  # fmt: skip
    assert blocks[0].code == "echo one\ncat > a.yaml <<'EOF'\nx: 1\nEOF\n"
    assert blocks[1].code == "print('```')\n"
    assert blocks[3].code == "shown\n"
    assert [b.lang for b in executed_blocks(page)] == ["bash", "python"]


def test_an_unclosed_fence_is_an_error():
    with pytest.raises(ValueError, match="line 2"):
        fenced_blocks("intro\n```bash\necho never closed\n")


def _first_ray_block(page: str) -> Block | None:
    blocks = executed_blocks((TUTORIALS / f"{page}.md").read_text())
    return next((b for b in blocks if needs_ray(b)), None)


def test_the_blocks_that_need_ray_are_found():
    # evaluate --backend ray and a two-node cluster; RLlib training; a Tune search
    for page in ("ray-cluster", "signals", "tune"):
        assert _first_ray_block(page) is not None, page
    for page in ("reproduce", "train", "scenario"):  # "marl-ems tune" in a YAML comment
        assert _first_ray_block(page) is None, page
    block = Block("bash", "marl-ems train --config c.yaml  # or marl-ems tune\n", 1)
    assert not needs_ray(block)  # a comment's words do not count
    assert needs_ray(Block("bash", "marl-ems evaluate --backend ray --workers 2\n", 1))
    assert needs_ray(Block("python", "import ray\nray.init()\n", 1))


# --- the pages ----------------------------------------------------------------------------


def test_every_planned_page_exists_and_every_page_runs_something():
    assert set(PLANNED) <= set(PAGES), f"missing tutorials: {set(PLANNED) - set(PAGES)}"
    for name in PAGES:
        blocks = fenced_blocks((TUTORIALS / f"{name}.md").read_text())
        langs = {b.lang for b in blocks}
        assert langs <= set(EXECUTED + READ_ONLY), (
            f"{name}.md: fence languages {sorted(langs - set(EXECUTED + READ_ONLY))} are "
            f"neither executed ({', '.join(EXECUTED)}) nor read-only ({', '.join(READ_ONLY)})"
        )
        assert any(b.lang in EXECUTED for b in blocks), f"{name}.md executes no block"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MARL_EMS_REPO"] = str(REPO)
    env["MPLBACKEND"] = "Agg"
    env.pop("MARL_EMS_SCENARIOS", None)  # pages use the shipped scenarios by name
    return env


def run_block(block: Block, n: int, work: Path, scripts: Path, env: dict[str, str]):
    """Run one executed block in ``work``: bash as a script, python from stdin (``python -``,
    so the working folder is on sys.path, as for a reader who pastes the block)."""
    script = scripts / f"{n:02d}.{'sh' if block.lang == 'bash' else 'py'}"
    script.write_text(block.code)
    with open(script) as stdin:
        if block.lang == "bash":
            cmd, stdin_ = ["bash", "-euo", "pipefail", str(script)], subprocess.DEVNULL
        else:
            cmd, stdin_ = [sys.executable, "-"], stdin
        return subprocess.run(cmd, cwd=work, env=env, stdin=stdin_, capture_output=True,
                              text=True, timeout=BLOCK_TIMEOUT_S)  # fmt: skip


@pytest.mark.parametrize("page", PAGES)
def test_tutorial_runs(page: str, tmp_path: Path):
    work, scripts = tmp_path / "work", tmp_path / "blocks"
    work.mkdir()
    scripts.mkdir()
    env = _env()
    for n, block in enumerate(executed_blocks((TUTORIALS / f"{page}.md").read_text())):
        if needs_ray(block) and (why := ray_missing()):
            pytest.skip(f"docs/tutorials/{page}.md, the {block.lang} block at line {block.line} "
                        f"needs the [ray] extra ({why}); it and the page's later blocks did not "
                        "run")  # fmt: skip
        t = time.perf_counter()
        proc = run_block(block, n, work, scripts, env)
        print(f"{page}.md block {n} (line {block.line}, {block.lang}): "
              f"{time.perf_counter() - t:.1f} s")  # fmt: skip
        assert proc.returncode == 0, (
            f"docs/tutorials/{page}.md, the {block.lang} block at line {block.line} exited "
            f"{proc.returncode}:\n{block.code}\n--- stdout (tail) ---\n{proc.stdout[-4000:]}"
            f"\n--- stderr (tail) ---\n{proc.stderr[-4000:]}"
        )


def test_pages_that_need_ray_skip_with_the_reason_where_ray_is_missing(tmp_path: Path):
    """An install without the [ray] extra (here `import ray` fails, as it does there): the pages
    that need it skip at their first such block, naming it and why, instead of failing."""
    hide = tmp_path / "no_ray"
    hide.mkdir()
    (hide / "ray.py").write_text("raise ImportError(\"No module named 'ray' (hidden)\")\n")
    env = {**os.environ, "COLUMNS": "400",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(hide), os.environ.get("PYTHONPATH")]))}  # fmt: skip
    tests = [f"{Path(__file__)}::test_tutorial_runs[{page}]" for page in ("ray-cluster", "tune")]
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                        *tests], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=BLOCK_TIMEOUT_S)  # fmt: skip
    assert r.returncode == 0 and "2 skipped" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    for page in ("ray-cluster", "tune"):
        b = _first_ray_block(page)
        assert (f"docs/tutorials/{page}.md, the {b.lang} block at line {b.line} needs the [ray] extra "
                "(ImportError: No module named 'ray' (hidden))") in r.stdout, r.stdout[-3000:]  # fmt: skip
