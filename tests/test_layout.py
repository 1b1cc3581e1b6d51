"""The package's import graph has no cycle (issue 21, "One model, one path").

Every module under ``src/mhdp`` is parsed with :mod:`ast` and every import of an mhdp module is an edge: at module
level and inside functions and methods, relative (``from . import x``, ``from .x import y``, ``from .. import z``)
and absolute (``import mhdp.x``, ``from mhdp.x import y``); ``from . import name`` is an edge to the submodule
``mhdp.name`` when there is one. A late import inside a function hides a cycle, it does not remove it, so it
counts. Left out: imports under ``if TYPE_CHECKING:`` (never run), the implicit import of a parent package's
``__init__`` (it runs first, and ``mhdp/__init__`` exports names lazily) and ``importlib.import_module`` calls.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mhdp"


def _modules(root: Path, name: str) -> dict:
    """Module name -> (path, is_package) of every ``.py`` file under the package folder ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts.pop()
        out[".".join([name, *parts])] = (path, is_pkg)
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
        and isinstance(test.value, ast.Name) and test.value.id == "typing"
    )


def _import_nodes(node: ast.AST):
    """Every Import / ImportFrom node under ``node``, at any depth, except the bodies of ``if TYPE_CHECKING:``."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for sub in child.orelse:
                yield from _import_nodes_of(sub)
            continue
        yield from _import_nodes_of(child)


def _import_nodes_of(node: ast.AST):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        yield node
    yield from _import_nodes(node)


def _known(modules: dict, dotted: str):
    """The longest prefix of ``dotted`` that is a module of the package (None if none)."""
    parts = dotted.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def import_graph(root: Path, name: str) -> dict:
    """Module -> {imported module: [line numbers]} among the modules of the package at ``root`` named ``name``."""
    modules = _modules(root, name)
    graph = {}
    for mod, (path, is_pkg) in modules.items():
        edges: dict = {}
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in _import_nodes(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [_known(modules, a.name) for a in node.names if a.name.split(".")[0] == name]
            else:
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                if src.split(".")[0] != name:
                    continue
                for a in node.names:
                    sub = f"{src}.{a.name}"
                    targets.append(sub if sub in modules else _known(modules, src))
            for t in targets:
                if t is not None and t != mod:
                    lines = edges.setdefault(t, [])
                    if node.lineno not in lines:
                        lines.append(node.lineno)
        graph[mod] = edges
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted; sorted."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def describe(graph: dict, comp: list) -> str:
    lines = [" <-> ".join(comp)]
    for a in comp:
        for b, linenos in sorted(graph[a].items()):
            if b in comp:
                lines.append(f"    {a} imports {b} (line {', '.join(map(str, linenos))})")
    return "\n".join(lines)


def test_the_mhdp_import_graph_has_no_cycle():
    graph = import_graph(PACKAGE, "mhdp")
    assert "mhdp._gibbs" in graph and "mhdp.envs" in graph  # the whole package was read, subpackages too
    found = cycles(graph)
    report = "\n".join(describe(graph, c) for c in found)
    print(report)
    assert not found, f"{len(found)} import cycle(s):\n{report}"


def _write(root: Path, files: dict) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


def test_the_detector_finds_a_cycle_in_a_synthetic_package(tmp_path):
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "from importlib import import_module\nimport_module('.a', __name__)\n",
        "a.py": "def f():\n    from . import b  # a late import\n    return b\n",
        "b.py": "from .a import f\n",
        "c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import f\nimport pkg.sub.d\n",
        "sub/__init__.py": "",
        "sub/d.py": "from .. import c\n",
        "sub/e.py": "import typing\nif typing.TYPE_CHECKING:\n    from . import d\nelse:\n    from pkg import b\n",
        "f.py": "class F:\n    def m(self):\n        from pkg.sub import e\n",
    })
    graph = import_graph(pkg, "pkg")
    assert graph["pkg.a"] == {"pkg.b": [2]}  # from . import b: the submodule, inside a function
    assert graph["pkg.b"] == {"pkg.a": [1]}
    assert graph["pkg.c"] == {"pkg.sub.d": [4]}  # the TYPE_CHECKING import is left out
    assert graph["pkg.sub.d"] == {"pkg.c": [1]}  # from .. import c
    assert graph["pkg.sub.e"] == {"pkg.b": [5]}  # the else branch of TYPE_CHECKING runs
    assert graph["pkg.f"] == {"pkg.sub.e": [3]}  # inside a method, absolute
    assert graph["pkg"] == {}  # import_module calls are not edges
    assert cycles(graph) == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.sub.d"]]
    assert "pkg.a imports pkg.b (line 2)" in describe(graph, ["pkg.a", "pkg.b"])
    # without the late import, no cycle
    (pkg / "a.py").write_text("def f():\n    return 1\n")
    (pkg / "sub" / "d.py").write_text("")
    assert cycles(import_graph(pkg, "pkg")) == []
