"""Every public callable documents its parameters and what it returns (NumPy docstring style).

The public API is what each subpackage lists in ``__all__`` (a module listed there contributes
its own ``__all__``; a subpackage whose ``__all__`` is empty, ``experiments``, contributes each
public module's); for a class, its constructor and its public methods, those inherited from
another class of the package included (checked once, where they are defined). A callable passes
when its docstring has a ``Parameters`` section naming every parameter of its signature (a
class: the constructor's, in the class or the ``__init__`` docstring; dataclass-like records may
name their fields under ``Attributes``) and, when its body returns or yields a value, a
``Returns`` (or ``Yields``) section. The style and why: ``docs/DEVELOPING.md``.

``PENDING`` is the one list of subpackages not yet written to this rule (counted, not enforced);
it is empty: every subpackage is enforced. The count per subpackage::

    python tests/test_docstrings.py            # done / total per subpackage, then what is left
"""
from __future__ import annotations

import ast
import dataclasses
import functools
import importlib
import inspect
import pkgutil
import sys
import textwrap
import types

import pytest

import torch_tpgmm as tg

#: subpackages whose docstrings are still to be written to the rule (reported, not enforced)
PENDING: tuple[str, ...] = ()

SUBPACKAGES = tuple(tg._SUBPACKAGES)
_HEADERS = ("Parameters", "Other Parameters", "Attributes", "Returns", "Yields", "Raises", "Warns",
            "See Also", "Notes", "References", "Examples")


# ------------------------------------------------------------------------------------ parsing
def sections(doc: str | None) -> dict[str, list[str]]:
    """NumPy-style sections of a docstring: ``{title: lines}`` (a title underlined by dashes)."""
    lines = inspect.cleandoc(doc or "").splitlines()
    out: dict[str, list[str]] = {}
    current = None
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        title = line.strip()
        if title in _HEADERS and nxt.strip() and set(nxt.strip()) == {"-"}:
            current = title
            out.setdefault(current, [])
            i += 2
            continue
        if current is not None:
            out[current].append(line)
        i += 1
    return out


def documented_names(lines: list[str]) -> set[str]:
    """Names of the entries of a ``Parameters``-like section (``a, b : type`` or ``*args``)."""
    if not lines:
        return set()
    body = textwrap.dedent("\n".join(lines)).splitlines()
    names: set[str] = set()
    for line in body:
        if not line.strip() or line[0].isspace():
            continue
        head = line.split(" : ", 1)[0] if " : " in line else line.rstrip(":")
        for name in head.split(","):
            names.add(name.strip().lstrip("*").strip("`"))
    return names


def returns_value(fn) -> bool:
    """Does the function's own body return a value (``return x``, not ``None``) or yield?"""
    try:
        src = textwrap.dedent(inspect.getsource(inspect.unwrap(fn)))
    except (OSError, TypeError):
        return False
    tree = ast.parse(src)
    node = tree.body[0]
    if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
        return False

    def walk(n):
        for child in ast.iter_child_nodes(n):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
                continue
            yield child
            yield from walk(child)

    for child in walk(node):
        if isinstance(child, (ast.Yield, ast.YieldFrom)):
            return True
        if isinstance(child, ast.Return) and child.value is not None:
            if not (isinstance(child.value, ast.Constant) and child.value.value is None):
                return True
    return False


def _parameters(sig: inspect.Signature) -> list[str]:
    return [p.name for p in sig.parameters.values() if p.name not in ("self", "cls")]


def _is_record(cls) -> bool:
    return dataclasses.is_dataclass(cls) or (issubclass(cls, tuple) and hasattr(cls, "_fields"))


def problems_of_function(fn, *, doc=None, extra_doc: str = "", record: bool = False) -> list[str]:
    """What a callable's docstring misses: undocumented parameters, a missing Returns section."""
    doc = inspect.getdoc(fn) if doc is None else doc
    if not (doc or "").strip():
        return ["no docstring"]
    secs = sections(doc)
    extra = sections(extra_doc)
    named = documented_names(secs.get("Parameters", []) + secs.get("Other Parameters", [])
                             + extra.get("Parameters", []) + extra.get("Other Parameters", []))
    if record:
        named |= documented_names(secs.get("Attributes", []))
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return []
    out = [f"parameter {p!r} not documented" for p in _parameters(sig) if p not in named]
    if not isinstance(fn, type) and returns_value(fn) and not ({"Returns", "Yields"} & secs.keys()):
        out.append("no Returns section")
    return out


def problems_of_class(cls) -> list[str]:
    """A class documents its constructor's parameters (class or ``__init__`` docstring)."""
    if issubclass(cls, BaseException):
        return [] if (cls.__doc__ or "").strip() else ["no docstring"]
    init = cls.__dict__.get("__init__")
    init_doc = inspect.getdoc(init) if init is not None and init.__doc__ else ""
    return problems_of_function(cls, doc=inspect.cleandoc(cls.__doc__ or ""), extra_doc=init_doc or "",
                                record=_is_record(cls))


# ------------------------------------------------------------------------------------ walking
def _in_package(obj) -> bool:
    return (getattr(obj, "__module__", "") or "").startswith("torch_tpgmm.")


def _subpackage_of(module_name: str) -> str:
    return module_name.split(".")[1]


@functools.lru_cache(maxsize=1)
def public_callables():
    """``(subpackage, qualified name, problems)`` of every public callable, each counted once."""
    seen: dict[str, tuple[str, str, list[str]]] = {}

    def add(qualname: str, module: str, problems_fn):
        if qualname not in seen:
            seen[qualname] = (_subpackage_of(module), qualname, problems_fn())

    def visit_class(cls):
        add(f"{cls.__module__}.{cls.__qualname__}", cls.__module__, lambda: problems_of_class(cls))
        if issubclass(cls, BaseException):
            return
        for klass in cls.__mro__:
            if not _in_package(klass):
                continue
            for name, attr in vars(klass).items():
                if name.startswith("_") and name != "__call__":
                    continue
                qual = f"{klass.__module__}.{klass.__qualname__}.{name}"
                if isinstance(attr, (staticmethod, classmethod)):
                    fn = attr.__func__
                elif inspect.isfunction(attr):
                    fn = attr
                elif isinstance(attr, property):
                    add(qual, klass.__module__,
                        lambda attr=attr: [] if (attr.__doc__ or "").strip() else ["no docstring"])
                    continue
                else:
                    continue
                if isinstance(attr, classmethod) or isinstance(attr, staticmethod):
                    add(qual, klass.__module__, lambda fn=fn: problems_of_function(fn))
                else:
                    add(qual, klass.__module__, lambda fn=fn: problems_of_function(fn))

    def visit_module(mod: types.ModuleType, done: set):
        if mod.__name__ in done:
            return
        done.add(mod.__name__)
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name)
            if isinstance(obj, types.ModuleType):
                if obj.__name__.startswith("torch_tpgmm."):
                    visit_module(obj, done)
            elif isinstance(obj, type):
                if _in_package(obj):
                    visit_class(obj)
            elif inspect.isfunction(obj) and _in_package(obj):
                add(f"{obj.__module__}.{obj.__qualname__}", obj.__module__, lambda obj=obj: problems_of_function(obj))

    done: set = set()
    for sub in SUBPACKAGES:
        package = importlib.import_module(f"torch_tpgmm.{sub}")
        visit_module(package, done)
        if not package.__all__:   # a package of programs (experiments): each public module's __all__
            for info in pkgutil.iter_modules(package.__path__, package.__name__ + "."):
                if not info.name.rsplit(".", 1)[1].startswith("_"):
                    visit_module(importlib.import_module(info.name), done)
    return tuple(sorted(seen.values()))


def report() -> dict[str, tuple[int, int]]:
    """``{subpackage: (documented, total)}``."""
    counts = {sub: [0, 0] for sub in SUBPACKAGES}
    for sub, _, problems in public_callables():
        counts[sub][1] += 1
        counts[sub][0] += not problems
    return {k: (v[0], v[1]) for k, v in counts.items()}


# ------------------------------------------------------------------------------------ tests
def test_parser_reads_numpy_sections():
    doc = """Summary.

    Parameters
    ----------
    x, y : Tensor (N, D)
        Points.
    *args, **kwargs
        Passed on.

    Returns
    -------
    Tensor (N,)
    """
    secs = sections(doc)
    assert documented_names(secs["Parameters"]) == {"x", "y", "args", "kwargs"}
    assert "Returns" in secs

    def f(x, y, z):
        """Summary.

        Parameters
        ----------
        x, y : int
        """
        return x

    assert problems_of_function(f) == ["parameter 'z' not documented", "no Returns section"]


@pytest.mark.parametrize("sub", [s for s in SUBPACKAGES if s not in PENDING])
def test_public_callables_document_parameters_and_returns(sub):
    missing = [f"{q}: {', '.join(p)}" for s, q, p in public_callables() if s == sub and p]
    assert not missing, "\n".join(missing)


def test_pending_names_subpackages():
    assert set(PENDING) <= set(SUBPACKAGES)


if __name__ == "__main__":
    rows = public_callables()
    for sub, (done, total) in report().items():
        mark = " (pending)" if sub in PENDING else ""
        print(f"{sub:12s} {done:4d} / {total:4d}{mark}")
    print(f"{'all':12s} {sum(not p for *_, p in rows):4d} / {len(rows):4d}")
    if "-v" in sys.argv:
        for sub, q, p in rows:
            if p:
                print(f"  {q}: {', '.join(p)}")
