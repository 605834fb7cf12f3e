"""The G-code parser of the emulated GRBL: a filtered line split into words,
and the words checked into one block as gcode.c's gc_execute_line does for
the subset the emulator runs (what each block then does is the machine's)."""

from __future__ import annotations

import re
from dataclasses import dataclass

AXES = "XYZ"
NUMBER_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)")


class GcodeError(Exception):
    """A line GRBL refuses: carries the error code it answers."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def parse_words(line: str) -> list[tuple[str, float, str]]:
    """Split a filtered G-code line into (letter, value, digits) words."""
    words, i = [], 0
    while i < len(line):
        letter = line[i]
        if not ("A" <= letter <= "Z"):
            raise GcodeError(1)
        match = NUMBER_RE.match(line, i + 1)
        if not match:
            raise GcodeError(2)
        words.append((letter, float(match.group()), match.group()))
        i = match.end()
    return words


# Modal groups of the G-codes the emulator runs (gcode.h); two from one group in a block: error:21.
G_GROUPS = {
    0: "motion",
    1: "motion",
    80: "motion",
    4: "non_modal",
    10: "non_modal",
    53: "non_modal",
    92: "non_modal",
    92.1: "non_modal",
    17: "plane",
    18: "plane",
    19: "plane",
    20: "units",
    21: "units",
    90: "distance",
    91: "distance",
    94: "feed_mode",
    **{54 + i: "coordinates" for i in range(6)},
}
M_GROUPS = {5: "spindle", 8: "coolant", 9: "coolant"}
VALUE_LETTERS = frozenset("FLNPXYZ")
NON_NEGATIVE = frozenset("FNP")


@dataclass
class GcodeBlock:
    """One parsed line: the modal changes it asks for and its value words."""

    motion: int | None = None
    non_modal: float | None = None  # 4, 10, 53, 92 or 92.1
    absolute: bool | None = None
    inches: bool | None = None
    coordinate_index: int | None = None
    feed: float | None = None
    p: float | None = None
    l_word: float | None = None  # the L word (G10 L2, L20)
    axes: dict[str, float] | None = None
    spindle_or_coolant: bool = False
    coolant: bool | None = None  # M8 flood on, M9 off

    @classmethod
    def from_words(cls, words: list[tuple[str, float, str]]) -> GcodeBlock:
        block, groups, letters = cls(axes={}), set(), set()
        for letter, value, _ in words:
            if letter in "GM":
                block._command(letter, value, groups)
            else:
                if letter in letters:
                    raise GcodeError(25)
                letters.add(letter)
                block._value(letter, value)
        block._check()
        return block

    def _command(self, letter: str, value: float, groups: set[str]) -> None:
        table = G_GROUPS if letter == "G" else M_GROUPS
        code = int(value) if value.is_integer() else round(value, 1)
        if code not in table:
            raise GcodeError(20)
        if table[code] in groups:
            raise GcodeError(21)
        groups.add(table[code])
        if letter == "M":
            self.spindle_or_coolant = True
            if code in (8, 9):
                self.coolant = code == 8
        elif table[code] == "motion":
            self.motion = code
        elif table[code] == "non_modal":
            self.non_modal = code
        elif table[code] == "units":
            self.inches = code == 20
        elif table[code] == "distance":
            self.absolute = code == 90
        elif table[code] == "coordinates":
            self.coordinate_index = code - 54

    def _value(self, letter: str, value: float) -> None:
        if letter not in VALUE_LETTERS:
            raise GcodeError(20)
        if letter in NON_NEGATIVE and value < 0:
            raise GcodeError(4)
        if letter == "N" and value > 10_000_000:
            raise GcodeError(27)
        if letter in AXES:
            self.axes[letter] = value
        elif letter == "F":
            self.feed = value
        elif letter == "P":
            self.p = value
        elif letter == "L":
            self.l_word = value

    def _check(self) -> None:
        """The block-level checks of gc_execute_line that the subset needs."""
        if self.non_modal in (10, 92) and self.axes and self.motion is not None:
            raise GcodeError(24)
        if self.non_modal in (10, 92) and not self.axes:
            raise GcodeError(26)
        if self.non_modal == 10:
            if self.l_word is None or self.p is None:
                raise GcodeError(28)
            if self.l_word not in (2, 20):
                raise GcodeError(20)
            if not self.p.is_integer():
                raise GcodeError(23)
            if self.p > 6:
                raise GcodeError(29)
        if (self.p is not None and self.non_modal not in (4, 10)) or (self.l_word is not None and self.non_modal != 10):
            raise GcodeError(36)
