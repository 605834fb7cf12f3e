"""A trained model on disk, and orbax checkpoints: what training writes and a
policy loads, kept apart from training itself so that loading a policy
(``selfcam_jax.load_policy``) never imports the training loop.

    FOLDER/model.json    what is needed to rebuild the nets (``model_from_description``)
    FOLDER/model/        orbax: the {"network", "saliency"} variables

``Checkpoints`` keeps a training run's state after every epoch, so a killed
run restarts from its last one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from rig.files import atomic_write_text
from selfcam_jax.binning import BinSpec
from selfcam_jax.fold import fold_model
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, build_saliency, inference_matmul_convs
from validation.problems import bad_input

MODEL_FORMAT = 1
MODEL_JSON = "model.json"
VARIABLES = "model"


def save_variables(folder: Path, variables: Any) -> None:
    """One variable tree as an orbax checkpoint, replacing what was there."""
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(folder.resolve(), jax.device_get(variables), force=True)


def load_variables(folder: Path, like: Any | None = None) -> Any:
    """A variable tree saved by ``save_variables``; shaped and placed like ``like`` when given."""
    with ocp.StandardCheckpointer() as checkpointer:
        if like is None:
            return checkpointer.restore(folder.resolve())
        return checkpointer.restore(folder.resolve(), jax.tree.map(ocp.utils.to_shape_dtype_struct, like))


def write_model(folder: Path, variables: dict, description: dict[str, Any]) -> None:
    """The variables, then model.json (written last: its presence marks a finished model)."""
    save_variables(folder / VARIABLES, variables)
    if jax.process_index() == 0:
        atomic_write_text(folder / MODEL_JSON, json.dumps(description, indent=1) + "\n")


def read_description(folder: Path) -> dict[str, Any]:
    """model.json of a trained model folder; FileNotFoundError when there is none."""
    described = folder / MODEL_JSON
    if not described.is_file():
        raise FileNotFoundError(f"{folder} is not a trained model: no {MODEL_JSON} (train one with `selfcam train`)")
    try:
        return json.loads(described.read_text())
    except json.JSONDecodeError as error:
        raise bad_input(described, f"not valid JSON: {error}") from None


def model_from_description(description: dict[str, Any]) -> SaliencyAugmentedNet:
    bins = BinSpec(**description.get("bins", {}))
    saliency_cfg = description.get("saliency") or {}
    vegetation = saliency_cfg.get("source") == "vegetation"  # absent: trained before the setting, with a net
    saliency = None
    if saliency_cfg and not vegetation:
        saliency = build_saliency(saliency_cfg["backbone"], float(saliency_cfg["width"]))
    network = build_frame_to_action(
        description["arch"],
        int(description["in_channels"]),
        description["head_kind"],
        float(description["width"]),
        bins,
        pool=description.get("pool", "average"),  # models trained before the setting existed average
    )
    return SaliencyAugmentedNet(network, saliency, vegetation=vegetation)


def load_for_inference(folder: Path, description: dict[str, Any]) -> tuple[SaliencyAugmentedNet, dict]:
    """A trained model folder's nets and variables for running a policy:
    BatchNorm folded into the convolutions (``selfcam_jax.fold``), the same
    outputs for fewer passes over the activations, and on a CPU the
    convolutions computed as matrix products (``nets.inference_matmul_convs``)."""
    model, variables = model_from_description(description), load_variables(folder / VARIABLES)
    return fold_model(model, variables, matmul_convs=inference_matmul_convs())


class Checkpoints:
    """Every epoch's training state (orbax), plus a JSON of the history so far."""

    def __init__(self, folder: Path, keep: int = 2):
        self.manager = ocp.CheckpointManager(
            folder.resolve(), options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        )

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def save(self, epoch: int, state: Any, meta: dict) -> None:
        self.manager.save(
            epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
        )
        self.manager.wait_until_finished()

    def restore(self, epoch: int, like: Any) -> tuple[Any, dict]:
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        restored = self.manager.restore(
            epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
        )
        return restored.state, restored.meta

    def close(self) -> None:
        self.manager.close()
