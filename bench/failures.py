"""Why a framing run failed: one reason per run that did not end centred and
framed within 4 moves, so that a change to a policy can aim at the failures
that cost the most.

The reasons, in the order they are tried (the first that holds is the run's):

- **no image**: the plant failed, nothing was saved;
- **leaf cut**: plant pixels on the frame's edge, where the plant fits the
  frame at zoom 0;
- **wrong plant**: the frame ended off this plant's centre and nearer another's;
- then, for a policy that says which pixels it took for the plant (the
  classical policy), its subject's box in the final frame against the
  plant's true box. A side more than ``BOX_SLACK`` of the true box's width
  (or height) short of the true box's side misses part of the plant; one as
  far beyond it takes in more than the plant:
  **no plant found**, **box misses part of the plant**, **box takes in
  more than the plant**, **box misses and adds**;
- **not centred**, **not framed** (its box was right, or is not known);
- **over 4 moves**: centred and framed, but it took more moves.
"""

from __future__ import annotations

from collections import Counter
from typing import Protocol

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in the frame's pixels

BOX_SLACK = 0.1  # a side this share of the true box's size off is another box, not the mask's ragged edge

NO_IMAGE, LEAF_CUT, WRONG_PLANT = "no image", "leaf cut", "wrong plant"
NOT_FOUND, MISSES, ADDS, MISSES_AND_ADDS = (
    "no plant found",
    "box misses part of the plant",
    "box takes in more than the plant",
    "box misses and adds",
)
NOT_CENTRED, NOT_FRAMED, SLOW = "not centred", "not framed", "over 4 moves"
REASONS = (NO_IMAGE, LEAF_CUT, WRONG_PLANT, NOT_FOUND, MISSES, ADDS, MISSES_AND_ADDS, NOT_CENTRED, NOT_FRAMED, SLOW)


class Judged(Protocol):
    """What a reason is read from: ``bench.photo_loop.Outcome``."""

    centred: bool
    framed: bool
    leaf_cut: bool
    fits_at_zero: bool
    wrong_subject: bool
    within_4: bool
    kind: str
    why: str


def box_difference(found: Box, truth: Box) -> str:
    """How the policy's box differs from the true one: "", ``MISSES``, ``ADDS`` or ``MISSES_AND_ADDS``."""
    slack_x, slack_y = BOX_SLACK * (truth[2] - truth[0]), BOX_SLACK * (truth[3] - truth[1])
    fx0, fy0, fx1, fy1 = found
    tx0, ty0, tx1, ty1 = truth
    misses = tx0 < fx0 - slack_x or ty0 < fy0 - slack_y or tx1 > fx1 + slack_x or ty1 > fy1 + slack_y
    adds = fx0 < tx0 - slack_x or fy0 < ty0 - slack_y or fx1 > tx1 + slack_x or fy1 > ty1 + slack_y
    return {(True, True): MISSES_AND_ADDS, (True, False): MISSES, (False, True): ADDS}.get((misses, adds), "")


def failure_reason(outcome: Judged, saved: bool, truth: Box | None = None, found: Box | None = None) -> str:
    """The run's reason (``REASONS``), or "" when it succeeded within 4 moves.
    ``truth`` and ``found``: the plant's true box and the policy's subject box
    in the final frame; ``found`` None with ``truth`` given: the policy found
    no plant; ``truth`` None: the policy's box is not known."""
    if outcome.within_4:
        return ""
    if not saved:
        return NO_IMAGE
    if outcome.leaf_cut and outcome.fits_at_zero:
        return LEAF_CUT
    if outcome.wrong_subject:
        return WRONG_PLANT
    if truth is not None:
        difference = NOT_FOUND if found is None else box_difference(found, truth)
        if difference:
            return difference
    if not outcome.centred:
        return NOT_CENTRED
    return NOT_FRAMED if not outcome.framed else SLOW


REASONS_HEADER = (
    "| policy / kind of plant | runs failed | " + " | ".join(REASONS) + " |\n" + "|---" * (len(REASONS) + 2) + "|"
)


def reason_row(label: str, outcomes: list[Judged]) -> str:
    """How many of the outcomes' failures each reason holds."""
    counts = Counter(o.why for o in outcomes if o.why)
    return f"| {label} | {sum(counts.values())} | " + " | ".join(str(counts[reason]) for reason in REASONS) + " |"


def reason_rows(name: str, outcomes: list[Judged]) -> list[str]:
    """``reason_row`` for all the outcomes, then for each kind of plant with a failure."""
    failed_kinds = sorted({o.kind for o in outcomes if o.why})
    return [reason_row(f"{name} / all", outcomes)] + [
        reason_row(f"{name} / {kind}", [o for o in outcomes if o.kind == kind]) for kind in failed_kinds
    ]
