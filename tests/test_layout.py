"""The architecture, checked from the sources: one-way layers, no import cycles, no module
reaching into another's private names, and a product that cites nothing outside itself."""

from __future__ import annotations

import ast
import subprocess
from pathlib import Path

import pytest

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rada_model", "controllers", "app")
LAYER = {"rada_model": 0, "controllers": 1, "app": 2}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources() -> dict[str, ast.Module]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[module_name(path)] = ast.parse(path.read_text(), str(path))
    return out


def resolve(name: str, modules: dict) -> str | None:
    """The project module ``name`` refers to (a module, or the module defining a name)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(mod: str, tree: ast.Module, modules: dict) -> set[str]:
    """Every project module ``mod`` imports, at module level or inside a function."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = mod.split(".")[:len(mod.split(".")) - node.level + (mod in PACKAGES)]
                base = ".".join(pkg + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for n in names:
            target = resolve(n, modules)
            if target is not None and target != mod:
                out.add(target)
    return out


@pytest.fixture(scope="module")
def graph():
    modules = sources()
    return modules, {m: imports(m, t, modules) for m, t in modules.items()}


def test_the_layers_are_one_way(graph):
    _, edges = graph
    wrong = [(a, b) for a, targets in edges.items() for b in targets
             if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]]
    assert not wrong, wrong


def test_there_are_no_import_cycles(graph):
    _, edges = graph
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for n in sorted(edges[m]):
            if state.get(n) == 1:
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_no_module_uses_another_modules_private_names(graph):
    modules, _ = graph
    found = []
    for mod, tree in modules.items():
        aliases = {}  # local name -> project module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        if resolve(node.module, modules):
                            found.append(f"{mod}: from {node.module} import {a.name}")
                    if f"{node.module}.{a.name}" in modules:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in modules:
                        aliases[a.asname or a.name.split(".")[0]] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__") and aliases[node.value.id] != mod):
                found.append(f"{mod}: {node.value.id}.{node.attr}")
    assert not found, found


def test_the_project_cites_nothing_outside_itself():
    """No tracked file names notes that are not in the repository or speaks of anything held
    back from it (the words are assembled here so that this file does not match itself)."""
    words = ["ERR" + "ATA", "STA" + "CK.md", "with" + "held", "../" + "shared", "ARCHI" +
             "TECTURE.md", "STY" + "LE.md"]
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    hits = []
    for name in files:
        path = ROOT / name
        if not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [f"{name}: {w}" for w in words if w in text]
    assert not hits, hits


def test_every_document_the_project_cites_exists():
    """A document of docs/ named anywhere in a tracked file is a tracked file itself."""
    import re
    files = set(subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split())
    missing = []
    for name in sorted(files):
        path = ROOT / name
        if not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        missing += [f"{name}: {doc}" for doc in set(re.findall(r"docs/[\w-]+\.md", text))
                    if doc not in files]
    assert not missing, missing
