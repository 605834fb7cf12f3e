"""Fit the classical policy's plant-pixel classifier on the simulated rig's
training worlds, and ship it (``selfcam_jax/plant-pixels/``).

    python -m scripts.fit_plant_pixels [--photo-seeds 1001-1080] [--procedural-seeds 2001-2010]
                                       [--held-out 8] [--epochs 6] [--out selfcam_jax/plant-pixels]

The data: whole roster benches of the photo world, built from the training
plant sources only (never the test-only ones), and of the procedural world.
For every roster plant on days 0, 7 and 14, one random view around it (±3°
pan, ±2° tilt, zoom 0–16) is rendered with sensor noise, cut to the policy's
working size, and its pixels are labelled from the world's exact truth
(plant or not, any plant, subject or neighbour). Each view gives a fixed
sample of plant pixels, of greenish pixels that are not plants (the hard
ones: pots, props, a tinted bench) and of everything else; photo prints
lying on the bench (real photographs of seedling trays) are sampled
neither way.

The fit: a perceptron with two hidden layers (Flax, Adam with a cosine
schedule, binary cross-entropy). The last ``--held-out`` photo seeds and the
last procedural seed are not fitted on; the recipe file scores the classifier
on their sampled pixels (precision and recall) at the thresholds the mask
uses: ``--strong`` to anchor it, ``--faint`` to join it.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from tqdm import tqdm

from bench.photo_loop import bench_site
from rig.sim.photo_plants import PhotoPrint
from rig.sim.world import View
from scheduler.rigs import sim_world
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_jax.classical import excess_green, working_copies
from selfcam_jax.plant_pixels import (
    FEATURES,
    SHIPPED_PIXELS,
    TOP_ZOOM_LEVEL,
    PlantPixels,
    pixel_features,
    save_plant_pixels,
)

DAYS = (0, 7, 14)
SIZES = ((1920, 1080), (1280, 720))  # alternate seeds: the site's camera and a smaller one
GREENISH_EXG = 0.05  # a non-plant pixel this green (either balance) is a hard negative


@dataclass(frozen=True)
class Sample:
    """Pixels drawn from each view: plant, greenish non-plant, other non-plant."""

    plant: int = 1500
    greenish: int = 1000
    other: int = 500


class PixelMLP(nn.Module):
    """Features -> one logit: dense layers with ReLU between them."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(1)(x)[:, 0]


def seed_range(text: str) -> list[int]:
    """``--photo-seeds``: "FIRST-LAST" (inclusive) or one seed."""
    first, _, last = text.partition("-")
    if not first.isdigit() or (last and not last.isdigit()) or (last and int(last) < int(first)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a seed or a range FIRST-LAST (e.g. 1001-1080)")
    return list(range(int(first), int(last or first) + 1))


# -- the data ---------------------------------------------------------------------------


def views_of_seed(job: tuple[str, str, int, Sample]) -> tuple[np.ndarray, np.ndarray]:
    """(features, labels) sampled from every roster plant's views on one world seed."""
    site_path, world_kind, seed, sample = job
    site = load_site(site_path)
    roster = load_roster(site.roster_path, site.limits)
    size = SIZES[seed % len(SIZES)]
    world = sim_world(bench_site(site, world_kind, "train", size, seed), roster)
    rng = np.random.default_rng([seed, 77])
    features, labels = [], []
    for day in DAYS:
        for plant in roster.enabled:
            pan, tilt = world.centring_pose(plant.id, day)
            view = View(
                pan + rng.uniform(-3, 3), tilt + rng.uniform(-2, 2), int(rng.integers(0, TOP_ZOOM_LEVEL + 1)), *size
            )
            frame = world.render(view, day, rng)
            prints = world.visible_mask(view, day, lambda placed: isinstance(placed.thing, PhotoPrint))
            x, y = sampled_pixels(frame, world.plants_mask(view, day), prints, view.zoom, sample, rng)
            features.append(x)
            labels.append(y)
    return np.concatenate(features), np.concatenate(labels)


def sampled_pixels(
    frame: np.ndarray,
    plants: np.ndarray,
    prints: np.ndarray,
    zoom_level: int,
    sample: Sample,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Features and 0/1 labels of the sampled pixels of one frame, at the
    policy's working size. ``plants``: the true plant pixels; ``prints``: the
    pixels of photo prints lying on the bench, which are sampled neither way:
    they are photographs of seedling trays and crates, plants that are never
    a subject and not made things either."""
    balanced, as_it_came = working_copies(frame)
    height, width = balanced.shape[:2]
    plant, unsure = (
        cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA).ravel() >= 128 for m in (plants, prints)
    )
    plant &= ~unsure
    greenish = (np.maximum(excess_green(balanced), excess_green(as_it_came)).ravel() > GREENISH_EXG) & ~plant & ~unsure
    other = ~plant & ~greenish & ~unsure
    chosen = np.concatenate(
        [
            _some(np.flatnonzero(kind), count, rng)
            for kind, count in ((plant, sample.plant), (greenish, sample.greenish), (other, sample.other))
        ]
    )
    features = pixel_features(balanced, as_it_came, zoom_level).reshape(-1, len(FEATURES))
    return features[chosen], plant[chosen].astype(np.float32)


def _some(indices: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    return rng.choice(indices, size=min(count, indices.size), replace=False) if indices.size else indices


def gather(jobs: list[tuple[str, str, int, Sample]], workers: int, label: str) -> tuple[np.ndarray, np.ndarray]:
    parts = []
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for part in tqdm(pool.imap(views_of_seed, jobs), total=len(jobs), desc=label, unit="world"):
            parts.append(part)
    return np.concatenate([x for x, _ in parts]), np.concatenate([y for _, y in parts])


# -- the fit ----------------------------------------------------------------------------


def fit(
    features: np.ndarray, labels: np.ndarray, hidden: tuple[int, ...], epochs: int, batch: int, rate: float, seed: int
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Standardisation (mean, scale) and the fitted layers' (kernels, biases)."""
    mean = features.mean(axis=0)
    scale = features.std(axis=0) + 1e-6
    x = ((features - mean) / scale).astype(np.float32)
    model = PixelMLP(hidden)
    params = model.init(jax.random.key(seed), jnp.zeros((1, x.shape[1])))
    steps_per_epoch = max(1, x.shape[0] // batch)
    optimiser = optax.adam(optax.cosine_decay_schedule(rate, epochs * steps_per_epoch))
    state = optimiser.init(params)

    @jax.jit
    def step(params, state, xb, yb):
        def loss_of(p):
            return optax.sigmoid_binary_cross_entropy(model.apply(p, xb), yb).mean()

        loss, grads = jax.value_and_grad(loss_of)(params)
        updates, state = optimiser.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    rng = np.random.default_rng(seed)
    for epoch in range(epochs):
        order = rng.permutation(x.shape[0])
        losses = []
        for index in tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{epochs}", unit="batch", leave=False):
            chosen = order[index * batch : (index + 1) * batch]
            params, state, loss = step(params, state, x[chosen], labels[chosen])
            losses.append(float(loss))
        print(f"epoch {epoch + 1}/{epochs}: loss {np.mean(losses):.4f}", flush=True)
    layers = [params["params"][f"Dense_{index}"] for index in range(len(hidden) + 1)]
    return (
        mean,
        scale,
        [np.asarray(layer["kernel"]) for layer in layers],
        [np.asarray(layer["bias"]) for layer in layers],
    )


def scores(pixels: PlantPixels, features: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Pixel precision and recall at the anchor and join thresholds."""
    probability = pixels.probability_of(features)
    plant = labels > 0.5
    result = {}
    for name, threshold in (("strong", pixels.strong), ("faint", pixels.faint)):
        said = probability >= threshold
        result[f"{name} precision"] = round(float((said & plant).sum() / max(said.sum(), 1)), 4)
        result[f"{name} recall"] = round(float((said & plant).sum() / max(plant.sum(), 1)), 4)
    return result


def rebuilding_command(argv: list[str]) -> str:
    """The command line that fits the same classifier: where it was written
    to and how many workers made it change nothing in it."""
    kept, skip = [], False
    for word in argv:
        if skip:
            skip = False
            continue
        if word in ("--out", "--workers"):
            skip = True
            continue
        if not word.startswith(("--out=", "--workers=")):
            kept.append(word)
    return " ".join(["python -m scripts.fit_plant_pixels", *kept])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument("--photo-seeds", type=seed_range, default="1001-1080")
    parser.add_argument("--procedural-seeds", type=seed_range, default="2001-2010")
    parser.add_argument(
        "--held-out",
        type=int,
        default=8,
        help="last photo seeds scored on, not fitted on (and the last procedural one)",
    )
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 32], help="hidden layer widths")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--rate", type=float, default=3e-3, help="Adam's peak learning rate (cosine decay)")
    parser.add_argument(
        "--views-sample", type=int, nargs=3, default=[1500, 1000, 500], metavar=("PLANT", "GREENISH", "OTHER")
    )
    parser.add_argument("--strong", type=float, default=0.999, help="probability at which a pixel anchors the mask")
    parser.add_argument(
        "--faint", type=float, default=0.5, help="probability at which a pixel touching an anchor joins"
    )
    parser.add_argument("--model-id", default="pixels-v7", help="named in the policy's model id (classical-<this>)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=SHIPPED_PIXELS)
    args = parser.parse_args(argv)
    problems = []
    if not 0 <= args.held_out < len(args.photo_seeds):
        problems.append(
            f"--held-out {args.held_out}: must leave at least one of the {len(args.photo_seeds)} photo seeds to fit on"
        )
    problems += [
        f"--{name} {value}: must be at least 1"
        for name, value in (("epochs", args.epochs), ("batch", args.batch))
        if value < 1
    ]
    if not 0 < args.faint <= args.strong < 1:
        problems.append(f"--faint {args.faint} and --strong {args.strong}: need 0 < faint <= strong < 1")
    if problems:
        print("\n".join(f"error: {problem}" for problem in problems), file=sys.stderr)
        raise SystemExit(2)
    started = time.perf_counter()
    sample = Sample(*args.views_sample)
    photo_fit = args.photo_seeds[: len(args.photo_seeds) - args.held_out]
    photo_held = args.photo_seeds[len(photo_fit) :]
    # one procedural seed is fitted on; of more, the last is held out
    split = max(1, len(args.procedural_seeds) - 1)
    procedural_fit, procedural_held = args.procedural_seeds[:split], args.procedural_seeds[split:]
    fit_jobs = [(args.site, "photo", s, sample) for s in photo_fit] + [
        (args.site, "procedural", s, sample) for s in procedural_fit
    ]
    held_jobs = [(args.site, "photo", s, sample) for s in photo_held] + [
        (args.site, "procedural", s, sample) for s in procedural_held
    ]
    features, labels = gather(fit_jobs, args.workers, "fitting worlds")
    print(f"{labels.size} pixels to fit on, {labels.mean():.0%} plant", flush=True)
    mean, scale, kernels, biases = fit(features, labels, tuple(args.hidden), args.epochs, args.batch, args.rate, seed=0)
    pixels = PlantPixels(mean, scale, tuple(kernels), tuple(biases), args.strong, args.faint, args.model_id)
    held_features, held_labels = gather(held_jobs, args.workers, "held-out worlds") if held_jobs else (features, labels)
    recipe = {
        "command": rebuilding_command(argv if argv is not None else sys.argv[1:]),
        "photo seeds fitted": [photo_fit[0], photo_fit[-1]],
        "photo seeds held out": [photo_held[0], photo_held[-1]] if photo_held else [],
        "procedural seeds fitted": [procedural_fit[0], procedural_fit[-1]],
        "procedural seeds held out": procedural_held,
        "plant sources": "train",
        "days": list(DAYS),
        "pixels per view (plant, greenish, other)": list(args.views_sample),
        "hidden": args.hidden,
        "epochs": args.epochs,
        "batch": args.batch,
        "rate": args.rate,
        "pixels fitted": int(labels.size),
        "held-out sampled-pixel scores": scores(pixels, held_features, held_labels),
        "seconds": round(time.perf_counter() - started),
    }
    save_plant_pixels(args.out, pixels, recipe)
    print(json.dumps(recipe["held-out sampled-pixel scores"]))
    print(f"wrote {args.out / 'weights.npz'} and {args.out / 'recipe.json'}")


if __name__ == "__main__":
    main()
