"""The tiers of ampc, kept: every import (module and function level) read from the source.

A module imports only modules of its own package or of a lower tier (not a neighbour on its own
tier: ``evaluate`` does not import ``learners``); no two modules import each other, even
through others; a private name (``_x``) is not taken across packages.  The tiers, lowest first,
are :data:`TIERS`; the docs' layout section and the README name the same.

``ALLOWED`` lists the violations of today, each with the move that removes it; a violation not in
it fails, and so does an entry that no longer occurs (so the list only shrinks).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "ampc"

#: Lowest first. A key is a module or package under ``ampc`` (``"teacher"`` covers ``ampc.teacher.*``).
TIERS: list[list[str]] = [
    ["errors", "__init__"],
    ["files", "imports", "progress", "parallel", "resources"],
    ["plants"],
    ["ocp", "policy", "runtime", "statesio"],
    ["teacher", "data", "learn"],
    ["sim", "success"],
    ["jobs", "safety", "falsifier"],
    ["learners", "evaluate", "export"],
    ["run"],
    ["cli"],
]

#: Neighbours on one tier that one of them may import, each with why.
NEIGHBOURS: dict[tuple[str, str], str] = {
    ("runtime", "policy"): "the deployment runtime reads the policy's files (policy.sidecar, policy.spec: no torch)",
}

#: Today's violations, each ``(kind, importer, imported)`` with the move that removes it.
ALLOWED: dict[tuple[str, str, str], str] = {}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


def _modules(root: Path = SRC) -> dict[str, Path]:
    return {_module_name(p, root): p for p in sorted((root / PACKAGE).rglob("*.py"))}


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _resolve(module: str, level: int, importer: str, importer_is_package: bool) -> str:
    if level == 0:
        return module
    base = importer.split(".")
    if not importer_is_package:
        base = base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _imports(modules: dict[str, Path]) -> list[tuple[str, str, str | None]]:
    """``(importer, imported module, name or None)`` for every ampc import in the tree."""
    found: list[tuple[str, str, str | None]] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == PACKAGE:
                        found.append((name, alias.name, None))
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(node.module or "", node.level, name, _is_package(path))
                if target.split(".")[0] != PACKAGE:
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in modules:
                        found.append((name, sub, None))
                    else:
                        found.append((name, target, alias.name))
    return found


def _key(module: str) -> str:
    """The tier key of a module: ``ampc.teacher.mpc`` -> ``teacher``, ``ampc`` -> ``__init__``
    (``python -m ampc``'s ``__main__`` is the CLI's)."""
    parts = module.split(".")
    key = parts[1] if len(parts) > 1 else "__init__"
    return "cli" if key == "__main__" else key


def _tier(module: str) -> int:
    key = _key(module)
    for level, keys in enumerate(TIERS):
        if key in keys:
            return level
    raise AssertionError(f"{module} is in no tier: add {key!r} to TIERS in tests/test_layers.py")


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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


def violations(root: Path = SRC) -> set[tuple[str, str, str]]:
    """Every ``(kind, importer, imported)`` of the tree under ``root``; kinds: ``upward``,
    ``sideways``, ``circle``, ``private``, ``missing`` (an ampc module that does not exist)."""
    modules = _modules(root)
    found: set[tuple[str, str, str]] = set()
    edges: dict[str, set[str]] = {}
    for importer, imported, name in _imports(modules):
        if imported not in modules:
            found.add(("missing", importer, imported))
            continue
        if imported != importer:
            edges.setdefault(importer, set()).add(imported)
        if _tier(imported) > _tier(importer):
            found.add(("upward", importer, imported))
        elif (_tier(imported) == _tier(importer) and _key(imported) != _key(importer)
              and (_key(importer), _key(imported)) not in NEIGHBOURS):
            found.add(("sideways", importer, imported))
        private = name is not None and name.startswith("_") and not name.startswith("__")
        private_module = any(part.startswith("_") and not part.startswith("__") for part in imported.split("."))
        if (private or private_module) and _key(imported) != _key(importer):
            found.add(("private", importer, f"{imported}.{name}" if private else imported))
    for comp in _cycles(edges):
        # one entry per edge inside the circle, so that each can be named by the move that ends it
        for a in comp:
            for b in sorted(edges.get(a, set()) & set(comp)):
                found.add(("circle", a, b))
    return found


def test_every_module_has_a_tier():
    for module in _modules():
        _tier(module)


def test_no_violation_beyond_the_allow_list():
    new = sorted(violations() - set(ALLOWED))
    assert not new, "imports that break the tiers (see tests/test_layers.py's docstring):\n" + "\n".join(
        f"  {kind}: {a} -> {b}" for kind, a, b in new)


def test_the_allow_list_only_shrinks():
    gone = sorted(set(ALLOWED) - violations())
    assert not gone, "allow-list entries that no longer occur (remove them):\n" + "\n".join(
        f"  {kind}: {a} -> {b}" for kind, a, b in gone)


@pytest.mark.parametrize("module, source, expected", [
    ("ampc.errors", "def f():\n    from ampc.cli import main\n", ("upward", "ampc.errors", "ampc.cli")),
    ("ampc.evaluate.metrics", "from ampc.learners import registry\n",
     ("sideways", "ampc.evaluate.metrics", "ampc.learners")),
    ("ampc.sim", "from ampc.teacher.mpc import _jit\n", ("private", "ampc.sim", "ampc.teacher.mpc._jit")),
    ("ampc.teacher.jit", "from ampc.teacher import mpc\n", ("circle", "ampc.teacher.jit", "ampc.teacher.mpc")),
])
def test_the_reader_finds_each_kind_of_violation(tmp_path, module, source, expected):
    """The checker itself, on a copy of the tree with one planted import (inside a function too)."""
    for name, path in _modules().items():
        target = tmp_path / path.relative_to(SRC)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(path.read_text() + ("\n" + source if name == module else ""))
    assert expected in violations(tmp_path)
    assert expected not in violations()
