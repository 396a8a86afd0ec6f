"""The package layers and the public-JAX rule, read from the source (no import needed):

* ``jaxrt`` (the renderer) imports neither ``fitting`` nor ``jaxrt_tools``; ``fitting`` does not
  import ``jaxrt_tools``: every edge of the import graph points down.
* No module imports ``jax._src`` (or registers a primitive through ``jax.interpreters``), nor
  names a ``jax._src`` module in its code (``sys.modules["jax._src..."]``), except
  ``jaxrt/_tricks.py``, the one module for tricks, and there only inside functions, run when a
  trick is used.
"""

from __future__ import annotations

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYERS = ("jaxrt", "fitting", "jaxrt_tools")  # bottom to top


def modules(package):
    for folder, _, files in os.walk(os.path.join(ROOT, package)):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                yield os.path.relpath(path, ROOT), ast.parse(open(path, encoding="utf-8").read(), path)


def imports(tree, top_level_only=False):
    """(imported module, line, at module level) for every import statement."""
    body = set(map(id, tree.body))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for n in names:
            if not top_level_only or id(node) in body:
                yield n, node.lineno, id(node) in body


def test_every_import_edge_points_down_the_layers():
    edges = []
    for k, package in enumerate(LAYERS):
        above = LAYERS[k + 1:]
        for path, tree in modules(package):
            for name, line, _ in imports(tree):
                if name.split(".")[0] in above:
                    edges.append(f"{path}:{line} imports {name}")
    assert not edges, "upward imports:\n" + "\n".join(edges)
    graph = {p: sorted({n.split(".")[0] for _, t in modules(p) for n, *_ in imports(t)} & set(LAYERS) - {p})
             for p in LAYERS}
    assert graph == {"jaxrt": [], "fitting": ["jaxrt"], "jaxrt_tools": ["fitting", "jaxrt"]}, graph


def test_jax_internals_only_in_the_tricks_module_and_only_when_used():
    found = []
    for package in LAYERS:
        for path, tree in modules(package):
            for name, line, top in imports(tree):
                private = name.startswith("jax._src") or name.startswith("jax.interpreters")
                if private and (path != os.path.join("jaxrt", "_tricks.py") or top):
                    found.append(f"{path}:{line} imports {name}{' at module level' if top else ''}")
    assert not found, "\n".join(found)


def _docstrings(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                yield id(first.value)


def test_no_module_but_the_tricks_names_jax_internals_in_its_code():
    found = []
    for package in LAYERS:
        for path, tree in modules(package):
            if path == os.path.join("jaxrt", "_tricks.py"):
                continue
            docs = set(_docstrings(tree))
            for node in ast.walk(tree):
                if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                        and "jax._src" in node.value):
                    found.append(f"{path}:{node.lineno} names {node.value!r}")
    assert not found, "\n".join(found)


def test_fitting_uses_jaxrt_s_public_api_and_has_no_import_circle():
    """``fitting`` names no private module of ``jaxrt`` (``jaxrt._x``, ``from jaxrt import _x``),
    and its own modules import one another without a circle (lazy imports inside functions
    included)."""
    private, graph = [], {}
    for path, tree in modules("fitting"):
        mod = os.path.splitext(os.path.basename(path))[0]
        graph[mod] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                parts = node.module.split(".")
                if parts[0] == "jaxrt" and (any(p.startswith("_") for p in parts[1:])
                                            or any(a.name.startswith("_") for a in node.names)):
                    private.append(f"{path}:{node.lineno}")
            elif isinstance(node, ast.Import):
                private += [f"{path}:{node.lineno}" for a in node.names
                            if a.name.startswith("jaxrt.") and "._" in a.name]
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                graph[mod] |= {node.module} if node.module else {a.name for a in node.names}
    assert not private, "private jaxrt imports: " + ", ".join(private)

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, seen + (n,))) for n in graph.get(a, ()))

    circles = sorted(m for m in graph if reaches(m, m))
    assert not circles, f"import circles through {circles}"
