"""Is the input pipeline fast enough to keep the train step fed?

    python -m bench.input_pipeline --config configs/train/shipped.toml [--labels CSV] [--batches 20]

Measures, in the same run and on the same machine, images per second of
(1) the input pipeline alone (read, zoom-crop, flip, resize, jitter, batch,
with the preset's worker threads) and (2) the frame-to-action train step
alone on an already-made batch (saliency forward included, after compiling),
and (3) the saliency train step. Prints medians over batches and the ratio
pipeline / step: above 1 the step never waits for data.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import numpy as np


def median_rate(times: list[float], batch: int) -> float:
    return batch / statistics.median(times)


def time_pipeline(batches, count: int) -> list[float]:
    times, started = [], time.perf_counter()
    for index, _ in enumerate(batches):
        now = time.perf_counter()
        times.append(now - started)
        started = now
        if index + 1 >= count:
            break
    return times[1:]  # the first batch includes starting the threads


def time_step(step, state, args, count: int) -> list[float]:
    state, loss = step(state, *args)  # compile
    jax.block_until_ready(loss)
    times = []
    for _ in range(count):
        started = time.perf_counter()
        state, loss = step(state, *args)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - started)
    return times


def main() -> None:
    from selfcam_jax import losses
    from selfcam_jax.binning import BinSpec
    from selfcam_jax.config import load_config
    from selfcam_jax.data import Batches
    from selfcam_jax.nets import SaliencyAugmentedNet, init_variables
    from selfcam_jax.placement import Placement
    from selfcam_jax.train import (
        RunOptions,
        action_steps,
        build_models,
        new_state,
        pipeline_for,
        saliency_steps,
        sgd,
        split_data,
    )

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/train/shipped.toml"))
    parser.add_argument("--labels", help="labels CSV (default: the preset's)")
    parser.add_argument("--batches", type=int, default=20)
    args = parser.parse_args()
    config = load_config(args.config)
    if args.labels:
        config = config.with_changes(data={"labels": str(Path(args.labels).resolve())})
    bins, placement = BinSpec(), Placement.all_devices()
    train_examples, _ = split_data(config, RunOptions())
    pipeline = pipeline_for(config, config.data.batch_size, bins)
    batch_size = config.data.batch_size

    pipe_times = time_pipeline(Batches(train_examples, pipeline, epoch=1, with_mask=True), args.batches)
    batch = placement.put_batch(next(iter(Batches(train_examples, pipeline, epoch=1, with_mask=True))))

    saliency, network = build_models(config, bins)
    key = jax.random.key(0)
    rows = [("input pipeline", median_rate(pipe_times, batch_size))]
    saliency_vars = None
    if saliency is not None:
        optimizer = sgd(config.saliency.lr, config.saliency.momentum, 1, 100, 0.5, 0.1)
        variables = init_variables(saliency, key, 3, config.data.image_size)
        step, _ = saliency_steps(saliency, optimizer)
        times = time_step(step, placement.put_state(new_state(variables, optimizer)), (batch,), args.batches)
        rows.append(("saliency train step", median_rate(times, batch_size)))
        saliency_vars = placement.put_state(variables)
    model = SaliencyAugmentedNet(network, saliency)
    optimizer = sgd(config.train.lr, config.train.momentum, 1, 100, 0.5, 0.1)
    variables = init_variables(network, key, model.in_channels, config.data.image_size)
    weights = losses.class_weights(np.asarray(batch["dx"]), np.asarray(batch["dy"]), np.asarray(batch["dz"]), bins)
    step, _ = action_steps(model, optimizer, config.network.head_kind, weights, bins)
    times = time_step(
        step, placement.put_state(new_state(variables, optimizer)), (saliency_vars, batch, key), args.batches
    )
    label = "frame-to-action train step" + (" (+ saliency forward)" if saliency is not None else "")
    rows.append((label, median_rate(times, batch_size)))

    print(
        f"preset {config.name}: {config.data.image_size}px, batch {batch_size}, "
        f"{config.data.workers} pipeline threads, {placement.devices} {jax.devices()[0].platform} device(s)"
    )
    print("| what | images/s (median) | pipeline / this |\n|---|---|---|")
    for name, rate in rows:
        print(f"| {name} | {rate:.1f} | {rows[0][1] / rate:.2f} |")


if __name__ == "__main__":
    main()
