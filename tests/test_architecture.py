"""The floors of docs/architecture.md hold: each package imports only the packages below it, no
module imports a private name of another, and nothing imports a package by a string
(``importlib.import_module``) to hide an edge of the graph."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fffb", "baselines", "tasks", "protocols", "reports")
#: what each package may import (itself included); fffb/cli.py, the command, sits on top
ALLOWED = {
    "fffb": {"fffb"},
    "baselines": {"fffb", "baselines"},
    "tasks": {"tasks"},
    "protocols": {"fffb", "baselines", "tasks", "protocols"},
    "reports": {"tasks", "protocols", "reports"},
}
TOP = {ROOT / "fffb" / "cli.py"}


def _modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield package, path


def _imports(tree: ast.AST):
    """(line, module, names) of every import in ``tree``, nested ones included."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, ()
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module, tuple(a.name for a in node.names)


def floor_violations(package: str, source: str) -> list[str]:
    """The imports of a module of ``package`` (its ``source``) against the floors."""
    return [f"{line}: {module}" for line, module, _ in _imports(ast.parse(source))
            if module.split(".")[0] in PACKAGES
            and module.split(".")[0] not in ALLOWED[package]]  # fmt: skip


def _is_module(parts: list[str], name: str) -> bool:
    return (ROOT.joinpath(*parts) / f"{name}.py").exists()


def private_imports(package: str, source: str) -> list[str]:
    """Private names of another module imported by a module of ``package``, and private modules
    of another package."""
    wrong = []
    for line, module, names in _imports(ast.parse(source)):
        parts = module.split(".")
        if parts[0] not in PACKAGES:
            continue
        own = parts[0] == package
        # a package's private module is shared by its modules (protocols.failures._base,
        # reports._rliable): importing it, or a private name from it, stays inside the package
        shared = own and parts[-1].startswith("_")
        private = [n for n in names if n.startswith("_") and not n.startswith("__")
                   and not (shared or (own and _is_module(parts, n)))]  # fmt: skip
        foreign_private_module = not own and any(p.startswith("_") for p in parts)
        if private or foreign_private_module:
            wrong.append(f"{line}: from {module} import {', '.join(names)}")
    return wrong


def test_every_package_imports_only_the_floors_below_it():
    wrong = [f"{path.relative_to(ROOT)}:{v}" for package, path in _modules() if path not in TOP
             for v in floor_violations(package, path.read_text())]  # fmt: skip
    assert not wrong, "imports against the floors:\n" + "\n".join(wrong)


def test_no_module_imports_another_modules_private_name():
    wrong = [f"{path.relative_to(ROOT)}:{v}" for package, path in _modules()
             for v in private_imports(package, path.read_text())]  # fmt: skip
    assert not wrong, "private names imported across modules:\n" + "\n".join(wrong)


def test_no_package_is_imported_by_a_string():
    wrong = []
    for _, path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and str(node.args[0].value).split(".")[0] in PACKAGES
            ):
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not wrong, "a package imported by a string literal: " + ", ".join(wrong)


def test_the_checks_see_what_they_must_refuse():
    assert floor_violations("fffb", "def f():\n    from protocols import store\n")
    assert floor_violations("tasks", "import reports.build")
    assert not floor_violations("protocols", "from fffb.method import BatchedFFFB")
    assert private_imports("baselines", "from fffb.optim import _Adapter")
    assert private_imports("fffb", "from reports._rliable import iqm")
    assert not private_imports("reports", "from reports._rliable import iqm")
