"""Closed-loop framing on real plant photographs (the simulator's photo world).

    python -m bench.photo_loop [--world photo|procedural] [--plants test|train] [--policies classical learned]
                               [--seeds 101 102 103] [--days 0 7 14] [--size 1280x720] [--views 6]
                               [--pictures DIR] [--outcomes NEW.csv] [--against OLD.csv]

Runs whole nights of the roster (its plants at the roster's spacing, so
neighbours are in view) on a world built from the test-only plant sources by
default, at a camera size other than the one the policies were trained at,
and judges where each policy left the camera against the world's exact truth:

- centred: |dx| and |dy| at most 0.05 (normalised);
- framed: the whole plant inside the frame with a margin of at least 3 % of
  the frame on every side, and its box filling 40–80 % of the frame's limiting
  dimension, or the zoom at the end of its range (at 0 and still over 80 %,
  at the top level and still under 40 %);
- leaf cut: plant pixels on the frame's edge, counted over the plants that fit
  the frame (with the margin) at zoom 0, where a cut is never necessary;
- wrong subject: the frame ended off this plant's centre and nearer another's;
- moves: the policy's moves for that plant.

The same table follows by kind of plant (a photo plant's source and view, a
procedural plant's species): where a policy fails. It also prints
single-frame direction accuracy (model = pan or tilt direction right, X =
pan, Y = tilt, against the truth through the dead-bands) on random views
around each plant. Output: Markdown tables (docs/real-plants.md).
``--outcomes`` also writes each plant's outcome to a CSV file, and
``--against`` an older one lists the runs whose outcome changed
(``bench.outcomes``): what a change to a policy won and lost, plant by plant.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench import outcomes as outcome_files
from bench.closed_loop import run_nights, with_seed
from bench.failures import REASONS_HEADER, Box, failure_reason, reason_rows
from rig import zoom
from rig.files import atomic_write_text
from rig.sim.photo_plants import PhotoPlant
from rig.sim.world import Placed, View, World
from scheduler.night import PlantResult
from scheduler.rigs import sim_world
from scheduler.roster import Roster, load_roster
from scheduler.site import Site, load_site
from selfcam_jax.action import DeadBands
from selfcam_jax.classical import ClassicalPolicy, SubjectPixels, region_box, subject_pixels
from selfcam_jax.policy import Policy, load_policy

CENTRED_WITHIN = 0.05
MARGIN = 0.03
FILL_RANGE = (0.4, 0.8)
WRONG_SUBJECT_WITHIN = 0.15  # ended this near (normalised) another plant's centre, and nearer than its own


@dataclass(frozen=True)
class Outcome:
    """How one plant's final frame measures up."""

    centred: bool
    framed: bool
    leaf_cut: bool
    fits_at_zero: bool
    wrong_subject: bool
    moves: int
    run: str = ""  # which: "<world seed>-d<day>-<plant>", as its picture is named
    kind: str = ""  # what the plant is (``plant_kind``)
    why: str = ""  # a failed run's reason (``bench.failures``); "" when it succeeded within 4 moves

    @property
    def success(self) -> bool:
        return self.centred and self.framed

    @property
    def within_4(self) -> bool:
        return self.success and self.moves <= 4


def box_fill(bbox: tuple[float, float, float, float], width: int, height: int) -> float:
    """The share of the frame's limiting dimension the box fills."""
    x0, y0, x1, y1 = bbox
    return max((x1 - x0) / width, (y1 - y0) / height)


def is_framed(bbox: tuple[float, float, float, float], width: int, height: int, level: int) -> bool:
    x0, y0, x1, y1 = bbox
    inside = (
        x0 >= MARGIN * width and y0 >= MARGIN * height and x1 <= (1 - MARGIN) * width and y1 <= (1 - MARGIN) * height
    )
    fill = box_fill(bbox, width, height)
    at_range_end = (level == zoom.Z_MAX and fill < FILL_RANGE[0]) or (level == 0 and fill > FILL_RANGE[1])
    return inside and (FILL_RANGE[0] <= fill <= FILL_RANGE[1] or at_range_end)


def touches_edge(mask: np.ndarray) -> bool:
    """Plant pixels on the frame's edge: the saved image cuts the plant."""
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def fits_at_zero(extent: tuple[float, float], level: int) -> bool:
    """Whether the plant, seen at zoom 0, fits inside the frame's margins."""
    keep = zoom.window_fraction(level)
    return max(extent[0] * keep, extent[1] * keep) <= 1 - 2 * MARGIN


def is_wrong_subject(offsets: dict[str, tuple[float, float]], plant_id: str) -> bool:
    """``offsets``: every plant's (dx, dy) in the final frame."""
    own = float(np.hypot(*offsets[plant_id]))
    if max(abs(v) for v in offsets[plant_id]) <= CENTRED_WITHIN:
        return False  # centred on its own plant, however near a neighbour's centre is
    return any(
        float(np.hypot(*d)) < min(own, WRONG_SUBJECT_WITHIN) for other, d in offsets.items() if other != plant_id
    )


def plant_kind(placed: Placed) -> str:
    """What a plant is, for the rows by kind: a photo plant's source and
    view, or a procedural plant's species ("photo": an Arabidopsis photo of
    its growth stage, not a drawing)."""
    if isinstance(placed.thing, PhotoPlant):
        return f"{placed.thing.asset.source} ({placed.thing.view})"
    return f"procedural {placed.thing.species}"


def judge(world: World, view: View, day: int, plant_id: str, moves: int) -> Outcome:
    truth = world.truth(view, day, plant_id)
    plants = [p.id for p in world.subjects() if p.is_plant]
    offsets = {other: (t.dx, t.dy) for other in plants for t in [world.truth(view, day, other)]}
    return Outcome(
        centred=abs(truth.dx) <= CENTRED_WITHIN and abs(truth.dy) <= CENTRED_WITHIN,
        framed=is_framed(truth.bbox_px, view.width, view.height, view.zoom),
        leaf_cut=touches_edge(world.saliency_mask(view, day, [plant_id])),
        fits_at_zero=fits_at_zero(truth.extent, view.zoom),
        wrong_subject=is_wrong_subject(offsets, plant_id),
        moves=moves,
    )


def closed_loop(
    site: Site, roster: Roster, policy, days: list[int], max_steps: int, pictures: Path | None = None
) -> list[Outcome]:
    """Every plant of every night, judged, with each failure's reason; with
    ``pictures``, each failure's final frame is written there with the
    plant's true box drawn in red (and, for the classical policy, what it saw
    in that frame: ``policy_view``)."""
    world = sim_world(site, roster)
    width, height = site.camera.width, site.camera.height
    kinds = {placed.id: plant_kind(placed) for placed in world.subjects() if placed.is_plant}
    outcomes = []
    for day in days:
        for result in run_nights(site, roster, policy, [day], max_steps):
            run = f"{site.sim.seed}-d{day}-{result.plant.id}"
            judged = judge_result(world, result, day, width, height)
            outcome = dataclasses.replace(judged, run=run, kind=kinds[result.plant.id])
            if not outcome.within_4:
                final = final_view(world, result, day, (width, height), policy)
                outcome = dataclasses.replace(outcome, why=_why(world, day, result.plant.id, outcome, final))
                if pictures and final:
                    _picture(world, day, result.plant.id, final, pictures / f"{run}.jpg")
            outcomes.append(outcome)
    return outcomes


@dataclass(frozen=True)
class FinalView:
    """A failed run's final view, rendered again without the sensor's noise
    (a fresh draw would shift the noise of every later frame), and for the
    classical policy what it finds there; both the reason and the picture
    are read from it."""

    view: View
    frame: np.ndarray
    pixels: SubjectPixels | None  # None: the policy does not say which pixels it took for the plant


def final_view(world: World, result: PlantResult, day: int, size: tuple[int, int], policy: Policy) -> FinalView | None:
    """The view the run ended on; None when the plant failed and nothing was saved."""
    if result.pose is None:
        return None
    view = View(result.pose.pan, result.pose.tilt, result.pose.zoom, *size)
    frame = world.render(view, day)
    if not isinstance(policy, ClassicalPolicy):
        return FinalView(view, frame, None)
    return FinalView(view, frame, subject_pixels(frame, policy.config, policy.pixels, view.zoom))


def _why(world: World, day: int, plant_id: str, outcome: Outcome, final: FinalView | None) -> str:
    """A failed run's reason (``bench.failures``); for the classical policy
    from the subject's box it finds in the final view."""
    if final is None:
        return failure_reason(outcome, saved=False)
    if final.pixels is None:
        return failure_reason(outcome, saved=True)
    truth = world.truth(final.view, day, plant_id).bbox_px
    return failure_reason(outcome, True, truth, subject_box(final.pixels, final.view.width))


def _picture(world: World, day: int, plant_id: str, final: FinalView, path: Path) -> None:
    frame = final.frame if final.pixels is None else drawn_over(final.frame, final.pixels)
    x0, y0, x1, y1 = (int(round(v)) for v in world.truth(final.view, day, plant_id).bbox_px)
    cv2.rectangle(frame, (x0, y0), (x1, y1), (0, 0, 255), 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    width, height = final.view.width, final.view.height
    cv2.imwrite(
        str(path),
        cv2.resize(frame, (width // 2, height // 2), interpolation=cv2.INTER_AREA),
        [cv2.IMWRITE_JPEG_QUALITY, 80],
    )


def subject_box(pixels: SubjectPixels, width: int) -> Box | None:
    """The classical policy's subject box in the pixels of a frame ``width`` across; None: no subject."""
    if pixels.region is None:
        return None
    scale = width / pixels.mask.shape[1]
    x0, y0, x1, y1 = region_box(pixels.region)
    return x0 * scale, y0 * scale, x1 * scale, y1 * scale


def policy_view(frame: np.ndarray, policy: ClassicalPolicy, zoom_level: int = 0) -> np.ndarray:
    """A copy of the frame with what the classical policy makes of it: the
    outline of its plant mask in yellow and its subject's box in green. Beside
    the true box it tells a mask that missed leaves from a wrong choice of plant."""
    return drawn_over(frame, subject_pixels(frame, policy.config, policy.pixels, zoom_level))


def drawn_over(frame: np.ndarray, pixels: SubjectPixels) -> np.ndarray:
    """A copy of the frame with ``pixels`` drawn over it, as ``policy_view`` draws them."""
    scale = frame.shape[1] / pixels.mask.shape[1]
    drawn = frame.copy()
    outlines, _ = cv2.findContours(pixels.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(drawn, [(outline * scale).astype(np.int32) for outline in outlines], -1, (0, 255, 255), 1)
    box = subject_box(pixels, frame.shape[1])
    if box is not None:
        x0, y0, x1, y1 = (round(v) for v in box)
        cv2.rectangle(drawn, (x0, y0), (x1, y1), (0, 255, 0), 2)
    return drawn


def judge_result(world: World, result: PlantResult, day: int, width: int, height: int) -> Outcome:
    if result.pose is None:  # the plant failed: nothing saved counts as nothing framed
        return Outcome(False, False, False, True, False, result.steps)
    view = View(result.pose.pan, result.pose.tilt, result.pose.zoom, width, height)
    return judge(world, view, day, result.plant.id, result.steps)


def single_frame(site: Site, roster: Roster, policy, day: int, views: int, seed: int) -> np.ndarray:
    """Per random view around each plant: whether the policy's pan and tilt
    directions match the truth's (rows: pan right, tilt right)."""
    bands, right = DeadBands(), []
    for world, plant_id, view, frame in rendered_views(site, roster, day, views, seed):
        truth = world.truth(view, day, plant_id)
        action = policy(frame, view.zoom)
        right.append(
            (
                action.pan_dir == bands.direction(truth.dx, bands.x),
                action.tilt_dir == bands.direction(truth.dy, bands.y),
            )
        )
    return np.array(right, bool).T


def rendered_views(
    site: Site, roster: Roster, day: int, views: int, seed: int
) -> Iterator[tuple[World, str, View, np.ndarray]]:
    """(world, plant id, view, frame) of random views around each roster
    plant's centring pose (±3° pan, ±2° tilt, zoom 0–8), drawn and rendered
    from one ``seed``: every single-frame benchmark sees the same frames."""
    world = sim_world(site, roster)
    rng = np.random.default_rng(seed)
    size = (site.camera.width, site.camera.height)
    for plant in roster.enabled:
        pan0, tilt0 = world.centring_pose(plant.id, day)
        for _ in range(views):
            view = View(pan0 + rng.uniform(-3, 3), tilt0 + rng.uniform(-2, 2), int(rng.integers(0, 9)), *size)
            yield world, plant.id, view, world.render(view, day, rng)


def bench_site(site: Site, world: str, plants: str, size: tuple[int, int], seed: int) -> Site:
    """The site with another camera size (the same lens: focal length in
    proportion), the chosen world and plant sources, and the seed."""
    width, height = size
    scale = width / site.camera.width
    sim = dataclasses.replace(site.sim, world=world, plant_sources=plants, focal_px=site.sim.focal_px * scale)
    camera = dataclasses.replace(site.camera, width=width, height=height)
    return with_seed(dataclasses.replace(site, sim=sim, camera=camera), seed)


def share(outcomes: list[Outcome], test) -> float:
    return sum(map(test, outcomes)) / max(len(outcomes), 1)


LOOP_HEADER = (
    "| policy / world | plants | centred | framed | both | both within 4 moves | leaf cut (fits at zoom 0) "
    "| wrong subject | median moves |\n|---|---|---|---|---|---|---|---|---|"
)
FRAME_HEADER = "| policy / world | frames | model | X | Y |\n|---|---|---|---|---|"


def loop_row(label: str, outcomes: list[Outcome]) -> str:
    fitting = [o for o in outcomes if o.fits_at_zero]
    return (
        f"| {label} | {len(outcomes)} | {share(outcomes, lambda o: o.centred):.0%} | "
        f"{share(outcomes, lambda o: o.framed):.0%} | {share(outcomes, lambda o: o.success):.0%} | "
        f"{share(outcomes, lambda o: o.within_4):.0%} | "
        f"{share(fitting, lambda o: o.leaf_cut):.0%} of {len(fitting)} | "
        f"{share(outcomes, lambda o: o.wrong_subject):.0%} | {statistics.median(o.moves for o in outcomes):g} |"
    )


def kind_rows(name: str, outcomes: list[Outcome]) -> list[str]:
    """``loop_row`` for each kind of plant among the outcomes: where a policy fails."""
    kinds = sorted({o.kind for o in outcomes})
    return [loop_row(f"{name} / {kind}", [o for o in outcomes if o.kind == kind]) for kind in kinds]


def spread_line(name: str, outcomes: list[Outcome]) -> str:
    """The within-4-moves share with its 95 % interval over plant placements
    (``bench.outcomes.interval``): how far the row could move by chance."""
    low, high = outcome_files.interval((o.run, float(o.within_4)) for o in outcomes)
    places = len({outcome_files.placement(o.run) for o in outcomes})
    return (
        f"- {name}: both within 4 moves {share(outcomes, lambda o: o.within_4):.0%}, "
        f"95 % interval {low:.0%}–{high:.0%} over {places} plant placements"
    )


def frame_row(label: str, right: np.ndarray) -> str:
    pan, tilt = right
    return f"| {label} | {pan.size} | {np.mean(pan | tilt):.0%} | {np.mean(pan):.0%} | {np.mean(tilt):.0%} |"


def camera_size(text: str) -> tuple[int, int]:
    """``--size``: "WIDTHxHEIGHT" in pixels, both at least 16."""
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit() and int(width) >= 16 and int(height) >= 16):
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT in pixels (e.g. 1280x720), both at least 16")
    return int(width), int(height)


def outcome_row(policy: str, outcome: Outcome) -> dict[str, object]:
    """One row of an outcomes file (``bench.outcomes``)."""
    flags = {name: getattr(outcome, name) for name in outcome_files.COMPARED}
    about = {outcome_files.KIND: outcome.kind, outcome_files.WHY: outcome.why}
    return {"policy": policy, "run": outcome.run, **flags, **about}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument("--world", choices=("photo", "procedural"), default="photo")
    parser.add_argument(
        "--plants",
        choices=("test", "train"),
        default="test",
        help="the photo world's plant sources: the test-only ones (default) or the training ones",
    )
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["classical", "learned"],
        help='"classical", "classical-pixels" (the same, finding plant pixels with the fitted classifier), '
        '"learned" or a checkpoint folder',
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[101, 102, 103])
    parser.add_argument("--days", nargs="+", type=int, default=[0, 7, 14])
    parser.add_argument("--size", type=camera_size, default="1280x720", help="camera width x height, e.g. 1280x720")
    parser.add_argument("--views", type=int, default=6, help="single-frame views per plant and seed (0: none)")
    parser.add_argument("--max-steps", type=int, default=8)
    parser.add_argument(
        "--pictures",
        type=Path,
        help="write each failure's final frame here: the true box in red; for the classical "
        "policy also its plant mask's outline (yellow) and its subject's box (green)",
    )
    parser.add_argument("--outcomes", type=Path, help="write each plant's outcome to this CSV file (bench.outcomes)")
    parser.add_argument(
        "--against", type=Path, help="an older --outcomes file: list the runs whose outcome changed since"
    )
    args = parser.parse_args(argv)
    try:  # before the long run, so a wrong path fails at once
        before = outcome_files.read_outcomes(args.against) if args.against else None
    except outcome_files.OutcomesFileError as error:
        print(f"error: --against {error}", file=sys.stderr)
        raise SystemExit(2) from None
    site = load_site(args.site)
    roster = load_roster(site.roster_path, site.limits)
    size = args.size
    world = args.world if args.world == "procedural" else f"photo ({args.plants} plants)"
    loops, frames, rows, spreads, by_kind, reasons = [], [], [], [], [], []
    for name in args.policies:
        policy = load_policy(None if name == "learned" else name)
        outcomes, right, started = [], [], time.perf_counter()
        for seed in args.seeds:
            seeded = bench_site(site, args.world, args.plants, size, seed)
            pictures = args.pictures / name if args.pictures else None
            outcomes += closed_loop(seeded, roster, policy, args.days, args.max_steps, pictures)
            if args.views:
                right.append(single_frame(seeded, roster, policy, args.days[len(args.days) // 2], args.views, seed))
        rows += [outcome_row(name, outcome) for outcome in outcomes]
        label = f"{name} / {world}, {size[0]}x{size[1]}"
        loops.append(loop_row(label, outcomes) + f" <!-- {time.perf_counter() - started:.0f} s -->")
        spreads.append(spread_line(name, outcomes))
        by_kind += kind_rows(name, outcomes)
        reasons += reason_rows(name, outcomes)
        if right:
            frames.append(frame_row(label, np.concatenate(right, axis=1)))
        print(loops[-1], flush=True)
    print("\n" + LOOP_HEADER + "\n" + "\n".join(loops))
    print("\nThe nights of one plant placement are not independent; the intervals resample placements:")
    print("\n".join(spreads))
    print("\nBy kind of plant (photo plants: source and view):\n" + LOOP_HEADER + "\n" + "\n".join(by_kind))
    print("\nWhy the runs failed (bench/failures.py), by kind of plant:\n" + REASONS_HEADER + "\n" + "\n".join(reasons))
    if frames:
        print("\n" + FRAME_HEADER + "\n" + "\n".join(frames))
    if args.outcomes:
        atomic_write_text(args.outcomes, outcome_files.to_csv(rows))
    if before is not None:
        after = {(str(row["policy"]), str(row["run"])): {k: str(v) for k, v in row.items()} for row in rows}
        changed = outcome_files.changes(before, after)
        print(f"\nRuns whose outcome changed against {args.against}:")
        print("\n".join(f"- {line}" for line in changed) if changed else "- none")
        print("\nBoth within 4 moves, this run against the older file:")
        for name in args.policies:
            print(f"- {name}: {outcome_files.change_in('within_4', before, after, name)}")


if __name__ == "__main__":
    main()
