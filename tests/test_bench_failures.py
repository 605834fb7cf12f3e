"""Why a framing run failed (bench.failures): each reason from the outcome
flags and the two boxes, in the order they are tried."""

from __future__ import annotations

from dataclasses import dataclass

from bench.failures import (
    ADDS,
    LEAF_CUT,
    MISSES,
    MISSES_AND_ADDS,
    NO_IMAGE,
    NOT_CENTRED,
    NOT_FOUND,
    NOT_FRAMED,
    REASONS,
    SLOW,
    WRONG_PLANT,
    box_difference,
    reason_rows,
)
from bench.failures import failure_reason as reason

TRUTH = (100.0, 100.0, 300.0, 200.0)  # 200 x 100 px: the slack is 20 px across, 10 px down


@dataclass(frozen=True)
class Run:
    centred: bool = False
    framed: bool = True
    leaf_cut: bool = False
    fits_at_zero: bool = True
    wrong_subject: bool = False
    within_4: bool = False
    kind: str = "grass (side)"
    why: str = ""


def test_a_box_within_the_slack_of_the_true_one_is_the_same_box():
    assert box_difference((119.0, 91.0, 281.0, 209.0), TRUTH) == ""


def test_a_box_short_of_a_side_misses_and_one_beyond_adds():
    assert box_difference((121.0, 100.0, 300.0, 200.0), TRUTH) == MISSES  # the left side 21 px in
    assert box_difference((100.0, 100.0, 300.0, 211.0), TRUTH) == ADDS  # the bottom 11 px out
    assert box_difference((121.0, 100.0, 300.0, 211.0), TRUTH) == MISSES_AND_ADDS


def test_the_flags_come_before_the_box_and_the_box_before_the_pose():
    shifted = (150.0, 100.0, 350.0, 200.0)
    assert reason(Run(within_4=True, centred=True), True, TRUTH, shifted) == ""
    assert reason(Run(leaf_cut=True, wrong_subject=True), False, TRUTH, shifted) == NO_IMAGE
    assert reason(Run(leaf_cut=True, wrong_subject=True), True, TRUTH, shifted) == LEAF_CUT
    assert reason(Run(leaf_cut=True, fits_at_zero=False, wrong_subject=True), True, TRUTH, shifted) == WRONG_PLANT
    assert reason(Run(), True, TRUTH, shifted) == MISSES_AND_ADDS
    assert reason(Run(), True, TRUTH, None) == NOT_FOUND
    assert reason(Run(), True, TRUTH, TRUTH) == NOT_CENTRED
    assert reason(Run(), True) == NOT_CENTRED, "without the policy's box, the pose says"
    assert reason(Run(centred=True, framed=False), True, TRUTH, TRUTH) == NOT_FRAMED
    assert reason(Run(centred=True), True, TRUTH, TRUTH) == SLOW


def test_the_reasons_table_counts_each_kinds_failures():
    runs = [Run(why=LEAF_CUT), Run(why=LEAF_CUT, kind="rosette (top)"), Run(why=""), Run(why=SLOW)]
    rows = reason_rows("classical", runs)
    counts = {reason: {LEAF_CUT: 2, SLOW: 1}.get(reason, 0) for reason in REASONS}
    assert rows[0] == "| classical / all | 3 | " + " | ".join(str(counts[reason]) for reason in REASONS) + " |"
    by_kind = [row.split(" | ")[:2] for row in rows[1:]]
    assert by_kind == [["| classical / grass (side)", "2"], ["| classical / rosette (top)", "1"]]
