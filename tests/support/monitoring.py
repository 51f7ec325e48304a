"""Reading the monitoring files of deploy/monitoring in tests: a strict YAML subset and PromQL metric names.

The venv has no YAML library (and the project adds none for tests), so `load_yaml_subset` reads the
block-style subset the rule and provisioning files use: mappings, sequences of mappings, plain,
quoted and folded (`>-`) scalars, comments. Anything else is an error naming the line, so a file
that drifts out of the subset fails its test instead of being misread.
"""

from __future__ import annotations

import json
import re
import socket
from typing import Any

_KEY = re.compile(r"^([A-Za-z_][\w.-]*):(?: (.*))?$")
_BLOCK_SCALARS = (">-", ">", "|-", "|")


class YamlSubsetError(ValueError):
    pass


def load_yaml_subset(text: str) -> Any:
    """The document of `text`, in the block-style subset described in the module docstring."""
    lines = text.splitlines()
    value, end = _Parser(lines).block(0, 0)
    if end != len(lines) and _next_content(lines, end) is not None:
        raise YamlSubsetError(f"line {end + 1}: unexpected indentation: {lines[end]!r}")
    return value


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def _is_content(line: str) -> bool:
    stripped = line.strip()
    return bool(stripped) and not stripped.startswith("#")


def _next_content(lines: list[str], start: int) -> int | None:
    for index in range(start, len(lines)):
        if "\t" in lines[index][: _indent(lines[index]) + 1]:
            raise YamlSubsetError(f"line {index + 1}: tab in indentation")
        if _is_content(lines[index]):
            return index
    return None


def _scalar(text: str, line_number: int) -> str:
    text = text.strip()
    if text.startswith('"'):
        if not text.endswith('"') or len(text) < 2:
            raise YamlSubsetError(f"line {line_number}: unterminated double-quoted scalar {text!r}")
        return json.loads(text)
    if text.startswith("'"):
        if not text.endswith("'") or len(text) < 2:
            raise YamlSubsetError(f"line {line_number}: unterminated single-quoted scalar {text!r}")
        return text[1:-1].replace("''", "'")
    text = re.split(r"\s#", text, maxsplit=1)[0].rstrip()
    if not text or text[0] in "{[&*!|>%@`" or ": " in text:
        raise YamlSubsetError(f"line {line_number}: outside the subset (flow, anchor, tag or nested key): {text!r}")
    return text


class _Parser:
    def __init__(self, lines: list[str]) -> None:
        self.lines = lines

    def block(self, start: int, indent: int) -> tuple[Any, int]:
        first = _next_content(self.lines, start)
        if first is None or _indent(self.lines[first]) < indent:
            raise YamlSubsetError(f"line {start + 1}: a value was expected")
        indent = _indent(self.lines[first])
        if self.lines[first].lstrip().startswith("- "):
            return self.sequence(first, indent)
        return self.mapping(first, indent, self.lines[first])

    def sequence(self, start: int, indent: int) -> tuple[list[Any], int]:
        items: list[Any] = []
        index: int | None = start
        while index is not None and _indent(self.lines[index]) == indent:
            line = self.lines[index]
            if not line.lstrip().startswith("- "):
                break
            # "- key: value" is a mapping whose keys sit two columns further in.
            value, end = self.mapping(index, indent + 2, " " * (indent + 2) + line.lstrip()[2:])
            items.append(value)
            index = _next_content(self.lines, end)
        return items, index if index is not None else len(self.lines)

    def mapping(self, start: int, indent: int, first_line: str) -> tuple[dict[str, Any], int]:
        result: dict[str, Any] = {}
        index: int | None = start
        line = first_line
        while index is not None:
            if _indent(line) != indent or line.lstrip().startswith("- "):
                break
            match = _KEY.match(line.strip())
            if match is None:
                raise YamlSubsetError(f"line {index + 1}: not a 'key: value' line: {line!r}")
            key, rest = match.group(1), (match.group(2) or "").strip()
            if key in result:
                raise YamlSubsetError(f"line {index + 1}: duplicate key {key!r}")
            if rest in _BLOCK_SCALARS:
                result[key], end = self.block_scalar(index + 1, indent, rest)
            elif rest == "" or rest.startswith("#"):
                result[key], end = self.block(index + 1, indent + 1)
            else:
                result[key], end = _scalar(rest, index + 1), index + 1
            index = _next_content(self.lines, end)
            if index is not None:
                line = self.lines[index]
                if _indent(line) < indent:
                    break
        return result, index if index is not None else len(self.lines)

    def block_scalar(self, start: int, indent: int, style: str) -> tuple[str, int]:
        body: list[str] = []
        index = start
        while index < len(self.lines) and (not self.lines[index].strip() or _indent(self.lines[index]) > indent):
            body.append(self.lines[index].strip())
            index += 1
        while body and not body[-1]:
            body.pop()
        if not body:
            raise YamlSubsetError(f"line {start}: empty block scalar")
        if style.startswith(">"):  # folded: lines join with spaces, blank lines become newlines
            text = "\n".join(" ".join(part.split("\n")) for part in "\n".join(body).split("\n\n"))
        else:
            text = "\n".join(body)
        return (text if style.endswith("-") else text + "\n"), index


#: PromQL words that are not metric names (aggregations and functions are told by their "(").
_PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "and", "or", "unless", "bool"}
_PROMQL_KEYWORDS |= {"offset", "inf", "nan"}


def promql_metric_names(expr: str) -> set[str]:
    """The metric (series) names an expression selects: every identifier that is not a function, an
    aggregation, a keyword, a label name in a matcher or grouping, a duration or a Grafana variable."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'', '""', expr)  # string literals
    text = re.sub(r"\$\{?\w+\}?", "1", text)  # Grafana variables ($__rate_interval, ${instance})
    text = re.sub(r"\{[^{}]*\}", "", text)  # label matchers
    text = re.sub(r"\[[^\[\]]*\]", "", text)  # range and subquery selectors
    text = re.sub(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^()]*\)", " ", text)
    text = re.sub(r"(?<![\w:])\d+(?:\.\d+)?(?:e[+-]?\d+)?", " ", text, flags=re.IGNORECASE)  # numbers
    names = set()
    for match in re.finditer(r"[A-Za-z_:][\w:]*", text):
        name = match.group(0)
        followed_by_call = re.match(r"\s*\(", text[match.end() :]) is not None
        if not followed_by_call and name.lower() not in _PROMQL_KEYWORDS:
            names.add(name)
    return names


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the kernel's choice)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]
