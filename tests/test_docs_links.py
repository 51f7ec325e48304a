"""The documents point only into the repository (issue #16): every relative link, every backticked
path and every `.md` name in README.md, docs/ and deploy/ resolves to a file of this tree.

External http(s) links are allowed (public sources are cited by URL); paths on the installed
IPC (/etc, /var/lib, ...) are allowed; paths the tools write (bench/results/, out/) are allowed
because `make bench` / `make fuzz` create them. Anything else outside the tree, such as the
notes of the machine the project was built on, is an error.
"""

from __future__ import annotations

import re
from pathlib import Path

from tests.support.paths import REPO_ROOT

DOCUMENTS = sorted([REPO_ROOT / "README.md", *(REPO_ROOT / "docs").glob("*.md"), *(REPO_ROOT / "deploy").rglob("*.md")])
#: `[text](target)` and `![alt](target "title")`.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
EXTERNAL_LINK = re.compile(r"\[[^\]]*\]\(\s*https?://[^)]*\)")
CODE_SPAN = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^(```|~~~)")
#: A path to a file: at least one '/', ending in an extension; no glob or placeholder characters.
FILE_PATH = re.compile(r"^[\w.\-/]*/[\w.\-]+\.[A-Za-z0-9]{1,8}$")
#: An absolute path of two or more parts (`/dev/shm`, not an HTTP path like `/metrics`).
ABSOLUTE_PATH = re.compile(r"^/[\w.\-]+/[\w.\-/*]*$")
#: A bare document name in running text or a code span ("see rsi.md").
MD_NAME = re.compile(r"(?<![\w/.\-])([\w\-]+\.md)\b")
#: Absolute paths that name the installed IPC or a scratch directory, not this machine's files.
SYSTEM_PREFIXES = ("/etc/", "/var/", "/opt/", "/usr/", "/dev/", "/run/", "/sys/", "/proc/", "/lib/", "/tmp/")
#: Written by the tools, not tracked: `make bench` (bench/results/), `make fuzz` and `make demo` (out/).
GENERATED_PREFIXES = ("bench/results/", "out/")
#: Markdown files the tools write: `hilgw campaign report` and `hilgw sim experiment` (table.md).
GENERATED_MD_NAMES = {"table.md"}
REPO_MD_NAMES = {path.name for path in REPO_ROOT.rglob("*.md") if ".venv" not in path.parts} | GENERATED_MD_NAMES


def _prose_and_spans(text: str) -> tuple[list[tuple[int, str]], list[tuple[int, str]]]:
    """(line number, line) outside code fences, and (line number, code span text) in them."""
    lines, spans = [], []
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if fenced:
            continue
        lines.append((number, line))
        # the text of a link to a public source may name that source's own paths
        local = EXTERNAL_LINK.sub("", line)
        spans += [(number, m.group(1).strip()) for m in CODE_SPAN.finditer(local)]
    return lines, spans


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    lines, _ = _prose_and_spans(path.read_text())
    return {_anchor(line.lstrip("#")) for _, line in lines if line.startswith("#")}


def _resolves(document: Path, target: str) -> bool:
    """A relative path is taken from the document's folder, then from the repository root."""
    for base in (document.parent, REPO_ROOT):
        candidate = (base / target).resolve()
        if candidate.is_relative_to(REPO_ROOT) and candidate.exists():
            return True
    return False


def _path_problem(document: Path, target: str) -> str | None:
    if target.startswith("/"):
        return None if target.startswith(SYSTEM_PREFIXES) else "an absolute path outside the repository"
    if target.startswith("shared/") or "/shared/" in target:
        return "the build machine's shared notes: state the fact here or cite its public source by URL"
    if target.startswith(GENERATED_PREFIXES) or _resolves(document, target):
        return None
    return "no such file in the repository"


def test_every_relative_link_resolves_inside_the_repository() -> None:
    problems = []
    for document in DOCUMENTS:
        lines, _ = _prose_and_spans(document.read_text())
        for number, line in lines:
            for match in LINK.finditer(line):
                target = match.group(1)
                if re.match(r"^(https?|mailto):", target):
                    continue
                file_part, _, anchor = target.partition("#")
                linked = document if not file_part else (document.parent / file_part).resolve()
                where = f"{document.relative_to(REPO_ROOT)}:{number}: ({target})"
                if file_part and not (linked.is_relative_to(REPO_ROOT) and linked.exists()):
                    problems.append(f"{where}: no such file in the repository")
                elif anchor and linked.suffix == ".md" and anchor not in _anchors(linked):
                    problems.append(f"{where}: no heading with anchor #{anchor}")
    assert not problems, "\n".join(problems)


def test_every_backticked_file_path_is_in_the_repository() -> None:
    problems = []
    for document in DOCUMENTS:
        _, spans = _prose_and_spans(document.read_text())
        for number, span in spans:
            target = span.rstrip(".,:;")
            if not (FILE_PATH.match(target) or ABSOLUTE_PATH.match(target)):
                continue
            problem = _path_problem(document, target)
            if problem:
                problems.append(f"{document.relative_to(REPO_ROOT)}:{number}: `{span}`: {problem}")
    assert not problems, "\n".join(problems)


def test_every_named_document_is_one_of_the_repository() -> None:
    problems = []
    for document in DOCUMENTS:
        for number, line in enumerate(document.read_text().splitlines(), 1):
            if "://" in line:
                line = re.sub(r"https?://\S+", "", line)
            for name in MD_NAME.findall(line):
                if name not in REPO_MD_NAMES:
                    problems.append(
                        f"{document.relative_to(REPO_ROOT)}:{number}: {name}: not a document of the repository"
                    )
    assert not problems, "\n".join(problems)


def test_the_checks_catch_what_they_are_for() -> None:
    document = REPO_ROOT / "docs" / "trace.md"
    assert _path_problem(document, "gateway/trace/plot.py") is None
    assert _path_problem(document, "img/demo-trace.png") is None  # relative to docs/
    assert _path_problem(document, "tests/test_trace_tools.py") == "no such file in the repository"
    assert _path_problem(document, "/work/shared/reference/rsi.md") == "an absolute path outside the repository"
    assert "shared notes" in (_path_problem(document, "shared/reference/rsi.md") or "")
    assert (
        _anchor("8 Sampling campaign: fit and validate the model") == "8-sampling-campaign-fit-and-validate-the-model"
    )
    assert LINK.findall('see [the fig](img/a.png "Fig. 4") and ![x](../README.md)') == ["img/a.png", "../README.md"]
    assert ABSOLUTE_PATH.match("/work/notes/x") and not ABSOLUTE_PATH.match("/metrics")
    assert MD_NAME.findall("as rsi.md says, see docs/trace.md") == ["rsi.md"]
