"""Synthetic data sets (selfcam_data/synth.py, `selfcam synth`): the plan and its split,
the lens that sets the zoom level, and a tiny set made end to end — its layout,
masks and labels, resuming, and an exact rebuild from its recipe in parallel."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.sim.world import View, World
from scheduler.cli import main
from selfcam_data.check import check_dataset
from selfcam_data.labels import read_labels
from selfcam_data.synth import build_world, choose_lens, synthesise
from selfcam_data.synth_recipe import SynthRecipe, plan_scenes
from validation.problems import BadInput

# Two one-subject scenes, rendered and labelled at 640×360 and stored at 160×90.
TINY = SynthRecipe(images=12, seed=4, width=160, height=90, offsets=2, max_subjects=1, test_share=0.5)


def test_the_plan_covers_the_images_and_splits_by_object_and_scene():
    recipe = SynthRecipe(images=20000, seed=9)
    plans = plan_scenes(recipe)
    planned = recipe.per_object * sum(len(p.zoom_targets) for p in plans)
    assert 20000 <= planned < 20000 + recipe.per_object * recipe.max_subjects
    test_scenes = [p for p in plans if "test" in p.subsets]
    assert all(set(p.subsets) == {"test"} for p in test_scenes)  # test scenes are held out whole
    assert len(test_scenes) == round(0.1 * len(plans))
    others = Counter(s for p in plans if p not in test_scenes for s in p.subsets)
    assert others["val"] == round(0.25 * (others["val"] + others["train"]))
    assert 0.25 < sum(not p.cluttered for p in plans) / len(plans) < 0.35
    targets = Counter(z for p in plans for z in p.zoom_targets)
    assert set(targets) == set(range(17)) and min(targets.values()) > 0.4 * max(targets.values())
    assert {p.day for p in plans} == set(range(21))
    assert len({p.scene_id for p in plans}) == len(plans)


def test_plans_are_deterministic_and_a_larger_set_extends_a_smaller_one():
    small, large = plan_scenes(SynthRecipe(images=300)), plan_scenes(SynthRecipe(images=3000))
    assert plan_scenes(SynthRecipe(images=300)) == small
    assert [replace(p, subsets=()) for p in small] == [replace(p, subsets=()) for p in large[: len(small)]]
    other_seed = plan_scenes(SynthRecipe(images=300, seed=1))
    assert not {p.scene_id for p in small} & {p.scene_id for p in other_seed}
    assert {s for p in plan_scenes(SynthRecipe(images=300, test_share=1.0)) for s in p.subsets} == {"test"}


def test_bad_recipes_are_named_setting_by_setting():
    with pytest.raises(BadInput) as caught:
        SynthRecipe(images=0, reach=1.5, width=640, height=480).check()
    text = str(caught.value)
    assert "--images = 0" in text and "--reach = 1.5" in text and "aspect ratio" in text
    with pytest.raises(BadInput, match="unknown key in \\[recipe\\]"):
        SynthRecipe.from_json({"imags": 5}, "r.json")
    with pytest.raises(BadInput, match="offsets = 'x': must be an integer, not str"):
        SynthRecipe.from_json({"offsets": "x"}, "r.json")


def test_the_lens_is_chosen_so_the_subject_needs_the_planned_zoom():
    plan = plan_scenes(TINY)[0]  # a cluttered scene (the plain one takes longer to build)
    world: World = build_world(plan, TINY)
    subject = world.subjects()[0].id
    for target in (0, 8, 16):
        choose_lens(world, subject, plan.day, target, (640, 360))
        pan, tilt = world.centring_pose(subject, plan.day)
        truth = world.truth(View(pan, tilt, 0, 640, 360), plan.day, subject)
        assert abs(truth.optimal_zoom - target) <= 1, (target, truth)


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> tuple[Path, object]:
    root = tmp_path_factory.mktemp("synth") / "set"
    return root, synthesise(TINY, root, workers=1)


def test_a_tiny_set_has_the_layout_and_labels_training_reads(tiny_set):
    root, report = tiny_set
    rows = read_labels(root / "labels.csv")
    assert report.images == len(rows) == 12 and not report.failed and report.problems == []
    assert check_dataset(root) == []
    assert {r.subset for r in rows} == {"train", "test"} and {r.source for r in rows} == {"sim"}
    for row in rows:
        assert row.image.startswith(f"images/{row.scene_id}/{row.object_id}_")
        image = cv2.imread(str(root / row.image))
        mask = cv2.imread(str(root / row.image.replace("images/", "masks/", 1)), cv2.IMREAD_UNCHANGED)
        assert image.shape == (90, 160, 3) and mask.shape == (90, 160) and set(np.unique(mask)) <= {0, 255}
        assert abs(row.dx - row.true_dx) < 0.02 and abs(row.dy - row.true_dy) < 0.02
    data = json.loads((root / "report.json").read_text())
    assert data["complete"] and data["images"] == 12 and data["this_run"]["images"] == 12
    assert data["label_error_px"]["median"] < 1.0
    assert SynthRecipe.from_json(json.loads((root / "recipe.json").read_text()), "recipe.json") == TINY


def test_running_again_resumes_and_other_settings_are_refused(tiny_set, tmp_path):
    root, _ = tiny_set
    before = (root / "labels.csv").read_text()
    again = synthesise(TINY, root, workers=1)
    assert again.made_now == 0 and (root / "labels.csv").read_text() == before
    with pytest.raises(BadInput, match="other settings \\(offsets\\)"):
        synthesise(replace(TINY, offsets=3), root)
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(BadInput, match="not a synth data set"):
        synthesise(TINY, tmp_path)


@pytest.mark.slow
def test_the_recipe_rebuilds_the_set_exactly_with_two_workers(tiny_set, tmp_path, capsys):
    root, _ = tiny_set
    copy = tmp_path / "copy"
    assert (
        main(["synth", "--out", str(copy), "--recipe", str(root / "recipe.json"), "--workers", "2", "--no-progress"])
        == 0
    )
    assert "12 images of 2 objects in 2 scenes" in capsys.readouterr().out
    assert (copy / "labels.csv").read_text() == (root / "labels.csv").read_text()
    for path in sorted((root / "images").rglob("*.png"))[:4]:
        assert (copy / path.relative_to(root)).read_bytes() == path.read_bytes()
    assert main(["synth", "--out", str(copy), "--verify"]) == 0


def test_synth_command_reports_bad_input(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "x"), "--images", "0", "--width", "100"]) == 2
    err = capsys.readouterr().err
    assert "--images = 0" in err and "aspect ratio" in err
    assert main(["synth", "--out", str(tmp_path), "--verify"]) == 2
    assert "holds no labels.csv" in capsys.readouterr().err


def test_a_photo_world_set_has_real_plants_from_training_sources_only(tmp_path):
    """`selfcam synth --world photo`: the scenes' plants are real photographs,
    never from the sources kept for testing, and the labels hold against truth."""
    from rig.sim.photo_plants import PhotoPlant, plant_assets

    recipe = replace(TINY, world="photo", plant_share=1.0)
    report = synthesise(recipe, tmp_path / "set", workers=1)
    rows = read_labels(tmp_path / "set" / "labels.csv")
    assert report.images == len(rows) > 0 and not report.failed
    assert all(abs(row.dx - row.true_dx) < 0.02 and abs(row.dy - row.true_dy) < 0.02 for row in rows)
    test_only = {asset.source for asset in plant_assets() if asset.test_only}
    for plan in plan_scenes(recipe):
        for placed in build_world(plan, recipe).subjects():
            assert isinstance(placed.thing, PhotoPlant)
            assert not {asset.source for asset in placed.thing.series} & test_only
    assert json.loads((tmp_path / "set" / "recipe.json").read_text())["world"] == "photo"


# A lab bench: plants only, in a mixed set: a photo scene of one plant, a procedural one of three.
LAB = replace(TINY, images=24, world="mixed", subjects="plants", max_subjects=3, seed=11)


def test_old_recipes_load_unchanged_and_a_mixed_world_keeps_the_other_draws():
    old = {k: v for k, v in TINY.to_json().items() if k != "subjects"}  # written before the setting existed
    assert SynthRecipe.from_json(old, "recipe.json") == TINY
    mixed = plan_scenes(replace(TINY, images=2000, world="mixed"))
    single = plan_scenes(replace(TINY, images=2000))
    assert [replace(p, world="procedural") for p in mixed] == single
    assert 0.3 < sum(p.world == "photo" for p in mixed) / len(mixed) < 0.7
    with pytest.raises(BadInput, match="subjects = 'objects'"):
        replace(TINY, subjects="objects").check()


def test_a_lab_bench_has_only_plants_as_subjects_with_neighbours_at_roster_spacing():
    for plan in plan_scenes(replace(LAB, images=60)):
        world = build_world(plan, LAB)
        subjects = world.subjects()
        assert subjects and all(s.is_plant for s in subjects)
        assert all("/" in t.id or t.id.startswith(("s", "prop-", "distractor-")) for t in world.things)
        assert all(not t.is_subject for t in world.things if t.id.startswith("distractor-"))
        for s in subjects:  # each plant has a neighbour a roster's spacing away
            nearest = min((np.hypot(s.x - o.x, s.y - o.y) for o in subjects if o is not s), default=None)
            assert nearest is None or 0.15 < nearest < 0.5, nearest


def test_a_frame_is_labelled_only_about_the_plant_nearest_its_centre():
    from selfcam_data.synth import nearer_plant

    plan = plan_scenes(LAB)[1]  # three plants
    world = build_world(plan, LAB)
    first, second = (s.id for s in world.subjects()[:2])
    pan, tilt = world.centring_pose(second, plan.day)
    view = View(pan, tilt, 0, 640, 360)
    assert nearer_plant(world, view, plan.day, second) == ""
    assert nearer_plant(world, view, plan.day, first) != ""


def test_the_lab_labeller_refuses_frames_nearer_another_plant_before_matching():
    from types import SimpleNamespace

    from selfcam_data.synth import NearestPlantLabeller

    plan = plan_scenes(LAB)[1]  # three plants
    world = build_world(plan, LAB)
    first, second = (s.id for s in world.subjects()[:2])
    pan, tilt = world.centring_pose(second, plan.day)
    camera = SimpleNamespace(world=world, day=plan.day, view=lambda: View(pan, tilt, 0, 640, 360))
    matched = []
    sift = lambda centred, offset: matched.append(1) or "label"  # noqa: E731 - a stand-in labeller
    frame = np.zeros((360, 640, 3), np.uint8)
    refused = NearestPlantLabeller(camera, first, sift)(frame, frame)
    assert not refused.ok and second in refused.reason and np.isnan(refused.dx) and not matched
    assert NearestPlantLabeller(camera, second, sift)(frame, frame) == "label" and matched


def test_a_lab_set_is_all_plants_from_both_worlds(tmp_path):
    report = synthesise(LAB, tmp_path / "set", workers=1)
    rows = read_labels(tmp_path / "set" / "labels.csv")
    assert report.images == len(rows) > 0 and not report.failed and all(r.is_plant for r in rows)
    assert all(abs(row.dx - row.true_dx) < 0.02 and abs(row.dy - row.true_dy) < 0.02 for row in rows)
    assert json.loads((tmp_path / "set" / "recipe.json").read_text())["subjects"] == "plants"


# A roster's bench: one cluttered photo scene of two plants in a row, one angle each.
ROSTER = replace(TINY, images=6, seed=13, world="mixed", subjects="roster", angles=1)


def test_a_roster_bench_is_rows_of_plants_through_one_lens_with_the_other_draws_kept():
    from selfcam_data.synth_recipe import ROSTER_LENS

    plans = plan_scenes(replace(ROSTER, images=3000))
    as_plants = plan_scenes(replace(ROSTER, images=3000, subjects="plants"))
    for plan, other in zip(plans, as_plants):
        assert plan.plants_only and not plan.zoom_targets and 2 <= len(plan.roster) <= 8
        assert ROSTER_LENS[0] <= plan.focal_widths <= ROSTER_LENS[1]
        unsplit = replace(other, subsets=())  # the split follows the subject counts, which differ
        assert replace(plan, roster=(), focal_widths=2.5, zoom_targets=other.zoom_targets, subsets=()) == unsplit
        rows: dict[str, list[tuple[float, float]]] = {}
        for plant_id, pan, tilt in plan.roster:
            assert plant_id.startswith(plan.scene_id.replace("w", "s") + "-r")  # no plant in two scenes
            rows.setdefault(plant_id.rsplit("p", 1)[0], []).append((pan, tilt))
        for row in rows.values():  # a row: about one tilt, pans a pot's spacing apart
            pans = sorted(pan for pan, _ in row)
            assert max(t for _, t in row) - min(t for _, t in row) < 4
            assert all(3 < b - a < 25 for a, b in zip(pans, pans[1:])), pans
    world = build_world(plans[0], ROSTER)
    assert [s.id for s in world.subjects()] == sorted(p for p, _, _ in plans[0].roster)
    assert world.config.focal_px == plans[0].focal_widths * ROSTER.capture_width


def test_a_roster_set_is_labelled_about_each_plant_at_the_size_the_lens_gives(tmp_path):
    plan = plan_scenes(ROSTER)[0]
    report = synthesise(ROSTER, tmp_path / "set", workers=1)
    rows = read_labels(tmp_path / "set" / "labels.csv")
    assert report.images == len(rows) > 0 and not report.failed and not report.problems
    assert all(r.is_plant for r in rows) and {r.object_id for r in rows} == {p for p, _, _ in plan.roster}
    assert all(abs(row.dx - row.true_dx) < 0.02 and abs(row.dy - row.true_dy) < 0.02 for row in rows)
    world = build_world(plan, ROSTER)  # no lens chosen per plant: each zoom is the one the bench's lens needs
    for plant_id in {r.object_id for r in rows}:
        pan, tilt = world.centring_pose(plant_id, plan.day)
        truth = world.truth(View(pan, tilt, 0, 640, 360), plan.day, plant_id)
        assert {r.zoom for r in rows if r.object_id == plant_id} == {truth.optimal_zoom}
