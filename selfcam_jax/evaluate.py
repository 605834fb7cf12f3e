"""Evaluation (thesis 4.3 and chapter 6): the Table 6.1 row of a model on a
labelled set, the same split by "saliency map produced" (thesis 6.2) and by
subset (cluttered, uncluttered, plants), by how far the subject is off
centre, and a confusion matrix per direction head; Markdown and JSON reports.

What is scored is the **policy** the night runs: every frame goes through
``LearnedPolicy.decide_batch`` (the policy's own resize, mirror averaging,
settling and zoom-range cut; ``selfcam_jax.decode``), the zoom crop level
standing for the rig's zoom level. The **network**'s raw heads on the same
frames (no mirror, no settling) stand beside it, named as such.

Metrics: **model accuracy** = share of frames with the pan or the tilt
direction right (or both); **X / Y accuracy** = pan / tilt direction right;
**X_mag, Y_mag, Zoom RMSE** in bins between the signed predicted bin
(direction × bin) and the signed true bin (a "none" direction is bin 0);
**inference time** = median seconds per frame of the policy (resize, saliency,
network, mirror, decode) called on one frame at a time with its zoom level,
as the night loop calls it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from selfcam_jax.action import Action
from selfcam_jax.binning import DIRECTION_HEADS, BinSpec, direction_sign, encode, magnitude_bin, predictions

DIRECTION_NAMES = ("negative", "none", "positive")
TABLE_HEADER = (
    "| model | saliency | transfer | images | model acc. | X acc. | Y acc. | "
    "X_mag RMSE | Y_mag RMSE | Zoom RMSE | inference (s) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|"
)


@dataclass(frozen=True)
class Predictions:
    """Per-frame predicted and true head values: direction classes 0/1/2 and
    magnitude bins (x, y) or zoom steps."""

    predicted: dict[str, np.ndarray]
    true: dict[str, np.ndarray]
    produced: np.ndarray  # the saliency map survived the threshold
    offsets: np.ndarray  # N×2: the true (dx, dy)

    @classmethod
    def from_outputs(
        cls,
        outputs: Mapping[str, np.ndarray],
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        produced: np.ndarray,
        head_kind: str,
        bins: BinSpec = BinSpec(),
    ) -> Predictions:
        chosen = {k: np.asarray(v) for k, v in predictions(outputs, head_kind).items()}
        if head_kind == "regression":  # scalar magnitudes -> the bins they fall in
            chosen["pan_mag"] = magnitude_bin(chosen["pan_mag"], bins.x_bins)
            chosen["tilt_mag"] = magnitude_bin(chosen["tilt_mag"], bins.y_bins)
            chosen["zoom_mag"] = np.clip(np.round(chosen["zoom_mag"]), 0, bins.zoom_max).astype(np.int32)
        return cls(chosen, _true_classes(dx, dy, dz, bins), np.asarray(produced, bool), _offsets(dx, dy))

    @classmethod
    def from_actions(
        cls,
        actions: list[Action],
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        produced: np.ndarray,
        bins: BinSpec = BinSpec(),
    ) -> Predictions:
        """The policy's Actions as head values: its directions, and the bins
        its moves fall in (a settled axis is direction "none", bin 0)."""

        def column(name: str) -> np.ndarray:
            return np.array([getattr(action, name) for action in actions])

        chosen = {
            "pan_dir": column("pan_dir") + 1,
            "tilt_dir": column("tilt_dir") + 1,
            "zoom_dir": column("zoom_dir") + 1,
            "pan_mag": magnitude_bin(column("dx"), bins.x_bins),
            "tilt_mag": magnitude_bin(column("dy"), bins.y_bins),
            "zoom_mag": np.clip(np.abs(column("dz")), 0, bins.zoom_max).astype(np.int32),
        }
        return cls(
            {k: v.astype(np.int32) for k, v in chosen.items()},
            _true_classes(dx, dy, dz, bins),
            np.asarray(produced, bool),
            _offsets(dx, dy),
        )

    def __len__(self) -> int:
        return int(self.produced.shape[0])

    def select(self, keep: np.ndarray) -> Predictions:
        keep = np.asarray(keep, bool)
        return Predictions(
            {k: v[keep] for k, v in self.predicted.items()},
            {k: v[keep] for k, v in self.true.items()},
            self.produced[keep],
            self.offsets[keep],
        )

    def signed_bins(self, head: str, which: str) -> np.ndarray:
        """direction sign × magnitude bin of one axis (pan, tilt, zoom)."""
        values = self.predicted if which == "predicted" else self.true
        return direction_sign(values[f"{head}_dir"]) * values[f"{head}_mag"]


def _true_classes(dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, bins: BinSpec) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in encode(np.asarray(dx), np.asarray(dy), np.asarray(dz), bins).items()}


def _offsets(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    return np.stack([np.asarray(dx, np.float64), np.asarray(dy, np.float64)], axis=-1).reshape(-1, 2)


OFFSET_EDGES = (0.0, 0.05, 0.1, 0.2, 0.4)  # |offset| bands of the "by offset" rows (the last one is open)


def by_offset(p: Predictions) -> list[dict[str, float | None]]:
    """Pan and tilt direction accuracy, and how often the policy says "none",
    by how far the subject is off centre on that axis. The loop's last moves
    are all near the centre: a net that is right far out and says "none" at
    0.1 never ends centred, whatever its overall accuracy."""
    rows = []
    for low, high in zip(OFFSET_EDGES, (*OFFSET_EDGES[1:], np.inf)):
        row: dict[str, float | None] = {"from": low, "to": None if np.isinf(high) else high}
        for axis, head, column in (("x", "pan_dir", 0), ("y", "tilt_dir", 1)):
            inside = (np.abs(p.offsets[:, column]) >= low) & (np.abs(p.offsets[:, column]) < high)
            predicted, true = p.predicted[head][inside], p.true[head][inside]
            row[f"{axis}_images"] = int(inside.sum())  # no frames: the shares are None (JSON null)
            row[f"{axis}_accuracy"] = float(np.mean(predicted == true)) if predicted.size else None
            row[f"{axis}_says_none"] = float(np.mean(predicted == 1)) if predicted.size else None
        rows.append(row)
    return rows


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a.astype(np.float64) - b) ** 2))) if a.size else float("nan")


def direction_metrics(p: Predictions) -> dict[str, float]:
    """The Table 6.1 numbers (without inference time) of a set of predictions."""
    if len(p) == 0:
        return {"images": 0}
    right = {h: p.predicted[h] == p.true[h] for h in DIRECTION_HEADS}
    return {
        "images": len(p),
        "model_accuracy": float(np.mean(right["pan_dir"] | right["tilt_dir"])),
        "x_accuracy": float(np.mean(right["pan_dir"])),
        "y_accuracy": float(np.mean(right["tilt_dir"])),
        "zoom_accuracy": float(np.mean(right["zoom_dir"])),
        "both_accuracy": float(np.mean(right["pan_dir"] & right["tilt_dir"])),
        "x_mag_rmse": _rmse(p.signed_bins("pan", "predicted"), p.signed_bins("pan", "true")),
        "y_mag_rmse": _rmse(p.signed_bins("tilt", "predicted"), p.signed_bins("tilt", "true")),
        "zoom_rmse": _rmse(p.signed_bins("zoom", "predicted"), p.signed_bins("zoom", "true")),
        "saliency_produced": float(np.mean(p.produced)),
    }


def confusion(p: Predictions, head: str) -> list[list[int]]:
    """3×3 counts, rows = true direction, columns = predicted (negative, none, positive)."""
    matrix = np.zeros((3, 3), int)
    np.add.at(matrix, (p.true[head], p.predicted[head]), 1)
    return matrix.tolist()


def report(
    p: Predictions,
    kinds: Mapping[str, np.ndarray],
    inference_s: float,
    model: Mapping[str, object],
    network: Predictions | None = None,
) -> dict:
    """Everything ``selfcam eval`` writes: overall row, saliency split, subset
    rows (``kinds``: name -> which frames) and confusion matrices of ``p``
    (the policy's), and the overall row of the raw ``network`` when given."""
    rows = {"all": direction_metrics(p)}
    rows["all"]["inference_s"] = inference_s
    split = {
        "saliency map produced": direction_metrics(p.select(p.produced)),
        "no saliency map": direction_metrics(p.select(~p.produced)),
    }
    subsets = {name: direction_metrics(p.select(keep)) for name, keep in kinds.items() if np.any(keep)}
    result = {
        "model": dict(model),
        "all": rows["all"],
        "by_saliency": split,
        "by_subset": subsets,
        "by_offset": by_offset(p),
        "confusion": {h: confusion(p, h) for h in DIRECTION_HEADS},
    }
    if network is not None:
        result["network"] = direction_metrics(network)
    return result


def table_row(label: str, metrics: Mapping[str, float], saliency: str = "", transfer: str = "") -> str:
    if not metrics.get("images"):
        return f"| {label} | {saliency} | {transfer} | 0 | – | – | – | – | – | – | – |"
    inference = metrics.get("inference_s")
    return (
        f"| {label} | {saliency} | {transfer} | {metrics['images']} | "
        f"{metrics['model_accuracy']:.1%} | {metrics['x_accuracy']:.1%} | "
        f"{metrics['y_accuracy']:.1%} | {metrics['x_mag_rmse']:.2f} | {metrics['y_mag_rmse']:.2f} | "
        f"{metrics['zoom_rmse']:.2f} | {'–' if inference is None else f'{inference:.4f}'} |"
    )


OFFSET_HEADER = (
    "| off centre | X images | X acc. | X says none | Y images | Y acc. | Y says none |\n|---|---|---|---|---|---|---|"
)


def offset_row(row: Mapping[str, float | None]) -> str:
    band = f"{row['from']:g} and more" if row["to"] is None else f"{row['from']:g}–{row['to']:g}"

    def share(value: float | None) -> str:
        return "–" if value is None else f"{value:.0%}"

    cells = [
        f"{row[f'{axis}_images']} | {share(row[f'{axis}_accuracy'])} | {share(row[f'{axis}_says_none'])}"
        for axis in ("x", "y")
    ]
    return f"| {band} | " + " | ".join(cells) + " |"


def markdown(result: Mapping) -> str:
    model = result["model"]
    saliency = "yes" if model.get("saliency") else "no"
    transfer = "yes" if model.get("transfer") else "no"
    lines = [
        f"# Evaluation of {model.get('name', 'model')} ({model.get('model_id', '')})",
        "",
        f"Labels: `{model.get('labels', '')}`, subset `{model.get('subset', '')}`.",
        "",
        TABLE_HEADER,
        table_row(str(model.get("arch", "")), result["all"], saliency, transfer),
    ]
    if "network" in result:
        lines.append(
            table_row(
                f"{model.get('arch', '')}: network (raw heads, no mirror, no settling)",
                result["network"],
                saliency,
                transfer,
            )
        )
    lines += [
        "",
        "The first row is the policy the night runs (mirror averaging, settling, zoom range).",
        "",
        "## Saliency map produced or not (thesis 6.2)",
        "",
        TABLE_HEADER,
    ]
    lines += [table_row(name, m, saliency, transfer) for name, m in result["by_saliency"].items()]
    lines += ["", "## By subset", "", TABLE_HEADER]
    lines += [table_row(name, m, saliency, transfer) for name, m in result["by_subset"].items()]
    lines += ["", "## By offset (how far the subject is off centre on that axis)", "", OFFSET_HEADER]
    lines += [offset_row(row) for row in result["by_offset"]]
    lines += ["", "## Confusion matrices (rows: true, columns: predicted)", ""]
    for head, matrix in result["confusion"].items():
        lines += [f"**{head}**", "", "| true \\ predicted | " + " | ".join(DIRECTION_NAMES) + " |", "|---|---|---|---|"]
        lines += [f"| {DIRECTION_NAMES[i]} | " + " | ".join(str(c) for c in row) + " |" for i, row in enumerate(matrix)]
        lines.append("")
    return "\n".join(lines)


def time_policy(policy, frames: list[np.ndarray], levels: list[int | None] | None = None, repeats: int = 1) -> float:
    """Median seconds per single-frame call (after one warm-up call), each
    frame given its zoom level as the night loop gives the rig's."""
    levels = levels or [None] * len(frames)
    policy(frames[0], levels[0])
    times = []
    for _ in range(repeats):
        for frame, level in zip(frames, levels, strict=True):
            started = time.perf_counter()
            policy(frame, level)
            times.append(time.perf_counter() - started)
    return float(np.median(times))


def write_report(result: Mapping, out_prefix: Path) -> tuple[Path, Path]:
    from rig.files import atomic_write_text

    json_path, md_path = out_prefix.with_suffix(".json"), out_prefix.with_suffix(".md")
    atomic_write_text(json_path, json.dumps(result, indent=1) + "\n")
    atomic_write_text(md_path, markdown(result) + "\n")
    return json_path, md_path


def subset_kinds(examples, dataset_dir: Path) -> dict[str, np.ndarray]:
    """Which frames are plants, and (where the data set's recipe.json says
    which scenes are cluttered) which are cluttered / uncluttered."""
    from selfcam_jax.data import scene_kinds

    kinds = scene_kinds(dataset_dir)
    found = {
        "plants": np.array([e.is_plant for e in examples]),
        "objects": np.array([not e.is_plant for e in examples]),
    }
    for kind in ("cluttered", "uncluttered"):
        found[kind] = np.array([kinds.get(e.scene_id) == kind for e in examples])
    return found


def evaluate_policy(
    policy,
    labels: str | Path,
    subset_name: str = "test",
    batch_size: int = 32,
    timing_frames: int = 20,
    quiet: bool = False,
) -> dict:
    """The full report of a LearnedPolicy on one subset of a labels CSV (module
    doc). Each frame is cut to its evaluation zoom crop (no random
    augmentation; the level seeded per image, as for validation) and handed
    to the policy with that level as the rig's, in batches."""
    from selfcam_jax.data import (
        AugmentConfig,
        Batches,
        PipelineConfig,
        centre_crop,
        load_examples,
        read_image,
        subset,
    )
    from validation.problems import bad_input

    examples = subset(load_examples(labels), subset_name)
    if not examples:
        raise bad_input(labels, f"no rows with subset = {subset_name!r}", key="subset", value=subset_name)
    augment = AugmentConfig(**policy.description.get("augment", {}))
    pipeline = PipelineConfig(image_size=policy.image_size, batch_size=batch_size, augment=augment, bins=policy.bins)
    draws = Batches(examples, pipeline, train=False).draws()  # in order: one per example
    actions, outputs, produced = _decide_all(policy, examples, draws, batch_size, f"eval {subset_name}", quiet)
    truth = [np.array([getattr(d, k) for d in draws]) for k in ("dx", "dy", "dz")]
    network = Predictions.from_outputs(outputs, *truth, produced, policy.head_kind, policy.bins)
    timed = range(min(len(examples), max(1, timing_frames)))
    frames = [centre_crop(read_image(examples[i].image), draws[i].level) for i in timed]
    model = {
        **{k: policy.description.get(k) for k in ("name", "model_id", "arch", "width", "head_kind", "image_size")},
        "saliency": bool(policy.description.get("saliency")),
        "transfer": bool(policy.description.get("pretrained")),
        "labels": str(labels),
        "subset": subset_name,
    }
    return report(
        Predictions.from_actions(actions, *truth, produced, policy.bins),
        subset_kinds(examples, Path(labels).parent),
        time_policy(policy, frames, [draws[i].level for i in timed]),
        model,
        network,
    )


def _decide_all(
    policy, examples, draws, batch_size: int, desc: str, quiet: bool
) -> tuple[list[Action], dict[str, np.ndarray], np.ndarray]:
    """The policy's Actions, the network's head outputs and "saliency
    produced" for every example, each cut to its draw's zoom crop."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    from selfcam_jax.data import centre_crop, read_image

    actions, outputs, produced = [], [], []
    with ThreadPoolExecutor(2) as pool:  # OpenCV decodes with the GIL released
        for start in tqdm(range(0, len(examples), batch_size), desc=desc, unit="batch", disable=quiet):
            chunk = range(start, min(start + batch_size, len(examples)))
            frames = list(pool.map(lambda i: centre_crop(read_image(examples[i].image), draws[i].level), chunk))
            decided, out, found, _ = policy.decide_batch(frames, [draws[i].level for i in chunk])
            actions += decided
            outputs.append(out)
            produced.append(found)
    return actions, {k: np.concatenate([o[k] for o in outputs]) for k in outputs[0]}, np.concatenate(produced)
