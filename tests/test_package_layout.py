"""The product package never imports the test fixtures in ``mitexture.testing``."""

from __future__ import annotations

import ast
from pathlib import Path

import mitexture

ROOT = Path(mitexture.__file__).resolve().parent
FIXTURES = "mitexture.testing"


def _module_name(path: Path) -> str:
    parts = ["mitexture", *path.relative_to(ROOT).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_fixture(name: str) -> bool:
    return name == FIXTURES or name.startswith(FIXTURES + ".")


def fixture_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The ``mitexture.testing`` modules that ``source`` (the module ``module``) imports,
    absolute or relative, or loads through ``importlib.import_module`` / ``__import__``."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if _is_fixture(a.name)]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
            found += [n for n in names if _is_fixture(n)][:1]
        elif isinstance(node, ast.Call) and node.args:
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            arg = node.args[0]
            if name in ("import_module", "__import__") and isinstance(arg, ast.Constant):
                if isinstance(arg.value, str) and _is_fixture(arg.value):
                    found.append(arg.value)
    return found


def test_the_checker_sees_every_spelling():
    mod = "mitexture.guidance.models"
    assert fixture_imports("import mitexture.testing.random_sd", mod)
    assert fixture_imports("from mitexture.testing import random_sd", mod)
    assert fixture_imports("from ..testing.random_sd import save_random_sd", mod)
    assert fixture_imports("from .. import testing", mod)
    assert fixture_imports("from . import testing", "mitexture", is_package=True)
    assert fixture_imports("import importlib\nimportlib.import_module('mitexture.testing')", mod)
    assert not fixture_imports("from . import tiny\nfrom ..assets import testing_data", mod)
    assert not fixture_imports("from .testing import x", mod)  # mitexture.guidance.testing


def test_product_code_never_imports_the_test_fixtures():
    files = sorted(ROOT.rglob("*.py"))
    assert len(files) > 30  # the walk found the package
    offenders = {}
    for path in files:
        module = _module_name(path)
        if _is_fixture(module):
            continue
        hits = fixture_imports(path.read_text(encoding="utf-8"), module, path.stem == "__init__")
        if hits:
            offenders[str(path.relative_to(ROOT))] = hits
    assert not offenders, f"product modules import {FIXTURES}: {offenders}"


def _imported_modules(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that the file ``path`` imports, at module level or inside a
    function (a lazy import still ties the two modules together)."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found |= {target} | {f"{target}.{a.name}" for a in node.names}
    return (found & modules) - {module}


def import_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, cycles = {}, {}, [], set(), []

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
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return cycles


def test_the_cycle_finder_finds_cycles():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_two_modules_import_each_other():
    """Each module's dependencies go one way (masks and photos, preview and the demo
    once imported each other)."""
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    edges = {m: _imported_modules(p, set(files)) for m, p in files.items()}
    assert import_cycles(edges) == []


# the modules that may import mitsuba / drjit: the render package, and fit's Dr.Jit side
# (each is imported only after mitexture.render.init() has picked the variant)
DRJIT_MODULES = {
    "mitexture.texture.drjit_bitmap",
    "mitexture.texture.drjit_ops",
    "mitexture.pipeline.fit_drjit",
    "mitexture.pipeline.drjit_optim",
}


def test_only_the_render_package_and_fits_drjit_side_import_mitsuba():
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        if module.startswith("mitexture.render") or module in DRJIT_MODULES:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            if any(n.split(".")[0] in ("mitsuba", "drjit") for n in names):
                offenders.append(f"{module}:{node.lineno}")
    assert not offenders, offenders
