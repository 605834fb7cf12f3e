"""The flywheel's second half (docs/flywheel.md, "Fine-tuning, promotion and
rollback"): fine-tune the model in use on the rig's own labelled pairs, score
the old and the new model on plants and a night that never trained, promote
the new one only when it is better on both, and keep every model so that a
promotion can be rolled back.

The model registry lives in the site's state folder::

    <state>/models/registry.json     which model is current, and every model's record
    <state>/models/<model_id>/       one fine-tuned model folder each (model.json, model/)
    <state>/replay/                  the simulated replay set, made once when [flywheel] replay_labels = ""
    <state>/flywheel.lock            held while a fine-tune runs

A fine-tune also holds the rig lock (``rig.lock``), as a night does: the two
never overlap, and a night that comes waits for it (the service stops it
first, scheduler/flywheel_job.py).

``current`` null means the model shipped with selfcam. registry.json is
rewritten atomically and only after a model folder is complete, so a
fine-tune stopped or killed at any moment leaves the registry, and with it the
model the nights use, as they were.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.files import atomic_write_text
from scheduler.locks import RIG_LOCK, exclusive
from scheduler.runner import state_dir
from scheduler.site import Site
from selfcam_data.labels import LabelRow, read_labels, write_labels
from selfcam_data.layout import LABELS_CSV, resolve_image
from validation.problems import bad_input
from validation.toml import resolve

REGISTRY_FORMAT = 1
MODELS = "models"
REGISTRY_JSON = "registry.json"
REPLAY = "replay"
FLYWHEEL_LOCK = "flywheel.lock"
PAIRS = "pairs"
HELD_OUT_PLANT_SHARE = 0.25  # of the plant ids; at least one plant
SPLIT_SEED = "selfcam-flywheel"  # fixes which plants are held out, night after night
REPLAY_IMAGES = 300
SCORES = ("model_accuracy", "x_accuracy", "y_accuracy")


# ------------------------------------------------------------------ the registry


@dataclass
class Registry:
    """registry.json: the current model_id (None = the shipped model) and every model's record."""

    current: str | None = None
    models: dict[str, dict[str, Any]] = field(default_factory=dict)

    def folder(self, root: Path, model_id: str) -> Path:
        return root / self.models[model_id]["path"]

    def to_json(self) -> dict:
        return {"format": REGISTRY_FORMAT, "current": self.current, "models": self.models}


def models_dir(site: Site) -> Path:
    return state_dir(site) / MODELS


def load_registry(site: Site) -> Registry:
    path = models_dir(site) / REGISTRY_JSON
    if not path.is_file():
        return Registry()
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise bad_input(path, f"not valid JSON: {error}") from None
    if not isinstance(data, dict) or data.get("format") != REGISTRY_FORMAT or not isinstance(data.get("models"), dict):
        raise bad_input(path, f"not a selfcam model registry (format {REGISTRY_FORMAT})")
    registry = Registry(data.get("current"), data["models"])
    if registry.current is not None and registry.current not in registry.models:
        raise bad_input(path, "names a current model it has no record of", key="current", value=registry.current)
    return registry


def save_registry(site: Site, registry: Registry) -> None:
    atomic_write_text(models_dir(site) / REGISTRY_JSON, json.dumps(registry.to_json(), indent=1) + "\n")


def current_model_folder(site: Site) -> Path | None:
    """The folder of the registry's current model; None when it is the shipped one."""
    registry = load_registry(site)
    return None if registry.current is None else registry.folder(models_dir(site), registry.current)


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def _record(folder: Path, description: dict, promoted: bool, replaced: str | None, heldout: dict) -> dict:
    return {
        "path": folder.name,
        "parent": description.get("parent"),
        "created": _now(),
        "promoted": promoted,
        "replaced": replaced if promoted else None,  # what was current when it was promoted
        "heldout": heldout,
        "flywheel": description.get("flywheel"),
    }


def adopt(site: Site, source: Path) -> str:
    """Copy a trained model folder (model/, model.json, config.toml) into the
    registry and make it current: a model trained elsewhere becomes the one
    the nights use and the flywheel fine-tunes next."""
    from selfcam_jax.checkpoint import MODEL_JSON, VARIABLES, read_description
    from selfcam_jax.finetune import CONFIG_TOML, PARTIAL_PREFIX

    try:
        description = read_description(Path(source))
    except FileNotFoundError as error:
        raise bad_input(source, str(error)) from None
    model_id = str(description["model_id"])
    root = models_dir(site)
    with _flywheel_lock(site):
        registry = load_registry(site)
        if model_id in registry.models:
            raise bad_input(source, "a model with this model_id is in the registry already", value=model_id)
        _remove_leftovers(site, registry)
        partial = root / f"{PARTIAL_PREFIX}{model_id}"
        partial.mkdir()
        shutil.copytree(Path(source) / VARIABLES, partial / VARIABLES)
        for name in (MODEL_JSON, CONFIG_TOML):
            if (Path(source) / name).is_file():
                shutil.copy2(Path(source) / name, partial / name)
        partial.rename(root / model_id)
        registry.models[model_id] = _record(root / model_id, description, True, registry.current, {})
        registry.current = model_id
        save_registry(site, registry)
    return model_id


def rollback(site: Site) -> str | None:
    """Make the model that the current one replaced current again; returns
    its model_id (None: the shipped model). Bad input when the shipped model
    is in use already."""
    with _flywheel_lock(site):
        registry = load_registry(site)
        if registry.current is None:
            raise bad_input(models_dir(site) / REGISTRY_JSON, "the shipped model is in use: nothing to roll back to")
        record = registry.models[registry.current]
        record["rolled_back"] = _now()
        registry.current = record.get("replaced")
        save_registry(site, registry)
    return registry.current


def describe_registry(site: Site) -> str:
    """--status: the current model and every model's held-out numbers."""
    registry = load_registry(site)
    lines = [f"models: {models_dir(site)}", f"current: {registry.current or 'the shipped model'}"]
    for model_id, record in registry.models.items():
        mark = "*" if model_id == registry.current else " "
        state = "promoted" if record.get("promoted") else "not promoted"
        if record.get("rolled_back"):
            state += f", rolled back {record['rolled_back']}"
        lines.append(f"{mark} {model_id}: {state}; parent {record.get('parent')}; created {record.get('created')}")
        for split, numbers in record.get("heldout", {}).items():
            lines.append(f"    held-out {split} ({numbers['images']} images): {_scores_text(numbers)}")
    return "\n".join(lines)


def _scores_text(numbers: dict) -> str:
    def row(which: str) -> str:
        return " / ".join(f"{numbers[which][k]:.1%}" for k in SCORES)

    return f"model / X / Y accuracy old {row('old')}, new {row('new')}"


def _flywheel_lock(site: Site):
    models_dir(site).mkdir(parents=True, exist_ok=True)
    return exclusive(state_dir(site) / FLYWHEEL_LOCK, "selfcam flywheel")


def _remove_leftovers(site: Site, registry: Registry) -> list[str]:
    """Folders in models/ with no registry record: what a killed run left
    (a fine-tune's temporary folder, or a model killed before it was recorded)."""
    known = {record["path"] for record in registry.models.values()}
    removed = []
    for path in models_dir(site).iterdir():
        if path.is_dir() and path.name not in known:
            shutil.rmtree(path)
            removed.append(path.name)
    return removed


# ------------------------------------------------------------------ the pairs and their split


def gather_pairs(captures: Path) -> list[LabelRow]:
    """Every night's labelled pairs (``<captures>/pairs/<night>/labels.csv``),
    image paths made absolute."""
    folder = captures / PAIRS
    if not folder.is_dir():
        raise bad_input(folder, "no pairs folder: the nights keep pairs only with [flywheel] keep_pairs = true")
    rows = []
    for csv_path in sorted(folder.glob(f"*/{LABELS_CSV}")):
        rows += [dataclasses.replace(r, image=str(resolve_image(csv_path, r.image))) for r in read_labels(csv_path)]
    return rows


@dataclass(frozen=True)
class Split:
    train: list[LabelRow]
    heldout_plants: list[LabelRow]  # every night of the plants that never train
    heldout_night: list[LabelRow]  # the latest night of the plants that train
    plant_ids: list[str]  # the held-out plants
    night: str  # the held-out night


def held_out_plants(plant_ids: Sequence[str]) -> list[str]:
    """A fixed share of the plant ids, in an order only the ids decide (a plant
    held out once is held out every night, unless the roster changes)."""
    order = sorted(set(plant_ids), key=lambda p: hashlib.sha256(f"{SPLIT_SEED}:{p}".encode()).hexdigest())
    return sorted(order[: max(1, round(HELD_OUT_PLANT_SHARE * len(order)))])


def split_pairs(rows: Sequence[LabelRow]) -> Split | str:
    """The split, or why the pairs cannot be split yet."""
    plants = {r.object_id for r in rows}
    if len(plants) < 2:
        return f"pairs of {len(plants)} plant(s): at least 2 are needed (one is held out)"
    held = held_out_plants(sorted(plants))
    training = [r for r in rows if r.object_id not in held]
    nights = sorted({r.scene_id for r in training})
    if len(nights) < 2:
        return f"pairs of {len(nights)} night(s): at least 2 are needed (the latest is held out)"
    latest = nights[-1]
    return Split(
        train=[r for r in training if r.scene_id != latest],
        heldout_plants=[r for r in rows if r.object_id in held],
        heldout_night=[r for r in training if r.scene_id == latest],
        plant_ids=held,
        night=latest,
    )


# ------------------------------------------------------------------ the run


@dataclass
class FlywheelOutcome:
    pairs: int = 0
    skipped: str = ""  # why nothing was fine-tuned
    stopped: bool = False  # asked to stop: nothing was changed
    split: Split | None = None
    parent: str = ""
    model_id: str = ""  # the fine-tuned model
    steps: int = 0
    seconds: float = 0.0
    heldout: dict = field(default_factory=dict)
    promoted: bool = False
    removed: list[str] = field(default_factory=list)  # leftovers of a killed run

    def describe(self) -> str:
        if self.stopped:
            return "flywheel: stopped before the end; the registry and the model in use are untouched."
        if self.skipped:
            return f"flywheel: nothing fine-tuned: {self.skipped}."
        split = self.split
        assert split is not None
        numbers = "; ".join(f"held-out {name}: {_scores_text(n)}" for name, n in self.heldout.items())
        verdict = (
            f"promoted: {self.model_id} is the model in use now"
            if self.promoted
            else f"not promoted (not better on both held-out sets): {self.parent} stays in use"
        )
        return (
            f"flywheel: {self.pairs} labelled pairs; {len(split.train)} trained (held out: plants "
            f"{', '.join(split.plant_ids)}, {len(split.heldout_plants)} images; night {split.night} of the "
            f"other plants, {len(split.heldout_night)} images). Fine-tuned {self.parent} into {self.model_id} "
            f"in {self.steps} steps, {self.seconds:.0f} s. {numbers}. {verdict}."
        )


def better(old: dict, new: dict) -> bool:
    """New beats old on one held-out set: a higher model accuracy, or the same
    with higher X + Y accuracy. Equal is not better (the old model stays)."""

    def key(numbers: dict) -> tuple[float, float]:
        return (numbers["model_accuracy"], numbers["x_accuracy"] + numbers["y_accuracy"])

    return key(new) > key(old)


def fine_tune_seconds(site: Site, until: dt.datetime | None, budget_minutes: float | None = None) -> float:
    """min(budget, until − margin − now) in seconds (may be ≤ 0)."""
    seconds = 60.0 * (site.flywheel.budget_minutes if budget_minutes is None else budget_minutes)
    if until is not None:
        if until.tzinfo is None:
            until = until.replace(tzinfo=site.timezone)
        left = until - dt.timedelta(minutes=site.flywheel.margin_minutes) - dt.datetime.now(until.tzinfo)
        seconds = min(seconds, left.total_seconds())
    return seconds


def run_flywheel(
    site: Site,
    *,
    until: dt.datetime | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    progress: bool = True,
    budget_minutes: float | None = None,
    max_steps: int | None = None,
) -> FlywheelOutcome:
    """Fine-tune, evaluate, promote or not (module doc). Raises locks.Busy
    when another flywheel runs for this site, or a night drives the rig."""
    outcome = FlywheelOutcome()
    rows = gather_pairs(site.output)
    outcome.pairs = len(rows)
    if len(rows) < site.flywheel.min_pairs:
        outcome.skipped = (
            f"{len(rows)} labelled pairs in {site.output / PAIRS}, fewer than [flywheel] min_pairs = "
            f"{site.flywheel.min_pairs}"
        )
        return outcome
    split = split_pairs(rows)
    if isinstance(split, str):
        outcome.skipped = split
        return outcome
    outcome.split = split
    with _flywheel_lock(site), exclusive(state_dir(site) / RIG_LOCK, "selfcam flywheel (a fine-tune)"):
        registry = load_registry(site)
        outcome.removed = _remove_leftovers(site, registry)
        _fine_tune_and_judge(site, registry, split, outcome, until, should_stop, progress, budget_minutes, max_steps)
    return outcome


def _fine_tune_and_judge(
    site: Site,
    registry: Registry,
    split: Split,
    outcome: FlywheelOutcome,
    until: dt.datetime | None,
    should_stop: Callable[[], bool],
    progress: bool,
    budget_minutes: float | None,
    max_steps: int | None,
) -> None:
    from selfcam_jax.checkpoint import read_description
    from selfcam_jax.finetune import FinetuneSettings, finetune
    from selfcam_jax.policy import SHIPPED_MODEL_DIR

    root = models_dir(site)
    source = SHIPPED_MODEL_DIR if registry.current is None else registry.folder(root, registry.current)
    description = read_description(source)
    outcome.parent = str(description["model_id"])
    replay = replay_examples(site, description, should_stop, progress)
    if replay is None:
        outcome.stopped = True
        return
    seconds = fine_tune_seconds(site, until, budget_minutes)
    if seconds <= 0:
        outcome.skipped = f"no time left before {until} less [flywheel] margin_minutes = {site.flywheel.margin_minutes}"
        return
    settings = FinetuneSettings(seconds, site.flywheel.replay_share, max_steps, quiet=not progress)
    made = finetune(source, root, _examples(split.train), replay, settings, should_stop)
    if made is None:
        outcome.stopped = should_stop()
        outcome.skipped = "" if outcome.stopped else f"no fine-tune step fitted in {seconds:.0f} s"
        return
    outcome.model_id, outcome.steps, outcome.seconds = made.model_id, made.steps, made.seconds
    try:
        outcome.heldout = {
            "plants": compare_on(source, made.folder, split.heldout_plants, progress),
            "night": compare_on(source, made.folder, split.heldout_night, progress),
        }
    finally:
        if should_stop() or not outcome.heldout:
            shutil.rmtree(made.folder)  # never recorded: as if the run had not happened
    if should_stop():
        outcome.stopped = True
        return
    outcome.promoted = all(better(n["old"], n["new"]) for n in outcome.heldout.values())
    registry.models[made.model_id] = _record(
        made.folder, made.description, outcome.promoted, registry.current, outcome.heldout
    )
    if outcome.promoted:
        registry.current = made.model_id
    save_registry(site, registry)


def _examples(rows: Sequence[LabelRow]) -> list:
    from selfcam_jax.data import Example

    # The rows' image paths are absolute: the CSV they are resolved against does not matter.
    return [Example.from_row(Path(LABELS_CSV), row) for row in rows]


def compare_on(old: Path, new: Path, rows: Sequence[LabelRow], progress: bool) -> dict:
    """Both models' model / X / Y accuracy on ``rows``, by the policy route
    the nights run (``selfcam_jax.evaluate.evaluate_policy``)."""
    from selfcam_jax.evaluate import evaluate_policy
    from selfcam_jax.learned import LearnedPolicy

    with tempfile.TemporaryDirectory(prefix="selfcam-heldout-") as work:
        labels = Path(work) / LABELS_CSV
        write_labels(labels, [dataclasses.replace(r, subset="test", centred_image="") for r in rows])
        scores = {}
        for which, folder in (("old", old), ("new", new)):
            policy = LearnedPolicy.from_checkpoint(folder)
            result = evaluate_policy(policy, labels, "test", timing_frames=1, quiet=not progress)
            scores[which] = {k: result["all"][k] for k in SCORES}
    return {"images": len(rows), "plants": sorted({r.object_id for r in rows}), **scores}


def replay_examples(site: Site, description: dict, should_stop: Callable[[], bool], progress: bool) -> list | None:
    """The replay set: [flywheel] replay_labels, or the simulated plants set
    made once in <state>/replay/; None when stopped while making it."""
    from selfcam_jax.data import load_examples

    if site.flywheel.replay_share == 0:
        return []
    if site.flywheel.replay_labels:
        return load_examples(resolve(site.path, site.flywheel.replay_labels))
    folder = state_dir(site) / REPLAY
    if not (folder / LABELS_CSV).is_file() and not make_replay(folder, description, should_stop, progress):
        return None
    return load_examples(folder / LABELS_CSV)


class _Stopped(Exception):
    """Raised from the synthesiser's progress callback to stop it (it resumes next time)."""


def make_replay(folder: Path, description: dict, should_stop: Callable[[], bool], progress: bool) -> bool:
    """A small simulated plants set at the model's source size; False when stopped."""
    from selfcam_data.synth import synthesise
    from selfcam_data.synth_recipe import SynthRecipe

    width = int(description.get("source_width") or description["image_size"])
    recipe = SynthRecipe(images=REPLAY_IMAGES, seed=1, width=width, height=round(width * 9 / 16), subjects="plants")

    def report(done: int, total: int) -> None:
        if progress:
            print(f"replay set: {done}/{total} images", flush=True)
        if should_stop():
            raise _Stopped

    try:
        synthesise(recipe, folder, progress=report)
    except _Stopped:
        return False
    return True
