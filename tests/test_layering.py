"""The layers of the package, by package name (design.md): each subpackage imports only from the
subpackages below it, and the package root stays small.

Every import of every module is read from the source, at the top and inside functions alike
(relative imports resolved against the file's package), so a lazy import cannot hide a layer
violation. A module of the package root counts as its own layer (``exceptions`` at the bottom,
``__main__``, the command line, at the top).
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "torch_tpgmm"

#: bottom to top; the members of one set sit side by side and import none of each other.
#: ``plotting`` and ``datasets``
#: may import the models below them; no model imports them.
LAYERS = [
    {"exceptions"},
    {"core"},
    {"mixtures"},
    {"manifolds", "control"},
    {"dmp"},
    {"dynamics"},
    {"baselines"},
    {"plotting", "datasets"},
    {"robot"},
    {"sim"},
    {"tasks"},
    {"experiments"},
    {"__main__"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}
MAX_ROOT_MODULES = 8


def _module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    is_pkg = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_pkg else parts), is_pkg


def _layer(module: str) -> str:
    """The layer of ``torch_tpgmm.<layer>...`` (``""`` for the package root's ``__init__``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _package(path: Path) -> str:
    """The package a file's relative imports are resolved against."""
    module, is_pkg = _module_name(path)
    return module if is_pkg else module.rsplit(".", 1)[0]


def _from_target(package: str, node: ast.ImportFrom) -> str:
    """The absolute module of ``from <target> import ...`` written in ``package``."""
    if not node.level:
        return node.module or ""
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path):
    """``(line, imported module or package)`` of every import in ``path`` inside torch_tpgmm,
    absolute or relative, at any depth of the file (functions, classes, ``try``, ``if``)."""
    package = _package(path)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            target = _from_target(package, node)
            if target == "torch_tpgmm":  # from torch_tpgmm import x: each x is a layer
                for alias in node.names:
                    yield node.lineno, f"torch_tpgmm.{alias.name}"
            elif target.startswith("torch_tpgmm."):
                yield node.lineno, target
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("torch_tpgmm."):
                    yield node.lineno, alias.name


def _sources():
    return sorted(PKG.rglob("*.py"))


def test_every_layer_has_a_place():
    """A new subpackage or root module must be given its place in LAYERS."""
    found = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    found |= {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    assert found <= set(RANK), f"not in LAYERS: {sorted(found - set(RANK))}"


def test_every_import_goes_down_the_layers():
    bad = []
    for path in _sources():
        module, _ = _module_name(path)
        layer = _layer(module)
        if layer == "":  # the root's __init__: lazy getattr only (checked below)
            continue
        if layer not in RANK:  # test_every_layer_has_a_place names it
            continue
        for line, target in _imports(path):
            other = _layer(target)
            if other == layer:
                continue
            if other not in RANK or RANK[other] >= RANK[layer]:
                bad.append(f"{path.relative_to(PKG)}:{line} ({layer}) imports {target} ({other or 'the root'})")
    assert not bad, "\n".join(bad)


def test_the_root_imports_nothing_at_import_time():
    """``torch_tpgmm/__init__.py`` loads subpackages on first access only (no import statement
    of the package), so ``import torch_tpgmm`` pulls in no layer."""
    assert not list(_imports(PKG / "__init__.py"))


def test_the_package_root_is_small():
    modules = sorted(p.name for p in PKG.glob("*.py"))
    assert len(modules) <= MAX_ROOT_MODULES, modules


def test_the_scanner_sees_imports():
    """Not vacuous: the layers' known imports are found, relative and inside functions alike."""
    seen = {_layer(t) for _, t in _imports(PKG / "tasks" / "scene.py")}
    assert "sim" in seen, seen
    seen = {_layer(t) for _, t in _imports(PKG / "experiments" / "comparison.py")}
    assert {"baselines", "mixtures", "datasets"} <= seen, seen
    assert RANK["mixtures"] < RANK["dmp"] < RANK["robot"] < RANK["experiments"]


# ---------------------------------------------------------------------- no import cycles
def _module_graph():
    """Module -> the package modules it imports at import time (top-level statements, not inside
    functions), each import resolved to a module (``from pkg import name`` -> pkg.name when that
    is a module, else pkg)."""
    modules = {_module_name(p)[0]: p for p in _sources()}
    graph = {}
    for name, path in modules.items():
        package = _package(path)
        edges = set()
        tree = ast.parse(path.read_text())
        stack = list(tree.body)
        while stack:
            node = stack.pop()
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(node, ast.ImportFrom):
                target = _from_target(package, node)
                for alias in node.names:
                    full = f"{target}.{alias.name}"
                    edges.add(full if full in modules else target)
            elif isinstance(node, ast.Import):
                edges.update(a.name for a in node.names)
            stack.extend(ast.iter_child_nodes(node))
        graph[name] = {e for e in edges if e in modules and e != name}
    return graph


def test_module_imports_form_no_cycle():
    graph = _module_graph()
    state, cycle = {}, []

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycle.append(path[path.index(nxt):] + [nxt] if nxt in path else path + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycle, cycle
    assert graph["torch_tpgmm.mixtures.tpgmm"] >= {"torch_tpgmm.mixtures.gmm", "torch_tpgmm.core.linalg"}


_FRESH = r"""
import importlib, os, sys, traceback
import numpy, torch  # loaded once; every child then imports one module of the package afresh
names = sys.argv[1:]
failed = []
for name in names:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(name)
        except BaseException:
            traceback.print_exc()
            os._exit(1)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    if status:
        failed.append(name)
print("FAILED", " ".join(failed))
"""


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs os.fork")
def test_every_module_imports_first():
    """Each module imports on its own in an interpreter where nothing of the package is loaded
    yet (one forked child per module), whatever it is imported after."""
    names = sorted(_module_name(p)[0] for p in _sources() if p.name != "__main__.py")
    names.append("torch_tpgmm.__main__")
    out = subprocess.run([sys.executable, "-c", _FRESH, *names], capture_output=True, text=True, timeout=600,
                         cwd=str(PKG.parent))
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "FAILED", out.stdout[-500:] + out.stderr[-3000:]


#: module -> names its ``__all__`` re-exports while another branch owns the module (to go after its merge)
REEXPORTS_OWNED_ELSEWHERE = {"torch_tpgmm.tasks.pizza": {"minimum_jerk"}}


def test_a_name_lives_in_one_module():
    """No re-export shims: the ``__all__`` of a module (not a package's ``__init__``, whose
    ``__all__`` is the subpackage's API) lists only names the module defines."""
    bad = []
    for path in _sources():
        if path.name == "__init__.py":
            continue
        tree = ast.parse(path.read_text())
        defined, exported = set(), []
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                defined.add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    defined.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
                    if isinstance(target, ast.Name) and target.id == "__all__":
                        exported = ast.literal_eval(node.value)
        module = _module_name(path)[0]
        extra = set(exported) - defined - REEXPORTS_OWNED_ELSEWHERE.get(module, set())
        if extra:
            bad.append(f"{path.relative_to(PKG)}: {sorted(extra)}")
    assert not bad, bad
