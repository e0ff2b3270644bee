"""MkDocs hooks (mkdocs.yml ``hooks:``).

The reference pages hold placeholders such as ``<!-- marl-ems-reference: cli -->`` that are
replaced at build time by text generated from the code (docs/reference_gen.py, which reads the
CLI parser, the config dataclasses' field metadata and marl_ems.results.COLUMNS), so the CLI, key
and column tables cannot drift from it.

The notebooks in docs/notebooks/ become pages of the site without a notebook plugin: for each
``<name>.ipynb`` a page ``notebooks/<name>.md`` is generated at build time (markdown cells as
they are, code cells as ``python`` blocks, no outputs), with a link to the ``.ipynb`` itself,
which mkdocs copies into the site as a static file."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

# The repository's package, also when mkdocs runs from a checkout that is not installed, and the
# reference pages' generator beside this file.
DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
for _path in (ROOT, DOCS):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from reference_gen import fill_placeholders  # noqa: E402

NOTEBOOKS = "notebooks"  # under docs_dir


def cell_source(cell: dict[str, Any]) -> str:
    """A cell's text (nbformat 4 stores it as one string or a list of lines)."""
    src = cell.get("source", "")
    return src if isinstance(src, str) else "".join(src)


def fence(code: str, lang: str = "python") -> str:
    """``code`` in a backtick fence longer than any backtick run inside it."""
    longest = max((len(m) for m in re.findall(r"`+", code)), default=0)
    ticks = "`" * max(3, longest + 1)
    return f"{ticks}{lang}\n{code.rstrip()}\n{ticks}"


def notebook_markdown(nb: dict[str, Any], ipynb_name: str, repo_path: str = "") -> str:
    """The Markdown page of a notebook (pure): its markdown cells as they are, its code cells as
    ``python`` blocks, raw cells as ``text`` blocks; outputs are not rendered. A note with a
    link to ``ipynb_name`` (relative to the page) follows the title, the first markdown cell's
    ``# `` heading, or ``# <name>`` where there is none."""
    if nb.get("nbformat") != 4:
        raise ValueError(f"{ipynb_name}: not an nbformat 4 notebook")
    blocks = []
    for cell in nb.get("cells", []):
        src = cell_source(cell)
        if not src.strip():
            continue
        kind = cell.get("cell_type")
        if kind == "markdown":
            blocks.append(src.strip("\n"))
        elif kind == "code":
            blocks.append(fence(src))
        else:
            blocks.append(fence(src, "text"))
    where = f" (`{repo_path}` in the repository)" if repo_path else ""
    note = (
        f'!!! note "A Jupyter notebook"\n'
        f"    This page is the notebook [`{ipynb_name}`]({ipynb_name}){where}, its code cells "
        f"without their outputs (none are committed): download it and run it in Jupyter, or "
        f"run the blocks in order in one Python session."
    )
    title, _, rest = (blocks[0] if blocks else "").partition("\n")
    if title.startswith("# "):
        blocks[0] = f"{title}\n\n{note}\n\n{rest.lstrip()}".rstrip()
    else:
        blocks.insert(0, f"# {Path(ipynb_name).stem}\n\n{note}")
    return "\n\n".join(blocks) + "\n"


def on_files(files: Any, config: Any) -> Any:
    from mkdocs.structure.files import File

    docs_dir = Path(config["docs_dir"])
    for path in sorted((docs_dir / NOTEBOOKS).glob("*.ipynb")):
        nb = json.loads(path.read_text(encoding="utf-8"))
        src_uri = f"{NOTEBOOKS}/{path.stem}.md"
        if files.get_file_from_path(src_uri) is not None:
            raise ValueError(f"docs/{src_uri} exists; it would be the page of {path.name}")
        try:
            repo_path = path.resolve().relative_to(ROOT).as_posix()
        except ValueError:  # a docs_dir outside the repository
            repo_path = ""
        content = notebook_markdown(nb, path.name, repo_path)
        files.append(File.generated(config, src_uri, content=content))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    return fill_placeholders(markdown)
