"""The test tree's own rules (issue #19): tests mirror the package tree, helpers come from
tests/support/ only, and nothing edits sys.path."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.support.paths import REPO_ROOT

TESTS = REPO_ROOT / "tests"
#: Folders of tests that are not one package's: whole-stack runs and the shared helpers.
OWN_FOLDERS = {"system", "support"}


def _modules() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_test_folder_is_a_package() -> None:
    # Without __init__.py pytest would put each folder on sys.path and same-named modules clash.
    folders = {p.parent for p in _modules()}
    missing = sorted(str(f.relative_to(REPO_ROOT)) for f in folders if not (f / "__init__.py").is_file())
    assert not missing, f"add an empty __init__.py to: {missing}"


def test_test_modules_sit_where_their_package_does() -> None:
    misplaced = []
    for path in _modules():
        relative = path.relative_to(TESTS)
        if len(relative.parts) == 1 or relative.parts[0] in OWN_FOLDERS:
            continue
        package = REPO_ROOT.joinpath(*relative.parts[:-1])
        if not package.is_dir():
            misplaced.append(f"{relative} (no {package.relative_to(REPO_ROOT)}/ in the repository)")
    assert not misplaced, misplaced


def test_helpers_live_in_support_and_nothing_imports_a_test_module_or_edits_sys_path() -> None:
    problems = []
    for path in _modules():
        relative = path.relative_to(TESTS)
        name = path.name
        if (
            name not in ("__init__.py", "conftest.py")
            and not name.startswith("test_")
            and relative.parts[0] != "support"
        ):
            problems.append(f"{relative}: a helper outside tests/support/")
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                imported = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                imported = [alias.name for alias in node.names]
            else:
                imported = []
            for module in imported:
                last = module.rsplit(".", 1)[-1]
                if last.startswith("test_") or (module.startswith("tests.") and not module.startswith("tests.support")):
                    problems.append(f"{relative}:{node.lineno}: imports {module}")
            if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", None) == "sys":
                problems.append(f"{relative}:{node.lineno}: uses sys.path")
    assert not problems, problems
