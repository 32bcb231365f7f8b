"""The import graph runs one way (README, "The pipeline, folder by folder"): a module imports
only modules of its own stage or of earlier stages, the library never imports the command
line, nothing in production but the runner's `numpy` backend imports the independent NumPy
reference, and no production module imports inside a function. Checked on the source text
with `ast`, independently of what Python happens to have imported."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# stage of each project module (prefix match, longest first); lower stages come first
STAGES = {
    "derive": 0,
    "rmfc_codegen": 1,  # the package's __init__ (version only)
    "rmfc_codegen.errors": 1,
    "rmfc_codegen.config": 1,
    "rmfc_codegen.reference_twolink": 1,
    "rmfc_codegen.reference_numpy": 1,
    "rmfc_codegen.fuzzy": 2,
    "rmfc_codegen.laws": 2,
    "rmfc_codegen.rule_sums": 2,
    "rmfc_codegen.controller": 3,
    "rmfc_codegen.build": 3,
    "rmfc_codegen.initialise": 4,
    "rmfc_codegen.design": 4,
    "rmfc_codegen.discrete": 4,
    "rmfc_codegen.c_model": 5,
    "rmfc_codegen.c_source": 5,
    "rmfc_codegen.driver": 5,
    "rmfc_codegen.generate": 5,
    "rmfc_codegen.compile": 6,
    "rmfc_codegen.run_plan": 7,
    "rmfc_codegen.backends": 7,
    "rmfc_codegen.stiff": 7,
    "rmfc_codegen.simulate": 7,
    "rmfc_codegen.export": 8,
    "rmfc_codegen.experiments": 9,
    "rmfc_codegen.cli": 10,
}
REFERENCE = ("rmfc_codegen.reference_numpy", "rmfc_codegen.reference_twolink")
MAY_IMPORT_REFERENCE = {"rmfc_codegen.experiments.runner"}  # the `numpy` backend


def stage(module: str) -> int | None:
    best = None
    for name in sorted(STAGES, key=len, reverse=True):
        if module == name or module.startswith(name + "."):
            best = STAGES[name]
            break
    return best


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_imports(path: Path, name: str) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) of every project import in `path`."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    up = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(up + ([base] if base else []))
                # `from pkg import module` imports pkg.module; `from mod import name` has the
                # stage of mod (a name is not a module, so its prefix is the module's)
                found.extend((f"{base}.{a.name}", child.lineno, in_function)
                             for a in child.names)
            visit(child, inner)

    visit(tree, False)
    return [(m, line, f) for m, line, f in found if stage(m) is not None]


SOURCES = sorted(p for folder in ("derive", "rmfc_codegen") for p in (ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_run_one_way(path: Path) -> None:
    name = module_name(path)
    own = stage(name)
    for target, line, _ in project_imports(path, name):
        assert stage(target) <= own, f"{name}:{line} imports {target}, a later stage"
        if target.startswith(REFERENCE) and not name.startswith(REFERENCE):
            assert name in MAY_IMPORT_REFERENCE, f"{name}:{line} uses the NumPy reference"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_project_import_inside_a_function(path: Path) -> None:
    name = module_name(path)
    inside = [(t, line) for t, line, f in project_imports(path, name) if f]
    assert not inside, f"{name} imports inside functions: {inside}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_modules_stay_small(path: Path) -> None:
    assert len(path.read_text().splitlines()) <= 500, path
