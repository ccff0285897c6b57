"""The package's shape: no import cycles, no private names across modules, local imports only with a reason.

These read the source (``ast``), so they hold for every module whether or not a test imports it.
"""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Third-party packages whose import costs seconds or needs a system component; a module may import them,
# or an internal module that loads them, inside the function that needs them.
HEAVY = {"warp", "ray", "moderngl", "pyopencl", "ezc3d", "pxr", "cv2", "matplotlib", "playwright",
         "potpourri3d", "igl", "trimesh"}


def _modules() -> dict[str, Path]:
    """Dotted name -> file, as installed (kernels/ and fallback/ become lgi_gpu.kernels, lgi_gpu.fallback)."""
    found = {}
    files = [*ROOT.glob("lgi_gpu/**/*.py"), *ROOT.glob("kernels/*.py"), *ROOT.glob("fallback/*.py")]
    for path in sorted(files):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[0] in ("kernels", "fallback"):
            parts = ["lgi_gpu", *parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in MODULES.items()}


def _imported(node: ast.AST) -> list[tuple[str, str | None]]:
    """(internal module, imported name or None) for each internal module an import statement loads."""
    out = []
    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
        for alias in node.names:
            full = f"{node.module}.{alias.name}"
            if full in MODULES:
                out.append((full, None))
            elif node.module in MODULES:
                out.append((node.module, alias.name))
    elif isinstance(node, ast.Import):
        out = [(alias.name, None) for alias in node.names if alias.name in MODULES]
    return out


def _top_level(tree: ast.Module) -> list[ast.AST]:
    statements = []
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            statements.append(node)
        elif isinstance(node, ast.Try):  # an optional import guarded at module level
            statements += [inner for inner in node.body if isinstance(inner, (ast.Import, ast.ImportFrom))]
    return statements


def _local(tree: ast.Module) -> list[ast.AST]:
    top = set(map(id, _top_level(tree)))
    return [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top]


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    edges = collections.defaultdict(set)
    for name, tree in TREES.items():
        statements = _top_level(tree) if top_level_only else [*_top_level(tree), *_local(tree)]
        for node in statements:
            edges[name] |= {target for target, _ in _imported(node) if target != name}
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in MODULES:
        if v not in index:
            visit(v)
    return components


def _heavy(name: str, edges: dict[str, set[str]]) -> set[str]:
    """The HEAVY third-party packages that importing this internal module loads (through its top imports)."""
    seen, todo, found = set(), [name], set()
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        for node in _top_level(TREES[module]):
            roots = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            found |= {root.split(".")[0] for root in roots} & HEAVY
        todo += edges.get(module, ())
    return found


def test_no_import_cycles_counting_function_local_imports():
    assert _cycles(_graph(top_level_only=False)) == []


def test_no_private_names_imported_across_modules():
    crossing = [f"{name} imports {target}.{imported}" for name, tree in TREES.items()
                for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                for target, imported in _imported(node) if imported and imported.startswith("_")]
    assert crossing == []


@pytest.mark.parametrize("name", sorted(MODULES))
def test_function_local_imports_are_heavy_and_say_why(name):
    """A local import defers a heavy optional dependency (directly or through an internal module) that the
    module's own top imports do not load already, with a comment on its line or the line above saying
    why; anything else belongs at the top of the module."""
    lines = MODULES[name].read_text().split("\n")
    edges = _graph(top_level_only=True)
    loaded = _heavy(name, edges)
    problems = []
    for node in _local(TREES[name]):
        internal = [target for target, _ in _imported(node)]
        roots = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
            [a.name for a in node.names] if isinstance(node, ast.Import) else []
        deferred = {r.split(".")[0] for r in roots} & HEAVY
        for target in internal:
            deferred |= _heavy(target, edges)
        if not deferred - loaded and (internal or roots):
            problems.append(f"line {node.lineno}: {ast.unparse(node)} defers nothing heavy the module does not "
                            "load already; import it at the top")
            continue
        statement, above = lines[node.lineno - 1:node.end_lineno], lines[node.lineno - 2].strip()
        if not any("#" in line for line in statement) and not above.startswith("#"):
            problems.append(f"line {node.lineno}: {ast.unparse(node)} has no comment saying why it is local")
    assert problems == []
