"""Each plant's outcome in a framing benchmark, as a CSV file, and the runs
whose outcome changed between two such files.

    python -m bench.photo_loop --plants train --policies classical --outcomes before.csv
    # ... change the policy ...
    python -m bench.photo_loop --plants train --policies classical --outcomes after.csv --against before.csv

A row is one plant on one night of one world: its policy, its run
(``<world seed>-d<day>-<plant>``, the name ``--pictures`` gives its final
frame), how its final frame measured up, what the plant is (its
``kind``: a photo plant's source and view) and, for a run that failed, why
(``why``: ``bench.failures``). ``--against`` then lists every
run whose outcome differs from the older file's, so a change of a few points
can be traced to the plants it framed and lost, and their pictures looked at.
The file opens as it is in pandas (``pd.read_csv``): the flags are True/False.

A plant placed in one world is much the same plant on every night, so its
nights are not independent trials: the intervals here resample whole
placements (``<world seed>-<plant>``), not runs. With the default benchmark's
24 placements a share's 95 % interval is about ±17 points wide, and a change
of one placement (three nights) is 4 points: within the noise.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

FIELDS = (
    "policy",
    "run",
    "centred",
    "framed",
    "success",
    "within_4",
    "leaf_cut",
    "fits_at_zero",
    "wrong_subject",
    "moves",
)
COMPARED = FIELDS[2:]
KIND = "kind"  # what the plant is (bench.photo_loop.plant_kind): written, but older files may lack it
WHY = "why"  # a failed run's reason (bench.failures): written, but older files may lack it

Key = tuple[str, str]  # (policy, run)
DRAWS = 4000  # bootstrap resamples: the interval's ends move by under a point between seeds


class OutcomesFileError(ValueError):
    """An outcomes file that cannot be compared against: the message names the file and what is wrong."""


def to_csv(rows: list[dict[str, object]]) -> str:
    """The rows (each with every one of ``FIELDS``, and ``KIND`` and ``WHY`` where known) as CSV text with a header."""
    text = io.StringIO()
    writer = csv.DictWriter(text, (*FIELDS, KIND, WHY), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def read_outcomes(path: Path) -> dict[Key, dict[str, str]]:
    """Every row of an outcomes file, by (policy, run). Raises
    ``OutcomesFileError`` naming the file, and the line or column, when it is
    missing, lacks a column, or holds a run twice."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise OutcomesFileError(f"{path}: cannot read it ({error.strerror or error})") from error
    reader = csv.DictReader(io.StringIO(text))
    missing = [name for name in FIELDS if name not in (reader.fieldnames or [])]
    if missing:
        raise OutcomesFileError(
            f"{path}: no column {', '.join(missing)}; an outcomes file has the columns {', '.join(FIELDS)}"
        )
    rows: dict[Key, dict[str, str]] = {}
    for line, row in enumerate(reader, start=2):
        key = (row["policy"], row["run"])
        if key in rows:
            raise OutcomesFileError(f"{path}, line {line}: run {row['run']} of policy {row['policy']} is there twice")
        rows[key] = row
    return rows


def changes(before: dict[Key, dict[str, str]], after: dict[Key, dict[str, str]]) -> list[str]:
    """A line for each run both files hold whose outcome differs (what
    changed, old → new), in the newer file's order; then how many runs only
    one of them holds."""
    lines = []
    for key, new in after.items():
        old = before.get(key)
        moved = [f"{name} {old[name]} → {new[name]}" for name in COMPARED if old and old[name] != new[name]]
        if moved:
            lines.append(f"{key[0]} {key[1]}: {', '.join(moved)}")
    only_new = sum(key not in before for key in after)
    only_old = sum(key not in after for key in before)
    if only_new:
        lines.append(f"{only_new} run(s) not in the older file")
    if only_old:
        lines.append(f"{only_old} run(s) of the older file not run this time")
    return lines


def placement(run: str) -> str:
    """The plant placement a run belongs to: ``"<world seed>-d<day>-<plant>"``
    → ``"<world seed>-<plant>"`` (one world places a plant once, for every night)."""
    seed, _, rest = run.partition("-d")
    _, _, plant = rest.partition("-")
    return f"{seed}-{plant}"


def interval(runs: Iterable[tuple[str, float]], confidence: float = 0.95) -> tuple[float, float]:
    """A bootstrap interval for the mean of per-run values ``(run, value)``,
    resampling placements with replacement (each keeps all its nights): a flag
    gives a share, a new-minus-old difference of flags a change in it."""
    sums: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    for run, value in runs:
        sums[placement(run)] += value
        counts[placement(run)] += 1
    if not counts:
        return (float("nan"), float("nan"))
    total, number = np.array(list(sums.values())), np.array([counts[key] for key in sums])
    picks = np.random.default_rng(0).integers(0, len(total), size=(DRAWS, len(total)))
    means = total[picks].sum(axis=1) / number[picks].sum(axis=1)
    tail = (1 - confidence) / 2 * 100
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


def change_in(name: str, before: dict[Key, dict[str, str]], after: dict[Key, dict[str, str]], policy: str) -> str:
    """The change in one flag's share (e.g. ``within_4``) from the older file
    to the newer over the runs of ``policy`` both hold, with its 95 % interval
    paired by placement: ``"+4 points (95 % interval -3 to +11; 72 runs, 24 placements)"``."""
    runs = [
        (run, float(after[(who, run)][name] == "True") - float(old[name] == "True"))
        for (who, run), old in before.items()
        if who == policy and (who, run) in after
    ]
    low, high = interval(runs)
    mean = sum(value for _, value in runs) / max(len(runs), 1)
    places = len({placement(run) for run, _ in runs})
    return (
        f"{mean * 100:+.0f} points (95 % interval {low * 100:+.0f} to {high * 100:+.0f}; "
        f"{len(runs)} runs, {places} placements)"
    )
