"""Fine-tuning a trained model on the rig's own labelled pairs (docs/flywheel.md,
"Fine-tuning, promotion and rollback").

It starts from the model folder's own trained variables (the frame-to-action
net's; a saliency net, if the model has one, stays frozen, as in training),
and takes SGD steps at a small constant learning rate (the one the model's
training ended at: ``lr × decay``) on batches of which ``replay_share`` are
drawn from a simulated replay set and the rest from the rig's examples, with
the augmentation the model was trained with. It runs until its time budget is
spent, its step limit is reached or ``should_stop()`` (checked before every
step) says so.

The new model folder (``model/`` + ``model.json`` with a new ``model_id``, its
``parent`` and a ``flywheel`` record) is built in a hidden temporary folder
beside its final place and renamed into place at the end: a fine-tune that is
stopped or killed leaves no model folder, and the source folder is only read.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import shutil
import time
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import optax
from tqdm import tqdm

from selfcam_jax import losses
from selfcam_jax.binning import BinSpec
from selfcam_jax.checkpoint import VARIABLES, load_variables, model_from_description, read_description, write_model
from selfcam_jax.config import TrainConfig, config_from_toml_text, config_to_toml
from selfcam_jax.data import AugmentConfig, Batches, Example, PipelineConfig
from selfcam_jax.placement import Placement, check_batch_size
from selfcam_jax.train import action_steps, new_state, pipeline_for, state_variables
from validation.problems import bad_input

CONFIG_TOML = "config.toml"
PARTIAL_PREFIX = ".partial-"  # a fine-tune's folder while it is being built


@dataclass(frozen=True)
class FinetuneSettings:
    budget_s: float  # wall time for the steps, the first step's compilation included
    replay_share: float = 0.5  # share of each batch drawn from the replay examples
    max_steps: int | None = None  # stop after this many steps even with time left
    seed: int = 0
    quiet: bool = False  # no progress bar


@dataclass(frozen=True)
class Finetuned:
    """What a finished fine-tune wrote."""

    folder: Path
    description: dict
    steps: int
    seconds: float

    @property
    def model_id(self) -> str:
        return str(self.description["model_id"])


def training_config(folder: Path, description: dict) -> TrainConfig:
    """The config the model was trained with: the folder's config.toml (a run
    folder and the shipped model have one), else the defaults; the
    augmentation always as model.json records it."""
    written = folder / CONFIG_TOML
    config = config_from_toml_text(written.read_text(), written) if written.is_file() else TrainConfig()
    return config.with_changes(
        data={"image_size": int(description["image_size"])},
        augment=dataclasses.asdict(AugmentConfig(**description.get("augment", {}))),
    )


def batch_shares(batch_size: int, replay_share: float, replay_examples: int) -> tuple[int, int]:
    """(rig images, replay images) per batch; at least one rig image."""
    replay = round(batch_size * replay_share) if replay_examples else 0
    replay = min(replay, batch_size - 1)
    return batch_size - replay, replay


def endless_batches(examples: Sequence[Example], pipeline: PipelineConfig, seed: int) -> Generator[dict, None, None]:
    """Training batches of ``examples``, epoch after epoch (each epoch seeded)."""
    epoch = 0
    while True:
        epoch += 1
        batches = Batches(examples, dataclasses.replace(pipeline, seed=seed), epoch)
        if len(batches) == 0:
            raise bad_input(
                "fine-tune", f"{len(examples)} examples cannot fill a batch of {pipeline.batch_size}", key="batch_size"
            )
        yield from batches


def mixed_batches(
    rig: Sequence[Example], replay: Sequence[Example], pipeline: PipelineConfig, shares: tuple[int, int], seed: int
) -> Generator[dict, None, None]:
    """Batches of ``shares[0]`` rig and ``shares[1]`` replay images."""
    rig_batches = endless_batches(rig, dataclasses.replace(pipeline, batch_size=shares[0]), seed)
    if not shares[1]:
        yield from rig_batches
        return
    replay_batches = endless_batches(replay, dataclasses.replace(pipeline, batch_size=shares[1]), seed + 1)
    try:
        for own, simulated in zip(rig_batches, replay_batches):
            yield {key: np.concatenate([own[key], simulated[key]]) for key in own}
    finally:  # ends both sets' loading threads
        rig_batches.close()
        replay_batches.close()


def class_weights_of(
    rig: Sequence[Example], replay: Sequence[Example], pipeline: PipelineConfig, cap: float
) -> dict[str, np.ndarray]:
    """Inverse-support class weights of the labels the batches carry (one
    epoch of each set), capped as the model's training capped them."""
    labels = [Batches(examples, pipeline, epoch=1).labels() for examples in (rig, replay) if examples]
    dx, dy, dz = (np.concatenate(parts) for parts in zip(*labels))
    weights = losses.class_weights(dx, dy, dz, pipeline.bins)
    return {k: np.minimum(v, cap) for k, v in weights.items()} if cap else weights


def new_model_id(description: dict) -> str:
    """Unique among the fine-tunes of one parent: its name, the time, a random tag."""
    return f"{description.get('name', 'model')}-ft-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


def finetune(
    source: Path,
    into: Path,
    rig: Sequence[Example],
    replay: Sequence[Example],
    settings: FinetuneSettings,
    should_stop: Callable[[], bool] = lambda: False,
) -> Finetuned | None:
    """Fine-tune the model in ``source`` and write the result as
    ``into/<new model_id>/``; None (and nothing written) when it was stopped
    or no step fitted in the budget."""
    started = time.monotonic()
    source, into = Path(source), Path(into)
    if not rig:
        raise bad_input(source, "no rig examples to fine-tune on")
    description = read_description(source)
    config = training_config(source, description)
    bins = BinSpec(**description.get("bins", {}))
    placement = Placement.all_devices()
    batch_size = config.data.batch_size  # the model's training batch size
    check_batch_size(batch_size, placement, "fine-tune batch size")
    pipeline = pipeline_for(config, batch_size, bins)
    shares = batch_shares(batch_size, settings.replay_share, len(replay))

    model = model_from_description(description)
    variables = load_variables(source / VARIABLES)
    saliency_vars = placement.put_state(variables["saliency"]) if "saliency" in variables else None
    lr = config.train.lr * config.train.decay  # where the model's own training ended
    optimizer = optax.sgd(lr, momentum=config.train.momentum)
    state = placement.put_state(new_state(variables["network"], optimizer))
    weights = class_weights_of(rig, replay, pipeline, config.train.max_class_weight)
    train_step, _ = action_steps(model, optimizer, description["head_kind"], weights, bins)
    dropout_key = placement.put_state(jax.random.key(settings.seed))

    steps, stopped = 0, False
    bar = tqdm(total=round(settings.budget_s), unit="s", desc="fine-tune", disable=settings.quiet, dynamic_ncols=True)
    batches = mixed_batches(rig, replay, pipeline, shares, settings.seed)
    while settings.max_steps is None or steps < settings.max_steps:
        if should_stop():
            stopped = True
            break
        if time.monotonic() - started >= settings.budget_s:
            break
        state, loss = train_step(state, saliency_vars, placement.put_batch(next(batches)), dropout_key)
        steps += 1
        if steps % 10 == 0:  # reading the loss waits for the device: not every step
            bar.n = min(round(time.monotonic() - started), bar.total)
            bar.set_postfix(step=steps, loss=f"{float(loss):.3f}")
    bar.close()
    batches.close()  # ends the loading threads
    if stopped or steps == 0:
        return None
    seconds = time.monotonic() - started
    trained = {"network": jax.device_get(state_variables(state))}
    if saliency_vars is not None:
        trained["saliency"] = jax.device_get(saliency_vars)
    record = {
        "examples": {"rig": len(rig), "replay": len(replay)},
        "batch": {"rig": shares[0], "replay": shares[1]},
        "steps": steps,
        "seconds": round(seconds, 1),
        "images_per_s": round(steps * batch_size / seconds, 2),
        "lr": lr,
    }
    return write_finetuned(into, description, trained, record, config)


def write_finetuned(into: Path, description: dict, variables: dict, record: dict, config: TrainConfig) -> Finetuned:
    """The new model folder, built beside its place and renamed into it."""
    new = {k: v for k, v in description.items() if k not in ("best_epoch", "val")}  # the parent's training numbers
    new.update(model_id=new_model_id(description), parent=description["model_id"], flywheel=record)
    folder = into / new["model_id"]
    partial = into / f"{PARTIAL_PREFIX}{new['model_id']}"
    into.mkdir(parents=True, exist_ok=True)
    try:
        write_model(partial, variables, new)
        (partial / CONFIG_TOML).write_text(config_to_toml(config))
        _fsync_tree(partial)
        os.rename(partial, folder)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return Finetuned(folder, new, record["steps"], record["seconds"])


def _fsync_tree(folder: Path) -> None:
    """Every file of ``folder`` on disk before the rename makes it a model."""
    for path in folder.rglob("*"):
        if path.is_file():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
