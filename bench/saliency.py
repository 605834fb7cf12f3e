"""Does a saliency map find the plant? A trained PFA net beside the classical
policy's vegetation index, on the photo world's test-only plants.

    python -m bench.saliency --model runs/plants_sal [--world photo|procedural] [--plants test|train]
                             [--seeds 101 102 103] [--day 7] [--views 6] [--size 1280x720]
                             [--sheet docs/images/saliency-test-only.jpg]

The frames are the single-frame draws of ``bench.photo_loop`` (random views
around each roster plant, neighbours in view, at a camera size the nets were
not trained at). Every map is judged at the saliency net's input size (S×S,
the frame squashed as the policy squashes it) against the world's exact plant
masks:

- map: the share of frames with a map. For the saliency net, the map's total
  intensity is at least 1 % of S·S (below that the action net is fed zeros);
  for the vegetation index, a plant region was found.
- MAE: the mean absolute difference between the map (in [0, 1]; a frame
  without a map counts as all zeros) and the subject plant's mask.
- IoU subject: the map at 0.5 against the subject plant's mask (the plant the
  frame was drawn around, which the labels are about); 0 for a frame without
  a map.
- IoU plants: the same against every plant's mask (neighbours included).

Rows: the saliency net (the thresholded map the action net sees), the
vegetation index (every plant pixel the classical policy finds) and the
classical subject (the plant of that mask nearest the centre, what the
classical policy steers by).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bench.photo_loop import bench_site, rendered_views
from rig.files import atomic_write_image
from scheduler.roster import Roster, load_roster
from scheduler.site import Site, load_site
from selfcam_jax.classical import subject_pixels
from selfcam_jax.learned import LearnedPolicy
from validation.problems import BadInput

BINARY_AT = 0.5
SHEET_FRAMES = 8


@dataclass
class MapScores:
    """Per-frame scores of one kind of map."""

    produced: list[bool] = field(default_factory=list)
    mae: list[float] = field(default_factory=list)
    iou_subject: list[float] = field(default_factory=list)
    iou_plants: list[float] = field(default_factory=list)

    def add(self, produced: bool, soft_map: np.ndarray, subject: np.ndarray, plants: np.ndarray) -> None:
        binary = soft_map >= BINARY_AT
        self.produced.append(produced)
        self.mae.append(float(np.mean(np.abs(soft_map - subject))))
        self.iou_subject.append(iou(binary, subject > 0))
        self.iou_plants.append(iou(binary, plants > 0))

    def row(self, label: str) -> str:
        return (
            f"| {label} | {len(self.mae)} | {np.mean(self.produced):.0%} | {np.mean(self.mae):.3f} | "
            f"{np.mean(self.iou_subject):.2f} | {np.mean(self.iou_plants):.2f} |"
        )


HEADER = "| map / world | frames | map | MAE | IoU subject | IoU plants |\n|---|---|---|---|---|---|"


def iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    union = np.count_nonzero(predicted | truth)
    return float(np.count_nonzero(predicted & truth) / union) if union else 1.0


def at_size(mask: np.ndarray, size: int) -> np.ndarray:
    """A 0/255 (or bool) mask of any size -> S×S float 0/1, as the frame is squashed."""
    soft = cv2.resize(mask.astype(np.float32) / max(float(mask.max()), 1.0), (size, size), interpolation=cv2.INTER_AREA)
    return (soft >= 0.5).astype(np.float32)


@dataclass
class Sheet:
    """One frame of each of the first plants, for the docs: the frame with the
    subject outlined, the saliency map, the classical subject."""

    tiles: list[np.ndarray] = field(default_factory=list)
    plants: set[str] = field(default_factory=set)

    def add(
        self, plant_id: str, frame_s: np.ndarray, subject: np.ndarray, saliency: np.ndarray, classical: np.ndarray
    ) -> None:
        if len(self.tiles) >= SHEET_FRAMES or plant_id in self.plants:
            return
        self.plants.add(plant_id)
        outlined = frame_s.copy()
        contours, _ = cv2.findContours((subject > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(outlined, contours, -1, (255, 0, 255), 1)
        grey = [
            cv2.cvtColor((np.clip(m, 0, 1) * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR) for m in (saliency, classical)
        ]
        self.tiles.append(np.vstack([outlined, *grey]))

    def write(self, path: Path) -> None:
        if self.tiles:
            gap = np.full((self.tiles[0].shape[0], 4, 3), 255, np.uint8)
            atomic_write_image(path, np.hstack([part for tile in self.tiles for part in (tile, gap)][:-1]))


@dataclass
class Scores:
    """The three kinds of map, judged frame by frame."""

    saliency: MapScores = field(default_factory=MapScores)
    vegetation: MapScores = field(default_factory=MapScores)
    classical: MapScores = field(default_factory=MapScores)

    def judge(self, model: LearnedPolicy, frame: np.ndarray, zoom_level: int, subject: np.ndarray, plants: np.ndarray):
        """Scores one frame (``subject``, ``plants``: S×S truth); returns the
        saliency map and the classical subject, for the sheet."""
        analysis = model.analyse(frame, zoom_level)
        self.saliency.add(analysis.produced, analysis.saliency, subject, plants)
        pixels = subject_pixels(frame)
        found = at_size(pixels.mask, model.image_size)
        self.vegetation.add(bool(found.any()), found, subject, plants)
        region = at_size(pixels.region, model.image_size) if pixels.region is not None else np.zeros_like(subject)
        self.classical.add(pixels.region is not None, region, subject, plants)
        return analysis.saliency, region

    def rows(self, model_id: str, world: str) -> list[str]:
        labelled = (
            (f"saliency {model_id}", self.saliency),
            ("vegetation index", self.vegetation),
            ("classical subject", self.classical),
        )
        return [score.row(f"{label} / {world}") for label, score in labelled]


def bench_frames(site: Site, roster: Roster, day: int, views: int, seed: int) -> Iterator[tuple]:
    """(plant id, frame, view, subject mask, every plant's mask) of the single-frame draws."""
    for world, plant_id, view, frame in rendered_views(site, roster, day, views, seed):
        yield plant_id, frame, view, world.saliency_mask(view, day, [plant_id]), world.saliency_mask(view, day)


def load_saliency_model(parser: argparse.ArgumentParser, folder: Path) -> LearnedPolicy:
    try:
        model = LearnedPolicy.from_checkpoint(folder)
    except (FileNotFoundError, BadInput) as error:
        parser.error(f"--model {folder}: {error}")
    if model.model.vegetation:
        parser.error(
            f"--model {folder}: this model's fourth channel is the vegetation map, not a saliency net's "
            '(the "vegetation index" row judges the classical policy\'s own)'
        )
    if model.model.saliency is None:
        parser.error(f'--model {folder}: this model has no saliency net ({folder / "model.json"}: "saliency": null)')
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--model", type=Path, required=True, help="a run or model folder whose model has a saliency net"
    )
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument("--world", choices=("photo", "procedural"), default="photo")
    parser.add_argument("--plants", choices=("test", "train"), default="test", help="the photo world's plant sources")
    parser.add_argument("--seeds", nargs="+", type=int, default=[101, 102, 103])
    parser.add_argument("--day", type=int, default=7)
    parser.add_argument("--views", type=int, default=6, help="views per plant and seed")
    parser.add_argument("--size", default="1280x720", help="camera width x height")
    parser.add_argument("--sheet", type=Path, help="write the first frames and their maps here (JPEG or PNG)")
    args = parser.parse_args()
    model = load_saliency_model(parser, args.model)
    site = load_site(args.site)
    roster = load_roster(site.roster_path, site.limits)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    sheet = Sheet() if args.sheet else None
    scores, started = Scores(), time.perf_counter()
    with tqdm(total=len(args.seeds) * len(roster.enabled) * args.views, desc="frames", unit="frame") as bar:
        for seed in args.seeds:
            seeded = bench_site(site, args.world, args.plants, size, seed)
            frames = bench_frames(seeded, roster, args.day, args.views, seed)
            for plant_id, frame, view, subject_full, plants_full in frames:
                subject, plants = at_size(subject_full, model.image_size), at_size(plants_full, model.image_size)
                saliency, region = scores.judge(model, frame, view.zoom, subject, plants)
                if sheet is not None:
                    squashed = cv2.resize(frame, (model.image_size,) * 2, interpolation=cv2.INTER_AREA)
                    sheet.add(plant_id, squashed, subject, saliency, region)
                bar.update()
    if sheet is not None:
        sheet.write(args.sheet)
    world = args.world if args.world == "procedural" else f"photo ({args.plants} plants)"
    print(f"\n{HEADER}\n" + "\n".join(scores.rows(model.model_id, f"{world}, {args.size}")))
    print(f"\n{time.perf_counter() - started:.0f} s; maps judged at {model.image_size}×{model.image_size}")


if __name__ == "__main__":
    main()
