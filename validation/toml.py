"""Reading and checking TOML files (the roster, the site config, the training presets).

Checks follow PlantCV's config checks: every problem is collected, each naming
the file, the line, the table, the key and the value, and what is allowed.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from validation.problems import ProblemList, bad_input

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.-]+)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_-]+)\s*=")
_SYNTAX_AT = re.compile(r"\(at line (\d+), column (\d+)\)")


def read_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    """Parse a TOML file; a syntax error becomes BadInput with its line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise bad_input(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise bad_input(path, f"cannot be read: {error}") from None
    return parse_toml(text, str(path)), text


def parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        found = _SYNTAX_AT.search(str(error))
        line = int(found.group(1)) if found else None
        message = _SYNTAX_AT.sub("", str(error)).strip()
        raise bad_input(source, f"TOML syntax error: {message}", line=line) from None


class KeyLines:
    """Line numbers of tables and keys in a TOML text, for error messages:
    ``table_line("plant", 2)`` is the line of the third ``[[plant]]``,
    ``key_line("plant", 2, "pan")`` the line of its ``pan =``."""

    def __init__(self, text: str):
        self._tables: dict[tuple[str, int], int] = {}
        self._keys: dict[tuple[str, int, str], int] = {}
        counts: dict[str, int] = {}
        current = ("", 0)
        for number, line in enumerate(text.splitlines(), start=1):
            header = _HEADER.match(line)
            if header:
                name = header.group(2)
                index = counts.get(name, 0) if header.group(1) == "[[" else 0
                counts[name] = index + 1
                current = (name, index)
                self._tables[current] = number
                continue
            key = _KEY.match(line)
            if key:
                self._keys.setdefault((*current, key.group(1)), number)

    def table_line(self, table: str, index: int = 0) -> int | None:
        return self._tables.get((table, index))

    def key_line(self, table: str, index: int, key: str) -> int | None:
        return self._keys.get((table, index, key)) or self.table_line(table, index)


@dataclass(frozen=True)
class Field:
    """One allowed key: its types, whether it must be present, and a check
    that returns what is wrong with a value (or None)."""

    types: tuple[type, ...]
    required: bool = False
    default: Any = None
    check: Callable[[Any], str | None] | None = None
    allowed: str = ""  # said when the type is wrong

    def problem(self, value: Any) -> str | None:
        if isinstance(value, bool) and bool not in self.types:
            return f"must be {self.allowed or _type_names(self.types)}, not a true/false value"
        if not isinstance(value, self.types):
            return f"must be {self.allowed or _type_names(self.types)}, not {type(value).__name__}"
        return self.check(value) if self.check else None


def _type_names(types: tuple[type, ...]) -> str:
    names = {
        str: "a string",
        int: "an integer",
        float: "a number",
        bool: "true or false",
        list: "a list",
        dict: "a table",
    }
    return " or ".join(names.get(t, t.__name__) for t in types)


def check_table(
    table: dict[str, Any],
    schema: dict[str, Field],
    problems: ProblemList,
    lines: KeyLines | None,
    table_name: str,
    index: int = 0,
    item: str | None = None,
) -> dict[str, Any]:
    """Check one table against its schema; return it with defaults filled in.
    ``lines`` is None for a table that is not from a TOML text (a JSON object)."""
    checked: dict[str, Any] = {}
    for key, value in table.items():
        line = lines.key_line(table_name, index, key) if lines else None
        if key not in schema:
            problems.add(
                f"unknown key in [{table_name}]; allowed: {', '.join(schema)}",
                line=line,
                item=item,
                key=key,
                value=value,
            )
            continue
        problem = schema[key].problem(value)
        if problem:
            problems.add(problem, line=line, item=item, key=key, value=value)
        else:
            checked[key] = value
    for key, field in schema.items():
        if key in table:
            continue
        if field.required:
            problems.add(
                f"missing required key {key!r} in [{table_name}]",
                line=lines.table_line(table_name, index) if lines else None,
                item=item,
                key=key,
            )
        else:
            checked[key] = field.default
    return checked


def optional(check: Callable[[Any], str | None]) -> Callable[[Any], str | None]:
    """``check`` for a value that may also be left out (None)."""
    return lambda value: None if value is None else check(value)


def matches(pattern: re.Pattern[str], what: str) -> Callable[[Any], str | None]:
    """A string the whole of which ``pattern`` matches; ``what`` says which strings those are."""
    return lambda value: None if pattern.fullmatch(value) else f"must be {what}"


def greater_than(low: float) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        return None if value > low else f"must be greater than {low:g}"

    return check


def at_least(low: float) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        return None if value >= low else f"must be at least {low:g}"

    return check


def in_range(low: float, high: float) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        return None if low <= value <= high else f"must be in {low:g}..{high:g}"

    return check


def one_of(*choices: Any) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of: {', '.join(map(str, choices))}"

    return check


def resolve(base: Path, value: str) -> Path:
    """Paths in a config file are relative to the file's own folder."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else (base.parent / path)
