"""Training (thesis 4.4–4.5): the saliency net on the simulated subject masks
first, then the frame-to-action net with the saliency frozen.

Both stages: SGD with momentum, the learning rate dropped by ``decay`` after
``decay_at`` of the epochs, an orbax checkpoint of the whole training state
after every epoch (``selfcam_jax.checkpoint``; a killed run restarts from the
last one: every epoch's batches are reproducible, see ``selfcam_jax.data``),
per-epoch metrics in ``metrics.csv``/``metrics.json`` and ``curves.png``
(``selfcam_jax.metrics_files``). The frame-to-action stage
keeps the epoch with the best validation model accuracy; the saliency stage
the one with the lowest validation loss (the PFA authors' checkpoint rule).

Data parallel (``selfcam_jax.placement``): the batch axis is sharded over
every device of a ``("batch",)`` mesh (one CPU, one GPU, or many
accelerators), parameters are replicated; BatchNorm statistics are over the global batch, so the result
does not depend on the device count. Multi-host: ``initialize_distributed``
(``jax.distributed``) first; each process reads its slice of every batch.

Run folder::

    RUN/config.toml                 the preset as run (a restart must match it)
    RUN/checkpoints/{saliency,action}/<epoch>/   orbax, every epoch
    RUN/saliency_best/  RUN/action_best/   orbax: the best epoch of each stage
    RUN/model/  RUN/model.json      the model to ship (``selfcam_jax.checkpoint``)
    RUN/metrics.csv  metrics.json  curves.png
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm import tqdm

from rig.files import atomic_write_text
from selfcam_jax import losses
from selfcam_jax.binning import BinSpec, encode, regression_targets
from selfcam_jax.checkpoint import MODEL_FORMAT, Checkpoints, load_variables, save_variables, write_model
from selfcam_jax.config import TrainConfig, config_from_toml_text, config_to_toml
from selfcam_jax.data import Batches, Example, PipelineConfig, load_examples, object_split
from selfcam_jax.evaluate import Predictions, direction_metrics
from selfcam_jax.metrics_files import write_metrics
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, build_saliency, init_variables
from selfcam_jax.placement import Placement, check_batch_size, shard_of_process
from selfcam_jax.pretrained import load_pretrained
from validation.problems import bad_input

# ------------------------------------------------------------------ state


@struct.dataclass
class TrainState:
    params: Any
    batch_stats: Any
    opt_state: Any
    step: jax.Array


def lr_schedule(lr: float, epochs: int, steps_per_epoch: int, decay_at: float, decay: float) -> optax.Schedule:
    """lr, times ``decay`` from epoch ``round(decay_at · epochs)`` on (thesis: ×0.1 at half)."""
    boundary = max(1, round(decay_at * epochs)) * steps_per_epoch
    return optax.piecewise_constant_schedule(lr, {boundary: decay})


def sgd(
    lr: float, momentum: float, epochs: int, steps_per_epoch: int, decay_at: float, decay: float
) -> optax.GradientTransformation:
    return optax.sgd(lr_schedule(lr, epochs, steps_per_epoch, decay_at, decay), momentum=momentum)


def new_state(variables: dict, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(
        params=variables["params"],
        batch_stats=variables.get("batch_stats", {}),
        opt_state=optimizer.init(variables["params"]),
        step=jnp.zeros((), jnp.int32),
    )


def applied(optimizer: optax.GradientTransformation, state: TrainState, grads, batch_stats) -> TrainState:
    """One optimiser step: the updated parameters, batch statistics and optimiser state."""
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    return state.replace(
        params=optax.apply_updates(state.params, updates),
        batch_stats=batch_stats,
        opt_state=opt_state,
        step=state.step + 1,
    )


def state_variables(state: TrainState) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}


# ------------------------------------------------------------------ models


def compute_dtype(config: TrainConfig):
    return jnp.bfloat16 if config.train.dtype == "bfloat16" else jnp.float32


def uses_vegetation(config: TrainConfig) -> bool:
    """Whether the preset's fourth channel is the vegetation map (no saliency net)."""
    return config.saliency.enabled and config.saliency.source == "vegetation"


def build_models(config: TrainConfig, bins: BinSpec = BinSpec()) -> tuple[nn.Module | None, nn.Module]:
    """(saliency net or None, frame-to-action net) of a preset."""
    dtype = compute_dtype(config)
    saliency = None
    if config.saliency.enabled and not uses_vegetation(config):
        saliency = build_saliency(config.saliency.backbone, config.saliency.width, dtype)
    network = build_frame_to_action(
        config.network.arch,
        4 if config.saliency.enabled else 3,
        config.network.head_kind,
        config.network.width,
        bins,
        dtype,
        config.network.pool,
    )
    return saliency, network


def fresh_variables(model: nn.Module, key: jax.Array, in_channels: int, size: int, pretrained: str) -> dict:
    variables = init_variables(model, key, in_channels, size)
    if pretrained:
        variables, report = load_pretrained(model, variables, pretrained)
        print(report)
    return variables


# ------------------------------------------------------------------ steps


def saliency_steps(model: nn.Module, optimizer: optax.GradientTransformation):
    """(train_step, eval_step) of the saliency stage, jitted."""
    from selfcam_jax.nets.pipeline import saliency_input

    def loss_fn(params, state, batch):
        logits, updates = model.apply(
            {"params": params, "batch_stats": state.batch_stats},
            saliency_input(batch["frames"]),
            train=True,
            mutable=["batch_stats"],
        )
        return losses.edge_hold_loss(logits, batch["mask"]), updates["batch_stats"]

    @jax.jit
    def train_step(state: TrainState, batch):
        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, batch)
        return applied(optimizer, state, grads, stats), loss

    @jax.jit
    def eval_step(state: TrainState, batch):
        logits = model.apply(state_variables(state), saliency_input(batch["frames"]), train=False)
        maps = jax.nn.sigmoid(logits)
        return (losses.edge_hold_loss(logits, batch["mask"]), jnp.mean(jnp.abs(maps - batch["mask"]), axis=(1, 2, 3)))

    return train_step, eval_step


def targets_for(batch, head_kind: str, bins: BinSpec):
    make = encode if head_kind == "classification" else regression_targets
    return make(batch["dx"], batch["dy"], batch["dz"], bins)


def action_steps(
    model: SaliencyAugmentedNet, optimizer: optax.GradientTransformation, head_kind: str, weights: dict, bins: BinSpec
):
    """(train_step, eval_step) of the frame-to-action stage, jitted. The
    saliency variables are an argument, never differentiated (frozen)."""
    loss_of = losses.classification_loss if head_kind == "classification" else losses.regression_loss
    weights = {k: jnp.asarray(v) for k, v in weights.items()}

    def loss_fn(params, state, saliency_vars, batch, key):
        x, _ = model.inputs({"saliency": saliency_vars}, batch["frames"])
        outputs, updates = model.network.apply(
            {"params": params, "batch_stats": state.batch_stats},
            x,
            train=True,
            mutable=["batch_stats"],
            rngs={"dropout": key},
        )
        return loss_of(outputs, targets_for(batch, head_kind, bins), weights), updates["batch_stats"]

    @jax.jit
    def train_step(state: TrainState, saliency_vars, batch, key):
        key = jax.random.fold_in(key, state.step)
        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, saliency_vars, batch, key)
        return applied(optimizer, state, grads, stats), loss

    @jax.jit
    def eval_step(state: TrainState, saliency_vars, batch):
        variables = {"saliency": saliency_vars, "network": state_variables(state)}
        outputs, produced = model.apply(variables, batch["frames"])
        return loss_of(outputs, targets_for(batch, head_kind, bins), weights), outputs, produced

    return train_step, eval_step


# ------------------------------------------------------------------ loops


@dataclass
class Stage:
    """One training stage: its epochs, how to run one, and which epoch is best."""

    name: str
    epochs: int
    run_epoch: Callable[[TrainState, int], tuple[TrainState, dict]]
    score_key: str
    higher_is_better: bool

    def better(self, row: dict, best: float | None) -> bool:
        if best is None:
            return True
        return row[self.score_key] > best if self.higher_is_better else row[self.score_key] < best


def run_stage(
    stage: Stage, state: TrainState, run: Path, history: list[dict], best_folder: Path, stop_after: int | None = None
) -> tuple[TrainState, list[dict]]:
    """Epochs of one stage from the last checkpoint on; the best epoch's
    variables are kept in ``best_folder``. ``stop_after`` ends the process's
    work after that many epochs (what a kill does, for tests)."""
    checkpoints = Checkpoints(run / "checkpoints" / stage.name)
    start, best = 0, None
    if (latest := checkpoints.latest()) is not None:
        state, meta = checkpoints.restore(latest, state)
        start, best, history = latest, meta["best"], meta["history"]
        print(f"{stage.name}: resumed after epoch {latest}")
    done = 0
    for epoch in range(start + 1, stage.epochs + 1):
        if stop_after is not None and done >= stop_after:
            break
        state, row = stage.run_epoch(state, epoch)
        row = {"stage": stage.name, "epoch": epoch, **row}
        if stage.better(row, best):
            best = row[stage.score_key]
            save_variables(best_folder, state_variables(state))
        row["best"] = best
        history = [*history, row]
        checkpoints.save(epoch, state, {"best": best, "history": history})
        write_metrics(run, history)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        done += 1
    checkpoints.close()
    return state, history


def iterate(batches: Batches, placement: Placement, desc: str, quiet: bool) -> Iterable[dict]:
    bar = tqdm(batches, desc=desc, unit="batch", leave=False, disable=quiet, dynamic_ncols=True)
    for local in bar:
        yield bar, placement.put_batch(local)


def evaluate_saliency(eval_step, state, examples, pipeline: PipelineConfig, placement, quiet):
    losses_, errors = [], []
    batches = padded_eval_batches(examples, pipeline, placement, with_mask=True)
    for _, batch in iterate(batches, placement, "saliency val", quiet):
        loss, mae = eval_step(state, batch)
        losses_.append(float(loss))
        errors.append(np.asarray(mae))
    mae = np.concatenate(errors)[: len(examples)]
    return float(np.mean(losses_)), float(np.mean(mae))


def padded_eval_batches(
    examples: list[Example], pipeline: PipelineConfig, placement: Placement, with_mask: bool = False
) -> Batches:
    """Evaluation batches in order; the examples are padded (by repeating the
    last) to whole batches so that every batch splits evenly over the devices."""
    size = pipeline.batch_size
    padded = examples + [examples[-1]] * (-len(examples) % size)
    return Batches(padded, pipeline, train=False, with_mask=with_mask, shard=shard_of_process(), drop_last=True)


def predict_examples(
    eval_step, state, saliency_vars, examples, pipeline, placement, quiet, head_kind: str
) -> tuple[float, Predictions]:
    """Validation loss and the predictions of every example (in order)."""
    losses_, outputs_, produced_, labels = [], [], [], []
    batches = padded_eval_batches(examples, pipeline, placement)
    for _, batch in iterate(batches, placement, "val", quiet):
        loss, outputs, produced = eval_step(state, saliency_vars, batch)
        losses_.append(float(loss))
        outputs_.append(jax.tree.map(np.asarray, outputs))
        produced_.append(np.asarray(produced))
        labels.append({k: np.asarray(batch[k]) for k in ("dx", "dy", "dz")})
    n = len(examples)
    outputs = {k: np.concatenate([o[k] for o in outputs_])[:n] for k in outputs_[0]}
    truth = {k: np.concatenate([b[k] for b in labels])[:n] for k in labels[0]}
    predictions = Predictions.from_outputs(
        outputs, truth["dx"], truth["dy"], truth["dz"], np.concatenate(produced_)[:n], head_kind
    )
    return float(np.mean(losses_)), predictions


# ------------------------------------------------------------------ the whole run


@dataclass(frozen=True)
class RunOptions:
    quiet: bool = False
    stop_after_epochs: int | None = None  # stop (as if killed) after this many epochs in this call
    max_examples: int | None = None  # use only the first N train / val examples (smoke tests)


def pipeline_for(config: TrainConfig, batch_size: int, bins: BinSpec) -> PipelineConfig:
    d = config.data
    return PipelineConfig(
        image_size=d.image_size,
        batch_size=batch_size,
        oversample_plants=d.oversample_plants,
        workers=d.workers,
        seed=d.seed,
        augment=config.augment,
        bins=bins,
    )


def prepare_run_folder(run: Path, config: TrainConfig) -> None:
    """A new run folder, or the same run again (a restart): refuse a folder
    that holds a run of another config."""
    run.mkdir(parents=True, exist_ok=True)
    written = run / "config.toml"
    text = config_to_toml(config)
    if written.is_file() and config_from_toml_text(written.read_text(), written) != config:
        raise bad_input(
            written,
            "this run folder holds a run of another config; use a new --out folder or the same config to resume",
        )
    if jax.process_index() == 0:
        atomic_write_text(written, text)


def split_data(config: TrainConfig, options: RunOptions) -> tuple[list[Example], list[Example]]:
    if not config.data.labels:
        raise bad_input("config", "no labels CSV: set [data] labels or pass --labels", key="labels")
    examples = load_examples(config.data.labels)
    train, val = object_split(examples, config.data.val_fraction, config.data.seed)
    if options.max_examples:
        train, val = train[: options.max_examples], val[: options.max_examples]
    if not train or not val:
        raise bad_input(
            config.data.labels, f"the object-level split left {len(train)} train and {len(val)} val images; need both"
        )
    return train, val


def train(
    config: TrainConfig, run: Path, options: RunOptions = RunOptions(), placement: Placement | None = None
) -> dict:
    """Both stages; returns model.json's content. Re-running on the same run
    folder resumes where the last call stopped."""
    placement = placement or Placement.all_devices()
    bins = BinSpec()
    run = Path(run)
    prepare_run_folder(run, config)
    train_examples, val_examples = split_data(config, options)
    print(
        f"{len(train_examples)} train / {len(val_examples)} val images "
        f"({len({e.object_id for e in train_examples})} / {len({e.object_id for e in val_examples})} "
        f"objects) on {placement.devices} device(s): {jax.devices()[0].platform}",
        flush=True,
    )
    saliency, network = build_models(config, bins)
    key = jax.random.key(config.train.seed)
    saliency_key, network_key, dropout_key = jax.random.split(key, 3)
    history: list[dict] = []
    saliency_vars = None
    if saliency is not None and config.saliency.from_run:
        saliency_vars = reuse_saliency(
            Path(config.saliency.from_run), saliency, saliency_key, config.data.image_size, placement
        )
    elif saliency is not None:
        saliency_vars, history = train_saliency(
            config, saliency, saliency_key, train_examples, val_examples, run, placement, options, bins
        )
        if saliency_vars is None:  # stopped early
            return {}
    model = SaliencyAugmentedNet(network, saliency, vegetation=uses_vegetation(config))
    state, history, finished = train_action(
        config,
        model,
        saliency_vars,
        network_key,
        dropout_key,
        train_examples,
        val_examples,
        run,
        placement,
        options,
        history,
        bins,
    )
    if not finished:
        return {}
    source_width = int(np.median([e.width for e in train_examples]))
    return export_model(config, run, model, saliency_vars, history, source_width)


def train_saliency(config, saliency, key, train_examples, val_examples, run, placement, options, bins):
    cfg = config.saliency
    check_batch_size(cfg.batch_size, placement, "[saliency] batch_size")
    pipeline = pipeline_for(config, cfg.batch_size, bins)
    steps = len(Batches(train_examples, pipeline))
    optimizer = sgd(cfg.lr, cfg.momentum, cfg.epochs, steps, config.train.decay_at, config.train.decay)
    variables = fresh_variables(saliency, key, 3, config.data.image_size, cfg.pretrained)
    state = placement.put_state(new_state(variables, optimizer))
    train_step, eval_step = saliency_steps(saliency, optimizer)

    def run_epoch(state, epoch):
        started, total = time.perf_counter(), []
        batches = Batches(train_examples, pipeline, epoch, with_mask=True, shard=shard_of_process())
        for bar, batch in iterate(batches, placement, f"saliency {epoch}/{cfg.epochs}", options.quiet):
            state, loss = train_step(state, batch)
            total.append(loss)
            if len(total) % 10 == 0:
                bar.set_postfix(loss=f"{float(loss):.4f}")
        val_loss, mae = evaluate_saliency(eval_step, state, val_examples, pipeline, placement, options.quiet)
        return state, {
            "train_loss": float(np.mean(jax.device_get(total))),
            "val_loss": val_loss,
            "val_mae": mae,
            "seconds": time.perf_counter() - started,
        }

    # Kept by validation loss, the PFA authors' choice: the MAE rewards a blank map
    # when subjects cover a few per cent of the frame.
    stage = Stage("saliency", cfg.epochs, run_epoch, "val_loss", higher_is_better=False)
    best_folder = run / "saliency_best"
    state, history = run_stage(stage, state, run, [], best_folder, options.stop_after_epochs)
    if sum(r["stage"] == "saliency" for r in history) < cfg.epochs:
        return None, history
    return placement.put_state(load_variables(best_folder, state_variables(state))), history


def reuse_saliency(run: Path, saliency: nn.Module, key: jax.Array, size: int, placement: Placement) -> Any:
    """Another run's kept saliency net (it must have the same architecture)."""
    folder = run / "saliency_best"
    if not folder.is_dir():
        raise bad_input(run, "no trained saliency net (saliency_best/) in this run folder", key="[saliency] from_run")
    like = init_variables(saliency, key, 3, size)
    try:
        return placement.put_state(load_variables(folder, like))
    except ValueError as error:
        raise bad_input(folder, f"does not fit the preset's saliency net: {error}", key="[saliency] from_run") from None


def train_action(
    config, model, saliency_vars, key, dropout_key, train_examples, val_examples, run, placement, options, history, bins
):
    cfg = config.train
    check_batch_size(config.data.batch_size, placement, "[data] batch_size")
    pipeline = pipeline_for(config, config.data.batch_size, bins)
    first_epoch = Batches(train_examples, pipeline, epoch=1)
    optimizer = sgd(cfg.lr, cfg.momentum, cfg.epochs, len(first_epoch), cfg.decay_at, cfg.decay)
    # Class weights from the labels the training batches carry (zoom crops included).
    weights = losses.class_weights(*first_epoch.labels(), bins)
    if cfg.max_class_weight:
        # A class seen a handful of times gets a weight near 100, and those few
        # frames then dominate every gradient they are in.
        weights = {k: np.minimum(v, cfg.max_class_weight) for k, v in weights.items()}
    variables = fresh_variables(
        model.network, key, model.in_channels, config.data.image_size, config.network.pretrained
    )
    state = placement.put_state(new_state(variables, optimizer))
    train_step, eval_step = action_steps(model, optimizer, config.network.head_kind, weights, bins)
    dropout_key = placement.put_state(dropout_key)

    def run_epoch(state, epoch):
        started, total = time.perf_counter(), []
        batches = Batches(train_examples, pipeline, epoch, shard=shard_of_process())
        for bar, batch in iterate(batches, placement, f"train {epoch}/{cfg.epochs}", options.quiet):
            state, loss = train_step(state, saliency_vars, batch, dropout_key)
            total.append(loss)
            if len(total) % 10 == 0:
                bar.set_postfix(loss=f"{float(loss):.4f}")
        val_loss, predictions = predict_examples(
            eval_step, state, saliency_vars, val_examples, pipeline, placement, options.quiet, config.network.head_kind
        )
        metrics = direction_metrics(predictions)
        return state, {
            "train_loss": float(np.mean(jax.device_get(total))),
            "val_loss": val_loss,
            **{f"val_{k}": v for k, v in metrics.items()},
            "seconds": time.perf_counter() - started,
        }

    stage = Stage("action", cfg.epochs, run_epoch, "val_model_accuracy", higher_is_better=True)
    state, history = run_stage(stage, state, run, history, run / "action_best", options.stop_after_epochs)
    return state, history, sum(r["stage"] == "action" for r in history) >= cfg.epochs


def export_model(
    config: TrainConfig, run: Path, model: SaliencyAugmentedNet, saliency_vars, history: list[dict], source_width: int
) -> dict:
    """model/: the best epoch's frame-to-action variables and the frozen
    saliency variables, described by model.json. ``source_width``: how wide
    the training images are (the policy matches rig frames to it)."""
    variables = {"network": load_variables(run / "action_best")}
    if saliency_vars is not None:
        variables["saliency"] = jax.device_get(saliency_vars)
    best = max((r for r in history if r["stage"] == "action"), key=lambda r: r["val_model_accuracy"])
    description = {
        "format": MODEL_FORMAT,
        "model_id": f"{config.name}-{int(time.time())}",
        "name": config.name,
        "arch": config.network.arch,
        "width": config.network.width,
        "head_kind": config.network.head_kind,
        "pool": config.network.pool,
        "in_channels": model.in_channels,
        "image_size": config.data.image_size,
        "source_width": source_width,
        "augment": dataclasses.asdict(config.augment),
        "pretrained": bool(config.network.pretrained or config.saliency.pretrained),
        "saliency": dataclasses.asdict(config.saliency) if config.saliency.enabled else None,
        "bins": {"x_bins": BinSpec().x_bins, "y_bins": BinSpec().y_bins, "zoom_max": BinSpec().zoom_max},
        "best_epoch": best["epoch"],
        "val": {k: v for k, v in best.items() if k.startswith("val_")},
    }
    write_metrics(run, history)
    write_model(run, variables, description)
    return description
