"""Bad input is reported the way PlantCV checks its configs: every problem is
collected first, each naming the file, line, item, key and value and saying what
is allowed, and then all of them are raised together."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Problem:
    """One thing wrong with one input."""

    source: str  # a file path, a device, or "command line"
    message: str  # what is wrong and what is allowed
    line: int | None = None
    item: str | None = None  # e.g. the plant id
    key: str | None = None
    value: Any = None

    def __str__(self) -> str:
        """``file:line: [item] key = value: message`` with the parts known."""
        where = self.source + (f":{self.line}" if self.line is not None else "")
        what = [f"[{self.item}]"] if self.item is not None else []
        if self.key is not None:
            what.append(self.key if self.value is None else f"{self.key} = {self.value!r}")
        return f"{where}: " + (" ".join(what) + ": " if what else "") + self.message


class BadInput(Exception):
    """Raised with every problem found in one input; the CLI prints each on its
    own line and exits with code 2."""

    def __init__(self, problems: list[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


@dataclass
class ProblemList:
    """Collects problems while an input is checked; ``raise_if_any`` at the end."""

    source: str
    problems: list[Problem] = field(default_factory=list)

    def add(
        self,
        message: str,
        *,
        line: int | None = None,
        item: str | None = None,
        key: str | None = None,
        value: Any = None,
    ) -> None:
        self.problems.append(Problem(self.source, message, line, item, key, value))

    def raise_if_any(self) -> None:
        if self.problems:
            raise BadInput(self.problems)

    def __bool__(self) -> bool:
        return bool(self.problems)


def bad_input(source: str | Path, message: str, **where: Any) -> BadInput:
    """A BadInput with a single problem, for checks that cannot go on."""
    return BadInput([Problem(str(source), message, **where)])
