"""The test tree's own rules (issue #19): tests mirror the package tree, helpers come from
tests/support/ only, and nothing edits sys.path."""

from __future__ import annotations

import re
from pathlib import Path

from tests.support.paths import REPO_ROOT

TESTS = REPO_ROOT / "tests"
#: Folders of tests that are not one package's: whole-stack runs and the shared helpers.
OWN_FOLDERS = {"system", "support"}
#: An import statement, also an indented one: `from MODULE import NAMES` or `import MODULES`.
SYS_PATH_EDIT = re.compile(r"\bsys\.path\s*(?:\.\w+\(|\[|\+?=)")
IMPORT = re.compile(r"^\s*(?:from\s+([\w.]+)\s+import\s+(.*)|import\s+([\w., ]+))")


def _modules() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if "__pycache__" not in p.parts)


def _names_a_test_module(from_module: str | None, names: str | None, modules: str | None) -> bool:
    """True for an import of a test module, or of anything under tests/ but tests.support."""
    if from_module is None:
        candidates = [m.strip().split(" ")[0] for m in (modules or "").split(",")]
    elif from_module == "tests" or from_module.startswith("tests."):
        # `from tests import test_x` / `from tests.rsi import test_x` name the module in NAMES
        candidates = [from_module] + [f"{from_module}.{n.strip()}" for n in (names or "").strip("()").split(",")]
    else:
        candidates = [from_module]
    for module in candidates:
        parts = module.split(".")
        if any(part.startswith("test_") for part in parts):
            return True
        if parts[0] == "tests" and len(parts) > 1 and parts[1] != "support":
            return True
    return False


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
        for number, line in enumerate(path.read_text().splitlines(), 1):
            imported = IMPORT.match(line)
            if imported and _names_a_test_module(*imported.groups()):
                problems.append(f"{relative}:{number}: {line.strip()}")
            if SYS_PATH_EDIT.search(line):
                problems.append(f"{relative}:{number}: uses sys.path")
    assert not problems, problems
