"""The layout the code promises (DESIGN.md, README "Layout"): read from the sources, imports
inside functions included.

- the packages import only down the layer table (controller, reflective, cognitive, sim, ocm);
- inside ``ocm`` the sub-packages form a one-way stack: no module imports one above it;
- no module imports another in a circle;
- no private name (``_x``) is imported or reached through a module alias across modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controller", "reflective", "cognitive", "sim", "ocm")

#: what each package may import (DESIGN.md's table)
MAY_IMPORT = {
    "controller": {"controller"},
    "reflective": {"reflective", "controller"},
    "cognitive": {"cognitive", "controller", "sim"},
    "sim": {"sim"},
    "ocm": set(PACKAGES),
}

#: the stack inside ocm, bottom up; a module may import its own level and those below
OCM_LEVELS = [
    {"ocm.store", "ocm.config", "ocm.plugins"},
    {"ocm.loop"},
    {"ocm.evaluate"},
    {"ocm.layers"},
    {"ocm.report"},
    {"ocm.jobs"},
    {"ocm.cli"},
    {"ocm"},  # the package itself: its facade (ocm.run, ocm.OCM) imports lazily from the top
]


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The module of ours that ``name`` (a module or a name in one) is, or is in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> list[tuple[str, str, int]]:
    """(imported module, name or "", line) of every import of ``module``, at any depth, and
    every private attribute read through a module imported under a name."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    out, aliases = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = _owner(a.name)
                if target:
                    out.append((target, "", node.lineno))
                    aliases[a.asname or a.name.partition(".")[0]] = target if a.asname else _owner(a.name.partition(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in MODULES:  # a module imported from its package
                    out.append((full, "", node.lineno))
                    aliases[a.asname or a.name] = full
                else:
                    target = _owner(node.module)
                    if target:
                        out.append((target, a.name, node.lineno))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            if node.attr.startswith("_") and not node.attr.startswith("__"):
                out.append((aliases[node.value.id], node.attr, node.lineno))
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def _level(module: str) -> int:
    for i, names in enumerate(OCM_LEVELS):
        if any(module == n or module.startswith(n + ".") for n in names):
            return i
    raise AssertionError(f"{module} is in no level of the ocm stack; add it to OCM_LEVELS")


def test_packages_import_only_down_the_layer_table():
    bad = [f"{m}:{line} imports {t}" for m, imps in GRAPH.items() for t, _, line in imps
           if t.partition(".")[0] not in MAY_IMPORT[m.partition(".")[0]]]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_no_module_of_ocm_imports_one_above_it():
    bad = [f"{m}:{line} imports {t} (level {_level(t)} above {_level(m)})" for m, imps in GRAPH.items()
           if m.startswith("ocm") for t, _, line in imps if t.startswith("ocm") and _level(t) > _level(m)]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_no_circle_of_imports():
    """Tarjan's strongly connected components of the module graph: each a single module."""
    edges = {m: {t for t, _, _ in imps if t != m and not m.startswith(t + ".")} for m, imps in GRAPH.items()}
    # (a package's module importing its own package's __init__ is how Python loads it, not a circle)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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
                circles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not circles, circles


def test_no_private_name_crosses_a_module_boundary():
    bad = [f"{m}:{line} uses {t}.{name}" for m, imps in GRAPH.items() for t, name, line in imps
           if name.startswith("_") and not name.startswith("__") and t != m]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_the_checks_see_what_they_check():
    """The graph is read: the loop is imported by the layers, a private name would be seen."""
    assert any(t == "ocm.loop" for t, _, _ in GRAPH["ocm.layers.runner"])
    assert _level("ocm.jobs.life") > _level("ocm.report.life") > _level("ocm.layers.runner") > _level("ocm.loop.run")
    assert sum(len(v) for v in GRAPH.values()) > 300


def test_no_sys_path_edits_in_the_package():
    """Plug-ins resolve through one importer with an explicit search path (sim.plugins): no
    module touches sys.path or PYTHONPATH."""
    bad = []
    for m, f in MODULES.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name) \
                    and node.value.id == "sys":  # fmt: skip
                bad.append(f"{m}:{node.lineno} sys.path")
            elif isinstance(node, ast.Constant) and node.value == "PYTHONPATH":
                bad.append(f"{m}:{node.lineno} PYTHONPATH")
    assert not bad, bad
