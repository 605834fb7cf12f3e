"""The flywheel's fine-tune, promotion and rollback (docs/flywheel.md): a tiny
model trained here fine-tuned on pairs drawn where their labels say, in the
pairs layout the nights keep (<captures>/pairs/<night>/labels.csv); promotion
judged on held-out plants and a held-out night whose labels the test
chooses; a real `selfcam flywheel` stopped by SIGTERM and killed by SIGKILL;
and a night after a promotion naming the new model in its sidecars."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
from tiny_dataset import draw_frame, drawn_label, make_dataset

from scheduler import flywheel
from scheduler.roster import load_roster
from scheduler.runner import NightRequest, run_night
from scheduler.site import load_site
from selfcam_data.labels import write_labels
from selfcam_jax import load_policy
from selfcam_jax.checkpoint import load_variables
from selfcam_jax.config import load_config
from selfcam_jax.data import load_examples
from selfcam_jax.finetune import FinetuneSettings, finetune
from selfcam_jax.train import RunOptions, train
from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE
from tests.night_sites import small_frames
from validation.problems import BadInput

REPO = Path(__file__).resolve().parents[1]
PLANTS = ["P0", "P1", "P2", "P3"]
NIGHTS = ["2026-12-01", "2026-12-02", "2026-12-03"]
VIEWS = 4
WIDTH, HEIGHT = 160, 90

TINY = """
[data]
labels = "{labels}"
image_size = 32
batch_size = 8
workers = 1

[saliency]
enabled = false

[network]
arch = "resnet18"
width = 0.0625

[train]
epochs = 2
lr = 0.1
decay = 0.5
"""

FLYWHEEL = """
[policy]
name = "learned"
max_steps = 3

[flywheel]
min_pairs = 20
replay_labels = "{replay}"
replay_share = {share}
budget_minutes = 5
"""


@pytest.fixture(scope="module")
def replay_labels(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("replay"), objects=6, views=4, test_objects=1)


@pytest.fixture(scope="module")
def base_model(tmp_path_factory, replay_labels) -> Path:
    """A tiny model trained on the replay set: the model in use before the flywheel."""
    run = tmp_path_factory.mktemp("base")
    preset = run / "tiny.toml"
    preset.write_text(TINY.format(labels=replay_labels))
    train(load_config(preset), run, RunOptions(quiet=True))
    return run


def direction(plant: str, night: str, trained_sign: float) -> float:
    """+1 (subject right of and above the centre) on the held-out plants and
    the held-out night; ``trained_sign`` on the rows that train."""
    held = plant in flywheel.held_out_plants(PLANTS) or night == NIGHTS[-1]
    return 1.0 if held else trained_sign


def write_pairs(captures: Path, trained_sign: float) -> int:
    """Every night's pairs, in the layout the nights keep; returns the count."""
    rng = np.random.default_rng(0)
    count = 0
    for night in NIGHTS:
        folder = captures / "pairs" / night
        rows = []
        for plant in PLANTS:
            sign = direction(plant, night, trained_sign)
            for view in range(VIEWS):
                dx, dy = (sign * float(v) for v in rng.uniform(0.35, 0.7, 2))
                frame, _ = draw_frame(rng, WIDTH, HEIGHT, dx, dy, 10, is_plant=True)
                image = Path("images") / f"{plant}_{view}.png"
                (folder / image).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(folder / image), frame)
                rows.append(drawn_label(dx, dy, WIDTH, HEIGHT, image.as_posix(), plant, night, True, 4, "rig"))
        write_labels(folder / "labels.csv", rows)
        (folder / "provenance.csv").write_text("image\n")
        count += len(rows)
    return count


def make_site(folder: Path, replay: Path, share: float = 0.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "roster.toml").write_text(ROSTER_TEMPLATE)
    site = folder / "site.toml"
    site.write_text(small_frames(SITE_TEMPLATE) + FLYWHEEL.format(replay=replay, share=share))
    return site


def tree_digest(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + path.read_bytes())
    return digest.hexdigest()


def selfcam(*args: str) -> list[str]:
    return [sys.executable, "-m", "scheduler.cli", *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}


# ------------------------------------------------------------------ the fine-tune


def test_finetune_writes_a_new_model_and_leaves_the_old(tmp_path, base_model, replay_labels):
    before = tree_digest(base_model)
    rig = load_examples(make_dataset(tmp_path / "rig", objects=4, views=4, seed=1))
    made = finetune(
        base_model, tmp_path / "models", rig, load_examples(replay_labels), FinetuneSettings(120, 0.5, max_steps=4)
    )
    assert made is not None and made.steps == 4
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == [made.model_id]
    old = json.loads((base_model / "model.json").read_text())
    assert made.description["parent"] == old["model_id"] != made.model_id
    assert made.description["flywheel"]["examples"] == {"rig": len(rig), "replay": 24}
    assert made.description["flywheel"]["batch"] == {"rig": 4, "replay": 4}
    policy = load_policy(made.folder)
    assert policy.model_id == made.model_id
    new_vars, old_vars = (load_variables(f / "model")["network"]["params"] for f in (made.folder, base_model))
    changed = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()), new_vars, old_vars)
    assert max(jax.tree.leaves(changed)) > 0
    assert tree_digest(base_model) == before


def test_a_stopped_finetune_writes_nothing(tmp_path, base_model, replay_labels):
    rig = load_examples(replay_labels)
    calls = []

    def stop_on_third_check() -> bool:
        calls.append(1)
        return len(calls) >= 3

    made = finetune(base_model, tmp_path / "models", rig, [], FinetuneSettings(120, quiet=True), stop_on_third_check)
    assert made is None
    assert not (tmp_path / "models").exists() or not any((tmp_path / "models").iterdir())


# ------------------------------------------------------------------ promotion


def test_better_needs_more_and_a_tie_keeps_the_old():
    old = {"model_accuracy": 0.5, "x_accuracy": 0.4, "y_accuracy": 0.4}
    assert not flywheel.better(old, dict(old))
    assert flywheel.better(old, {**old, "model_accuracy": 0.6, "x_accuracy": 0.0})
    assert flywheel.better(old, {**old, "x_accuracy": 0.5})
    assert not flywheel.better(old, {**old, "model_accuracy": 0.4, "x_accuracy": 1.0})


def test_split_holds_out_plants_and_the_latest_night(tmp_path, replay_labels):
    site = load_site(make_site(tmp_path, replay_labels))
    write_pairs(site.output, 1.0)
    split = flywheel.split_pairs(flywheel.gather_pairs(site.output))
    assert not isinstance(split, str)
    assert split.plant_ids == flywheel.held_out_plants(PLANTS) and len(split.plant_ids) == 1
    assert split.night == NIGHTS[-1]
    assert {r.object_id for r in split.train}.isdisjoint(split.plant_ids)
    assert NIGHTS[-1] not in {r.scene_id for r in split.train}
    assert {r.scene_id for r in split.heldout_night} == {NIGHTS[-1]}
    assert len(split.train) + len(split.heldout_plants) + len(split.heldout_night) == len(PLANTS) * len(NIGHTS) * VIEWS


@pytest.fixture(scope="module")
def promoted_site(tmp_path_factory, base_model, replay_labels) -> tuple[Path, flywheel.FlywheelOutcome]:
    """A site whose pairs all say "right and up": the fine-tune learns what the held-out sets ask."""
    folder = tmp_path_factory.mktemp("better")
    site_path = make_site(folder, replay_labels)
    site = load_site(site_path)
    flywheel.adopt(site, base_model)
    write_pairs(site.output, 1.0)
    return site_path, flywheel.run_flywheel(site, progress=False, max_steps=40)


def test_a_better_model_is_promoted(promoted_site, base_model):
    site_path, outcome = promoted_site
    site = load_site(site_path)
    registry = flywheel.load_registry(site)
    assert outcome.promoted, outcome.describe()
    assert registry.current == outcome.model_id
    record = registry.models[outcome.model_id]
    assert record["promoted"] and record["parent"] == json.loads((base_model / "model.json").read_text())["model_id"]
    for numbers in record["heldout"].values():
        assert flywheel.better(numbers["old"], numbers["new"])
    assert record["heldout"]["plants"]["plants"] == flywheel.held_out_plants(PLANTS)
    assert "promoted" in outcome.describe()
    assert outcome.model_id in flywheel.describe_registry(site)


def test_a_worse_model_is_recorded_not_promoted(tmp_path, base_model, replay_labels):
    """The plants that train say "left and down", the held-out ones "right and up"."""
    site = load_site(make_site(tmp_path, replay_labels))
    base_id = flywheel.adopt(site, base_model)
    write_pairs(site.output, -1.0)
    outcome = flywheel.run_flywheel(site, progress=False, max_steps=40)
    registry = flywheel.load_registry(site)
    assert not outcome.promoted and registry.current == base_id
    record = registry.models[outcome.model_id]
    assert not record["promoted"]
    assert all(n["new"]["model_accuracy"] < n["old"]["model_accuracy"] for n in record["heldout"].values())
    assert (flywheel.models_dir(site) / outcome.model_id / "model.json").is_file()  # kept, not in use


def test_the_night_uses_the_promoted_model(promoted_site):
    site_path, outcome = promoted_site
    site = load_site(site_path)
    roster = load_roster(site.roster_path, site.limits)
    night = dt.date(2026, 12, 10)
    result = run_night(NightRequest(site, roster, night, 9, max_steps=2))
    assert result.results
    sidecars = sorted((site.output / night.isoformat()).glob("*.json"))
    assert sidecars
    assert {json.loads(p.read_text())["model_id"] for p in sidecars} == {outcome.model_id}


# ------------------------------------------------------------------ rollback


def test_rollback_brings_back_the_model_each_promotion_replaced(tmp_path, base_model, replay_labels):
    site = load_site(make_site(tmp_path / "site", replay_labels))
    first = flywheel.adopt(site, base_model)
    second_folder = tmp_path / "second"
    shutil.copytree(base_model / "model", second_folder / "model")
    described = json.loads((base_model / "model.json").read_text())
    (second_folder / "model.json").write_text(json.dumps({**described, "model_id": "second"}))
    assert flywheel.adopt(site, second_folder) == "second"
    assert flywheel.current_model_folder(site).name == "second"
    assert flywheel.rollback(site) == first
    assert load_policy(flywheel.current_model_folder(site)).model_id == first
    assert flywheel.rollback(site) is None  # the shipped model
    with pytest.raises(BadInput, match="nothing to roll back to"):
        flywheel.rollback(site)
    result = subprocess.run(
        selfcam("flywheel", "--site", str(site.path), "--rollback"), env=env(), capture_output=True, text=True
    )
    assert result.returncode == 2 and "nothing to roll back to" in result.stderr


# ------------------------------------------------------------------ stopped and killed


def start_flywheel(site_path: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        selfcam("flywheel", "--site", str(site_path), "--budget-minutes", "5"),
        env=env(),
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
    )


def wait_for_training(process: subprocess.Popen, log: Path, timeout_s: float = 240) -> None:
    """Until the progress bar shows steps being taken."""
    deadline = time.monotonic() + timeout_s
    while "step=" not in log.read_text():
        assert process.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.5)


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_stopped_or_killed_flywheel_changes_nothing(tmp_path, base_model, replay_labels, how):
    site_path = make_site(tmp_path, replay_labels, share=0.5)
    site = load_site(site_path)
    base_id = flywheel.adopt(site, base_model)
    write_pairs(site.output, 1.0)
    models = flywheel.models_dir(site)
    registry_before = (models / "registry.json").read_bytes()
    model_before = tree_digest(models / base_id)
    log = tmp_path / "stderr.txt"
    process = start_flywheel(site_path, log)
    wait_for_training(process, log)
    process.send_signal(how)
    stdout, _ = process.communicate(timeout=120)
    if how == signal.SIGTERM:
        assert process.returncode == 3, log.read_text()
        assert "untouched" in stdout
    else:
        assert process.returncode == -signal.SIGKILL
    assert (models / "registry.json").read_bytes() == registry_before
    assert tree_digest(models / base_id) == model_before
    assert sorted(p.name for p in models.iterdir()) == sorted([base_id, "registry.json"])


# ------------------------------------------------------------------ bad input


def test_no_pairs_folder_and_a_bad_until_exit_2(tmp_path, replay_labels):
    site_path = make_site(tmp_path, replay_labels)
    result = subprocess.run(selfcam("flywheel", "--site", str(site_path)), env=env(), capture_output=True, text=True)
    assert result.returncode == 2
    assert "pairs" in result.stderr and "keep_pairs" in result.stderr
    result = subprocess.run(
        selfcam("flywheel", "--site", str(site_path), "--until", "tomorrow"), env=env(), capture_output=True, text=True
    )
    assert result.returncode == 2
    assert "--until = 'tomorrow': must be an ISO 8601 date and time" in result.stderr


def test_too_few_pairs_and_no_time_left_say_why(tmp_path, replay_labels):
    site = load_site(make_site(tmp_path, replay_labels))
    (site.output / "pairs").mkdir(parents=True)
    outcome = flywheel.run_flywheel(site, progress=False)
    assert "0 labelled pairs" in outcome.describe() and "min_pairs = 20" in outcome.describe()
    write_pairs(site.output, 1.0)
    soon = dt.datetime.now(dt.UTC) + dt.timedelta(minutes=5)  # inside the 15-minute margin
    outcome = flywheel.run_flywheel(site, until=soon, progress=False)
    assert "no time left" in outcome.describe()
    assert not flywheel.models_dir(site).exists() or not any(flywheel.models_dir(site).iterdir())


def test_help_answers():
    result = subprocess.run(selfcam("flywheel", "--help"), env=env(), capture_output=True, text=True)
    assert result.returncode == 0
    assert "--rollback" in result.stdout and "exit code is 3" in result.stdout


@pytest.mark.slow
def test_the_replay_set_is_made_once_and_mixed_in(tmp_path, base_model):
    """replay_labels = "": a simulated plants set at the model's source size, made in the state folder."""
    site = load_site(make_site(tmp_path, "", share=0.5))
    flywheel.adopt(site, base_model)
    write_pairs(site.output, 1.0)
    outcome = flywheel.run_flywheel(site, progress=False, max_steps=5)
    replay = flywheel.state_dir(site) / "replay" / "labels.csv"
    examples = load_examples(replay)
    assert len(examples) >= flywheel.REPLAY_IMAGES and all(e.is_plant for e in examples)
    assert {e.width for e in examples} == {json.loads((base_model / "model.json").read_text())["source_width"]}
    record = flywheel.load_registry(site).models[outcome.model_id]["flywheel"]
    assert record["examples"]["replay"] == len(examples) and record["batch"]["replay"] == 4
    made = replay.stat().st_mtime
    flywheel.run_flywheel(site, progress=False, max_steps=1)
    assert replay.stat().st_mtime == made  # reused, not made again
