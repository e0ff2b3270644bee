"""marl_ems.analysis only reads result folders: no module of it imports (at module level or
inside a function) what runs simulations, sweeps, trainings or audits. The sweeps that a
report or a model card needs are run by the orchestration modules outside the package
(marl_ems.reproduce, marl_ems.cards, marl_ems.signal_study, marl_ems.timespace), which then
hand the result folders to the analysis functions."""

from __future__ import annotations

import ast
from pathlib import Path

ANALYSIS = Path(__file__).resolve().parent.parent / "marl_ems" / "analysis"
# What marl_ems.analysis may import of the project: itself and the modules that read result
# files (an allowlist: a new module that runs episodes, or imports one that does, is refused
# until it is judged to read files only and added here).
ALLOWED = (
    "marl_ems.analysis",
    "marl_ems.results",
    "marl_ems.summary",
    "marl_ems.resources",
    "marl_ems.versions",
)


def _forbidden(name: str) -> bool:
    """A project module outside ALLOWED (``from marl_ems import x`` counts as marl_ems.x; the
    bare package, which every submodule's import runs, does not)."""
    if not name.startswith("marl_ems."):
        return False
    return not any(name == a or name.startswith(a + ".") for a in ALLOWED)


def _package(path: Path) -> str:
    """The dotted package a module of marl_ems/analysis lies in (for relative imports)."""
    rel = path.relative_to(ANALYSIS.parent.parent).with_suffix("")
    return ".".join(rel.parts[:-1])


def imported_modules(path: Path, package: str | None = None) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, wherever it is (module level, functions,
    branches): ``import a.b`` gives a.b; ``from a import b`` gives a and a.b (b may be a
    submodule); relative imports resolved against ``package`` (default: the file's)."""
    package = package if package is not None else _package(path)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parts, *([base] if base else [])])
            out.append((node.lineno, base))
            out += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return out


def forbidden_imports(path: Path) -> list[str]:
    """``FILE:LINE imports MODULE`` for each import statement of a project module outside
    ALLOWED (or of a submodule, or a name from one)."""
    bad: dict[int, str] = {}
    for line, name in imported_modules(path):
        if _forbidden(name):
            bad.setdefault(line, name)  # the statement's module, not each name it imports
    return [f"{path.name}:{line} imports {name}" for line, name in sorted(bad.items())]


def test_the_walk_finds_imports_wherever_they_are(tmp_path: Path):
    """The checker itself: imports inside functions and branches, ``from marl_ems import
    evaluate`` and relative imports count; any project module outside ALLOWED is refused, one
    that merely starts like an allowed name too (marl_ems.resultsx is not marl_ems.results)."""
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os\n"
        "from marl_ems import evaluate\n"
        "def f():\n"
        "    from marl_ems.trainers.tune import search_from_dict\n"
        "    if True:\n"
        "        import marl_ems.controllers.hold\n"
        "    from ..env import corridor\n"
        "    from marl_ems.evaluated_elsewhere import x\n"
        "    from marl_ems.results import read_rows\n"
        "    import marl_ems.resultsx\n"
    )
    names = {n for _, n in imported_modules(probe, package="marl_ems.analysis")}
    assert {"os", "marl_ems.results", "marl_ems.env.corridor"} <= names
    bad = {n for n in names if _forbidden(n)}
    assert bad == {"marl_ems.evaluate", "marl_ems.trainers.tune",
                   "marl_ems.trainers.tune.search_from_dict", "marl_ems.controllers.hold",
                   "marl_ems.env", "marl_ems.env.corridor", "marl_ems.evaluated_elsewhere",
                   "marl_ems.evaluated_elsewhere.x", "marl_ems.resultsx"}  # fmt: skip


def test_relative_imports_resolve_against_the_analysis_package():
    assert _package(ANALYSIS / "report.py") == "marl_ems.analysis"


def test_analysis_modules_import_nothing_that_runs_simulations():
    modules = sorted(ANALYSIS.glob("*.py"))
    assert len(modules) >= 5, modules  # the walk found the package
    bad = [b for path in modules for b in forbidden_imports(path)]
    assert not bad, (
        "marl_ems.analysis reads result folders only; run sweeps in an orchestration module "
        "(marl_ems.reproduce, marl_ems.cards, ...):\n" + "\n".join(bad)
    )


# The orchestration modules that run what marl_ems.analysis reads.
ORCHESTRATION = ("reproduce.py", "cards.py", "signal_study.py", "timespace.py")
MAX_FUNCTION_LINES = 80


def test_no_function_of_the_analysis_or_its_orchestration_is_over_80_lines():
    """Def line to last line, nested functions counted on their own too."""
    paths = [*sorted(ANALYSIS.glob("*.py")), *(ANALYSIS.parent / n for n in ORCHESTRATION)]
    long = []
    for path in paths:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.name}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long


def test_the_orchestration_modules_exist_outside_the_package():
    for name in ORCHESTRATION:
        path = ANALYSIS.parent / name
        assert path.exists(), path
        assert forbidden_imports(path), f"{name} runs nothing?"  # it does run sweeps
