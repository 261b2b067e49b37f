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
LAYER = {"rada_model": 0, "controllers": 1, "app": 2, "bench": 3}
SCRIPTS = ("bench",)
"""The benchmarks, above the packages: they may import any package (and each other), no test
module, and no module's private names."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources(folders=PACKAGES + SCRIPTS) -> dict[str, ast.Module]:
    out = {}
    for pkg in folders:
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


def test_the_benchmarks_import_no_test_module():
    found = []
    for mod, tree in sources(SCRIPTS).items():
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                     else [])
            found += [f"{mod}: {n}" for n in names if n.split(".")[0] == "tests"]
    assert not found, found
    assert len(sources(SCRIPTS)) >= 10  # the benchmarks are read (a moved folder fails here)


def test_the_benchmarks_use_no_private_name():
    """A benchmark measures through the public interface: no ``_``-prefixed attribute of any
    object but its own (``console.dashboard._weights_now()`` was one)."""
    found = [f"{mod}: .{node.attr} ({node.lineno})" for mod, tree in sources(SCRIPTS).items()
             for node in ast.walk(tree)
             if isinstance(node, ast.Attribute) and node.attr.startswith("_")
             and not node.attr.startswith("__")
             and not (isinstance(node.value, ast.Name) and node.value.id == "self")]
    assert not found, found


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


# ---------------------------------------------------------------------------- fenced internals
FENCES = {"app.vendor.viser_private": "viser", "app.vendor.rerun_private": "rerun"}
"""The one module of each library that may touch its private interfaces."""
FENCED_NAMES = {
    "viser": {"_websock_server", "_live_connections", "_websock_connection", "_messages",
              "_handle_from_node_name"},
    "rerun": {"rerun_bindings", "_from_native", "_log_to_stream", "unregister_shutdown",
              "rerun_shutdown"},
}
"""The private names each fence uses today: no other module may name them."""
LIBRARIES = {"viser": ("viser",), "rerun": ("rerun", "rerun_bindings", "rerun_sdk")}


def private_uses(tree: ast.Module) -> list[str]:
    """Every use in ``tree`` of a fenced name, of a library's ``_``-prefixed module, or of a
    ``_``-prefixed attribute of a name bound to a library (``rr._x``, ``viser._y``)."""
    libs = {n for names in LIBRARIES.values() for n in names}
    fenced = set().union(*FENCED_NAMES.values())
    bound = {}  # local name -> library module it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] not in libs:
                    continue
                bound[a.asname or parts[0]] = a.name
                if any(p.startswith("_") or p in fenced for p in parts):
                    found.append(f"import {a.name} ({node.lineno})")
        elif isinstance(node, ast.ImportFrom) and node.module:
            parts = node.module.split(".")
            if parts[0] in libs:
                for a in node.names:
                    if any(p.startswith("_") for p in parts) or a.name.startswith("_") or \
                            a.name in fenced:
                        found.append(f"from {node.module} import {a.name} ({node.lineno})")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            if node.attr in fenced:
                found.append(f".{node.attr} ({node.lineno})")
            elif (node.attr.startswith("_") and not node.attr.startswith("__")
                  and isinstance(node.value, ast.Name) and node.value.id in bound):
                found.append(f"{node.value.id}.{node.attr} ({node.lineno})")
    return found


def test_only_the_fences_touch_viser_and_reruns_private_interfaces():
    trees = sources(PACKAGES + SCRIPTS + ("tests",))
    bad = {m: uses for m, t in trees.items() if m not in FENCES and (uses := private_uses(t))}
    assert not bad, f"third-party internals outside app/vendor/: {bad}"
    for fence in FENCES:  # each fence still holds what it fences (else this test sees nothing)
        assert private_uses(trees[fence]), fence


def test_the_guard_sees_every_kind_of_private_use():
    tree = ast.parse("import rerun as rr\nimport rerun_bindings\nfrom viser._messages import M\n"
                     "rr._private()\nserver._websock_server\nrr.unregister_shutdown()\n"
                     "rr.log('x')\nself._own = 1\nimport _thread\n")
    assert sorted(private_uses(tree)) == sorted([
        "import rerun_bindings (2)", "from viser._messages import M (3)", "rr._private (4)",
        "._websock_server (5)", ".unregister_shutdown (6)"])
