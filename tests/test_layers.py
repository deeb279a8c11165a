"""The structure the code keeps: one-way layers (the import-linter contracts in pyproject.toml), no import cycle
between modules, imports at module top, and the lint and format rules (ruff, configured in pyproject.toml)."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import deque
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the .venv's bin: lint-imports and ruff are installed beside python
PACKAGES = ("cdpr_rt", "drivers", "sim_bus")

# Imports made inside a function on purpose, each with its reason; every other import is at module top.
# (module, qualified function name): reason
FUNCTION_IMPORTS_ALLOWED = {
    (
        "cdpr_rt.cli",
        "handler_of",
    ): "the command's module is imported by name once chosen, so --help loads no numpy, scipy or Zenoh",
    ("cdpr_rt.runtime.systemd", "load_factory"): "the --runtime MODULE:FACTORY plug-in is named on the command line",
    ("cdpr_rt.runtime.runner", "run_main"): "matplotlib only for `cdpr-rt run --out` (the figures)",
    (
        "sim_bus.hub.local",
        "LocalBus.send_batch",
    ): "python-can only for in-process nodes, which have it loaded: `python -m sim_bus.hub` starts without it",
}


def _tool(name: str, *args: str) -> subprocess.CompletedProcess:
    exe = BIN / name
    if not exe.exists():
        pytest.fail(f"{exe} is missing: `bash scripts/bootstrap.sh` installs the test extra of pyproject.toml")
    return subprocess.run(
        [str(exe), *args], cwd=ROOT, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL
    )


def test_the_layer_contracts_are_kept():
    """lint-imports checks pyproject.toml's contracts: the layers (a module imports only from its own layer or a
    lower one, `a | b` siblings not each other) and the pure core (no bus, network or plotting library)."""
    p = _tool("lint-imports", "--no-logo", "--no-cache")
    assert p.returncode == 0, f"lint-imports found broken contracts:\n{p.stdout}\n{p.stderr}"
    assert "0 broken" in p.stdout, p.stdout


def _module_graph():
    g = grimp.build_graph(*PACKAGES, cache_dir=None)
    mods = sorted(g.modules)
    return {m: sorted(i for i in g.find_modules_directly_imported_by(m) if i in g.modules) for m in mods}


def _cycles(edges: dict) -> list[list[str]]:
    """One shortest cycle per strongly connected component of more than one module (or a module importing
    itself), each as [m0, m1, ..., m0]."""
    index, low, on, stack, comps, counter = {}, {}, set(), [], [], [0]

    def strong(v):  # Tarjan, iterative over the successors of each module
        work = [(v, iter(edges[v]))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter[0]
                    counter[0] += 1
                    stack.append(nxt)
                    on.add(nxt)
                    work.append((nxt, iter(edges[nxt])))
                elif nxt in on:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                comps.append(sorted(comp))

    for v in edges:
        if v not in index:
            strong(v)
    out = []
    for comp in comps:
        members = set(comp)
        if len(comp) == 1 and comp[0] not in edges[comp[0]]:
            continue
        start = comp[0]  # the shortest way from start back to itself inside the component
        prev = {start: None}
        queue = deque([start])
        found = None
        while queue and found is None:
            u = queue.popleft()
            for w in edges[u]:
                if w == start:
                    found = u
                    break
                if w in members and w not in prev:
                    prev[w] = u
                    queue.append(w)
        path = [start]
        u = found
        while u is not None and u != start:
            path.append(u)
            u = prev[u]
        out.append([start, *reversed(path[1:]), start])
    return out


def test_the_cycle_finder_names_a_cycle():
    """The finder itself: a made-up graph with one two-module cycle and one three-module cycle."""
    edges = {"a": ["b"], "b": ["a", "c"], "c": ["d"], "d": ["e"], "e": ["c"], "f": ["a"]}
    assert sorted(_cycles(edges)) == [["a", "b", "a"], ["c", "d", "e", "c"]]
    assert _cycles({"a": ["b"], "b": []}) == []


def test_no_import_cycle_between_modules():
    cycles = _cycles(_module_graph())
    assert not cycles, "import cycles between modules:\n" + "\n".join("  " + " -> ".join(c) for c in cycles)


def _function_imports() -> list[tuple[str, str, int, str]]:
    """(module, qualified function name, line, statement) for every import inside a function of the packages
    (an import statement, or importlib.import_module / __import__ called there)."""
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            mod = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            tree = ast.parse(path.read_text(), str(path))

            def visit(node, scope: tuple, in_func: bool, mod=mod):
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        visit(child, (*scope, child.name), True, mod)
                    elif isinstance(child, ast.ClassDef):
                        visit(child, (*scope, child.name), in_func, mod)
                    elif in_func and (
                        isinstance(child, (ast.Import, ast.ImportFrom))
                        or (
                            isinstance(child, ast.Call)
                            and ast.unparse(child.func) in ("importlib.import_module", "__import__")
                        )
                    ):
                        found.append((mod, ".".join(scope), child.lineno, ast.unparse(child)))
                        visit(child, scope, in_func, mod)
                    else:
                        visit(child, scope, in_func, mod)

            visit(tree, (), False)
    return found


def test_imports_are_at_module_top():
    """An import inside a function hides a dependency from the layer check's reader; the few made on purpose
    are FUNCTION_IMPORTS_ALLOWED, each with its reason."""
    hidden = [f for f in _function_imports() if (f[0], f[1]) not in FUNCTION_IMPORTS_ALLOWED]
    assert not hidden, f"{len(hidden)} imports inside functions:\n" + "\n".join(
        f"  {m}.{fn} (line {ln}): {stmt}" for m, fn, ln, stmt in hidden
    )


def test_the_allowed_function_imports_still_exist():
    """An allow-list entry whose import has gone is removed, so the list says what the code does."""
    seen = {(m, fn) for m, fn, _, _ in _function_imports()}
    stale = sorted(set(FUNCTION_IMPORTS_ALLOWED) - seen)
    assert not stale, f"allow-listed function imports that no longer exist: {stale}"


def test_ruff_check_passes():
    p = _tool("ruff", "check", "--no-cache", ".")
    assert p.returncode == 0, f"ruff check:\n{p.stdout}\n{p.stderr}"


def test_ruff_format_is_applied():
    p = _tool("ruff", "format", "--check", "--no-cache", "--output-format", "concise", ".")
    assert p.returncode == 0, f"ruff format --check (the files it would reformat):\n{p.stdout}\n{p.stderr}"
