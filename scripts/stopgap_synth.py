"""The data recipe of the shipped model (selfcam_jax/shipped/recipe.json).

    python scripts/stopgap_synth.py OUT FIRST_SEED SCENES [--test-every N]

A direct use of the simulated world (rig/sim/world.py), written while
`selfcam synth` (rig/synth.py, which labels offsets by SIFT through the
capture program) was still being built: scene seeds FIRST_SEED .. +SCENES,
3 subjects each (60 % plants), 75 % cluttered scenes with 15..44 props, a
random growth day, the world's random lighting; per subject, 12 views at zoom
0 with the subject's centre drawn uniformly in |dx|, |dy| < 0.95 (one view in
three within the zoom gate, |dx| < 0.25, |dy| < 0.5), labelled with the
world's exact truth; the subject's mask beside each image; scenes whose seed
is a multiple of N (default 5; 1 = all) are test. 320×180, the demo rig's
field of view. Writes labels.csv (SPEC §7) and recipe.json after every scene.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from rig.labels import LabelRow, write_labels
from rig.sim.world import View, World, WorldConfig

WIDTH, HEIGHT, VIEWS = 320, 180, 12


def scene_rows(seed: int, out: Path, test_every: int) -> tuple[list[LabelRow], dict]:
    rng = np.random.default_rng([seed, 99])
    cluttered = bool(rng.random() < 0.75)
    world = World.random_scene(seed, WorldConfig(cluttered=cluttered, clutter=int(rng.integers(15, 45))),
                               subjects=3, plant_share=0.6)
    scene, subset, day = f"w{seed}", "test" if seed % test_every == 0 else "train", int(rng.integers(3, 40))
    rows = []
    for subject in world.subjects():
        pan0, tilt0 = world.centring_pose(subject.id, day)
        centred = world.truth(View(pan0, tilt0, 0, WIDTH, HEIGHT), day, subject.id)
        focal = world.camera_matrix(View(pan0, tilt0, 0, WIDTH, HEIGHT))[0, 0]
        object_id = subject.id.replace("/", "_")
        for k in range(VIEWS):
            if k % 3 == 0:
                dx, dy = rng.uniform(-0.25, 0.25), rng.uniform(-0.5, 0.5)
            else:
                dx, dy = rng.uniform(-0.95, 0.95, 2)
            view = View(pan0 - math.degrees(math.atan(dx * WIDTH / 2 / focal)),
                        tilt0 - math.degrees(math.atan(dy * HEIGHT / 2 / focal)), 0, WIDTH, HEIGHT)
            truth = world.truth(view, day, subject.id)
            if not truth.in_view or abs(truth.dx) >= 1 or abs(truth.dy) >= 1:
                continue
            name = f"{object_id}_{k}.png"
            for root, image in (("images", world.render(view, day, rng)),
                                ("masks", world.saliency_mask(view, day, [subject.id]))):
                path = out / root / scene / name
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), image)
            rows.append(LabelRow.from_pixels(
                x_px=truth.dx * WIDTH / 2, y_px=truth.dy * HEIGHT / 2, width=WIDTH, height=HEIGHT,
                image=f"images/{scene}/{name}", object_id=object_id, scene_id=scene, subset=subset,
                is_plant=subject.is_plant, zoom=centred.optimal_zoom, source="sim",
                true_dx=truth.dx, true_dy=truth.dy))
    return rows, {"id": scene, "cluttered": cluttered, "seed": seed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("first_seed", type=int)
    parser.add_argument("scenes", type=int)
    parser.add_argument("--test-every", type=int, default=5)
    args = parser.parse_args()
    rows, scenes = [], []
    for seed in range(args.first_seed, args.first_seed + args.scenes):
        new_rows, scene = scene_rows(seed, args.out, args.test_every)
        rows += new_rows
        scenes.append(scene)
        write_labels(args.out / "labels.csv", rows)
        recipe = {"generator": "scripts/stopgap_synth.py", "first_seed": args.first_seed,
                  "test_every": args.test_every, "width": WIDTH, "height": HEIGHT, "views": VIEWS,
                  "scenes": scenes}
        (args.out / "recipe.json").write_text(json.dumps(recipe, indent=1) + "\n")
        print(seed, len(rows), time.strftime("%H:%M:%S"), flush=True)


if __name__ == "__main__":
    main()
