"""The package's layout, from its own imports (every import, module level or inside a
function, read with ``ast``): no import cycle, Ray only in the Ray modules, the two training
backends side by side, results I/O below both evaluation backends."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "marl_ems"

# The modules that may import Ray: Ray's evaluation backend, the RLlib trainer, the Tune
# search, and the benchmark of Ray's sweep and RLlib's loop.
RAY_MODULES = {
    "marl_ems.evaluate_ray",
    "marl_ems.trainers.rllib",
    "marl_ems.trainers.tune",
    "marl_ems.bench.ray",
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def imports_of(path: Path, name: str, known: set[str]) -> set[str]:
    """Every module ``name`` imports (absolute and relative, ``from X import submodule``
    counted as the submodule), project modules as named in ``known``, others by their full
    dotted name."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, *([target] if target else [])])
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known)
    out.discard(name)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports_of(p, m, known) for m, p in mods.items()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in edges:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_cycles_finds_a_cycle_and_only_one():
    # hand-made graph: a -> b -> c -> a is one cycle, d -> a hangs off it
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(edges) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_imports_of_reads_lazy_and_relative_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from . import x\n\ndef g():\n    import ray.tune\n    from .y import z\n")
    got = imports_of(f, "pkg.sub.m", {"pkg.sub.x", "pkg.sub.y"})
    assert {"pkg.sub.x", "ray.tune", "pkg.sub.y"} <= got


def test_the_package_has_no_import_cycle():
    found = cycles(graph())
    assert not found, f"import cycles: {found}"


def test_ray_is_imported_only_in_the_ray_modules():
    users = {
        m for m, deps in graph().items() if any(d == "ray" or d.startswith("ray.") for d in deps)
    }
    assert users, "no module imports ray: the check would be vacuous"
    assert users <= RAY_MODULES, (
        f"ray imported outside the Ray modules: {sorted(users - RAY_MODULES)}"
    )


def test_the_training_backends_import_nothing_of_each_other():
    g = graph()
    assert "marl_ems.trainers.rllib" not in g["marl_ems.trainers.sb3"]
    assert "marl_ems.trainers.sb3" not in g["marl_ems.trainers.rllib"]


@pytest.mark.parametrize("backend", ["marl_ems.evaluate_ray", "marl_ems.pool"])
def test_results_io_lies_below_the_evaluation_backends(backend):
    g = graph()
    assert "marl_ems.evaluate" not in g[backend], f"{backend} imports marl_ems.evaluate"
    assert "marl_ems.evaluate" not in g["marl_ems.results"]


def layers(edges: dict[str, set[str]]) -> int:
    """The number of layers: the longest import chain, a cycle's modules counted as one."""
    comp = {m: m for m in edges}
    for c in cycles(edges):
        for m in c:
            comp[m] = c[0]
    memo: dict[str, int] = {}

    def depth(c: str, seen: frozenset) -> int:
        if c in memo:
            return memo[c]
        deps = {comp[w] for m in edges if comp[m] == c for w in edges[m] if w in edges} - {c}
        memo[c] = 1 + max((depth(d, seen | {c}) for d in deps if d not in seen), default=0)
        return memo[c]

    return max(depth(c, frozenset()) for c in set(comp.values()))


def long_functions(limit: int = 80) -> list[tuple[int, str]]:
    """(lines, module:function) of every function over ``limit`` lines, def to last line."""
    out = []
    for m, p in modules().items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append((n, f"{m}:{node.name}"))
    return sorted(out, reverse=True)


def test_layers_counts_a_chain_and_a_cycle_once():
    assert layers({"a": {"b"}, "b": {"c"}, "c": set()}) == 3
    assert layers({"a": {"b"}, "b": {"a", "c"}, "c": set()}) == 2


if __name__ == "__main__":  # the counts of a tree: python tests/test_layout.py [PACKAGE_DIR]
    import sys

    if len(sys.argv) > 1:
        PKG = Path(sys.argv[1]).resolve()
    g = graph()
    lines = sum(len(p.read_text().splitlines()) for p in modules().values())
    print(
        f"{len(g)} modules, {lines} lines, {layers(g)} layers, {len(cycles(g))} import cycles "
        f"({sum(len(c) for c in cycles(g))} modules in them), "
        f"{len(long_functions())} functions over 80 lines, {len(long_functions(60))} over 60"
    )
    for n, f in long_functions():
        print(f"  {n:4d} {f}")


def test_import_marl_ems_stays_light():
    # the package's top imports the sweep module (marl_ems.evaluate, callable): none of the
    # env, SUMO, torch or Ray may come with it (every CLI start and analysis pays for them)
    import subprocess
    import sys

    heavy = ("gymnasium", "pettingzoo", "torch", "ray", "libsumo", "traci", "marl_ems.env.corridor",
             "marl_ems.rollout", "stable_baselines3")  # fmt: skip
    code = f"import sys, marl_ems; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=PKG.parent, check=True).stdout.strip()  # fmt: skip
    assert out == "[]", f"import marl_ems loads {out}"
