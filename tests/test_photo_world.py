"""The photo world: real plant assets (licences, masks, the test-only split),
exact truth for plants lying and standing, the classical policy on training
photo plants, and the real-photo benchmark's scoring. Needs no ../shared."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.photo_loop import bench_site, fits_at_zero, is_framed, is_wrong_subject, policy_view, touches_edge
from rig.sim import photo_plants
from rig.sim.photo_plants import ASSETS, PhotoPlant, plant_assets, plant_series
from rig.sim.props import Prop
from rig.sim.world import Lighting, Placed, View, World, WorldConfig
from scheduler.rigs import sim_world
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_jax.classical import ClassicalPolicy, find_subject

SITE = Path(__file__).resolve().parents[1] / "configs" / "site.example.toml"
TEST_ONLY = {"phenome2020-arabidopsis-rosettes", "pcv4paper-rice-sideview", "pcvworkshop-shoots-mixed"}


def test_every_indexed_asset_has_its_files_a_non_empty_mask_and_its_licence():
    assets = plant_assets()
    assert len(assets) > 100
    notice = (ASSETS / "NOTICE.md").read_text()
    for asset in assets:
        assert (ASSETS / "plants" / asset.file).is_file()
        mask = cv2.imread(str(ASSETS / "plants" / asset.mask), cv2.IMREAD_GRAYSCALE)
        assert mask is not None and np.count_nonzero(mask > 127) > 50, asset.mask
        assert set(np.unique(mask)) <= {0, 255}
        assert (ASSETS / "plants" / asset.licence).is_file()
        assert f"plants/{asset.source}" in notice
    indexed = {a.file for a in assets}
    on_disk = {str(p.relative_to(ASSETS / "plants")) for p in (ASSETS / "plants").glob("*/*.jpg")}
    assert indexed == on_disk


def test_test_only_sources_stay_out_of_the_training_pool():
    assert {a.source for a in plant_assets() if a.test_only} == TEST_ONLY
    train = {s[0].source for s in plant_series("train")}
    assert train and not train & TEST_ONLY
    assert {s[0].source for s in plant_series("test")} == TEST_ONLY
    world = World.random_scene(3, WorldConfig(kind="photo", clutter=5), subjects=4, plant_share=1.0)
    assert all(p.thing.asset.source not in TEST_ONLY for p in world.subjects())
    with pytest.raises(ValueError):
        plant_series("everything")


def _bare_world(*things: Placed) -> World:
    return World(WorldConfig(kind="photo", cluttered=False), 0, list(things), Lighting(noise_sigma=0))


def _mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


@pytest.mark.parametrize("view_kind", ["top", "side"])
def test_truth_box_agrees_with_the_saliency_mask(view_kind):
    series = next(s for s in plant_series("train") if s[0].view == view_kind)
    upright = view_kind == "side"
    world = _bare_world(
        Placed(
            "P", PhotoPlant(series), 0.05, 1.1, 0.3, is_subject=True, upright=upright, base_m=0.1 if upright else 0.0
        )
    )
    pan, tilt = world.centring_pose("P", 0)
    view = View(pan, tilt, 0, 640, 360)
    truth = world.truth(view, 0, "P")
    assert abs(truth.dx) < 1e-3 and abs(truth.dy) < 1e-3
    box = _mask_box(world.saliency_mask(view, 0, ["P"]))
    assert np.allclose(box, truth.bbox_px, atol=2.0)


def test_an_upright_plant_stands_on_its_base_facing_the_rig():
    series = next(s for s in plant_series("train") if s[0].view == "side")
    placed = Placed("P", PhotoPlant(series), 0.3, 1.0, is_subject=True, upright=True, base_m=0.08)
    world = _bare_world(placed)
    outline = world.subject_outline("P", 0)
    _, (w_m, h_m) = placed.thing.sprite(0)
    assert outline[:, 2].min() == pytest.approx(0.08, abs=h_m / 100)
    assert outline[:, 2].max() <= 0.08 + h_m + 1e-9
    # The plane is square to the line of sight from the rig.
    _, axis_u, _ = placed.plane_frame(0)
    assert abs(np.dot(axis_u, [0.3, 1.0, 0.0])) < 1e-9


def test_leaf_area_is_mask_pixels_times_the_area_of_a_pixel():
    series = plant_series("train")[0]
    plant = PhotoPlant(series)
    world = _bare_world(Placed("P", plant, 0.0, 1.0, is_subject=True))
    sprite, (w_m, h_m) = plant.sprite(0)
    expected = np.count_nonzero(sprite[..., 3] > 127) * (w_m / sprite.shape[1]) * (h_m / sprite.shape[0])
    assert world.leaf_area_m2("P", 0) == pytest.approx(expected, rel=1e-6)


def test_a_photo_plant_grows_through_its_series():
    series = max(plant_series("train"), key=len)
    assert len(series) > 3
    plant = PhotoPlant(series)
    assert plant.asset_on(0) is series[0]
    assert plant.asset_on(100) is series[-1]


def test_a_photo_roster_world_renders_with_neighbours_and_green_distractors():
    plants = [("A", -5.0, -38.0), ("B", 5.0, -38.0), ("C", 0.0, -27.0)]
    world = World.for_roster(plants, seed=4, config=WorldConfig(kind="photo", clutter=30))
    frame = world.render(View(-5.0, -38.0, 0, 320, 180), 3, np.random.default_rng(0))
    assert frame.shape == (180, 320, 3) and frame.dtype == np.uint8
    assert {p.id for p in world.subjects()} == {"A", "B", "C"}
    kinds = {p.thing.kind for p in world.things if isinstance(p.thing, Prop)}
    assert kinds & {"fruit", "moss", "plastic", "card", "glove"}
    # The row behind stands no taller than the row in front lets it be seen.
    assert world.subject("C").thing.view == "top"


def _degrees(offset: float, half_px: float, focal: float) -> float:
    return math.degrees(math.atan(offset * half_px / focal))


def test_the_classical_policy_frames_a_training_photo_plant_among_neighbours():
    """Three training rosettes at the roster's spacing in pots, a lime and a
    green lid beside them; the camera starts a little off the middle one."""
    top = [s for s in plant_series("train") if s[0].view == "top"]
    rng = np.random.default_rng(2)
    things = []
    for index, x in enumerate((-0.16, 0.0, 0.16)):
        things += [
            Placed(f"pot{index}", Prop.random(rng, "pot"), x, 0.95, layer=1),
            Placed("LMR"[index], PhotoPlant(top[index * 6], start=3), x, 0.95, 0.7, is_subject=True, layer=2),
        ]
    things += [
        Placed("lime", Prop.random(rng, "fruit"), 0.085, 1.04, layer=1),
        Placed("lid", Prop.random(rng, "plastic"), -0.07, 1.12, 0.4, layer=1),
    ]
    world = World(WorldConfig(kind="photo"), 0, things, Lighting(noise_sigma=2.0, jpeg_quality=80))
    pan, tilt = world.centring_pose("M", 5)
    view = View(pan + 1.5, tilt - 1.0, 0, 640, 360)
    policy = ClassicalPolicy()
    for _ in range(4):
        action = policy(world.render(view, 5, np.random.default_rng(1)), view.zoom)
        if action.converged:
            break
        focal = world.camera_matrix(view)[0, 0]
        view = View(
            view.pan + _degrees(action.dx, 320, focal),
            view.tilt + _degrees(action.dy, 180, focal),
            int(np.clip(view.zoom + action.dz, 0, 16)),
            640,
            360,
        )
    truth = world.truth(view, 5, "M")
    assert abs(truth.dx) <= 0.05 and abs(truth.dy) <= 0.05
    assert view.zoom > 0 and is_framed(truth.bbox_px, 640, 360, view.zoom)
    assert not touches_edge(world.saliency_mask(view, 5, ["M"]))


def test_a_grass_whose_outer_leaves_the_balance_washes_pale_is_boxed_whole():
    """A training grass plant before a dark wall, over a yellow bench (the
    benchmark's world seed 118, A1, where its run ended, at zoom 10): the
    grey-world balance turns its pale outer leaves cyan-white, and only the
    green they have as the light came keeps them in the subject's box."""
    site = load_site(SITE)
    world = sim_world(bench_site(site, "photo", "train", (1280, 720), 118), load_roster(site.roster_path, site.limits))
    view = View(-19.688, -38.475, 10, 1280, 720)
    subject = find_subject(world.render(view, 0, np.random.default_rng(0)))
    x0, _, x1, _ = world.truth(view, 0, "A1").bbox_px
    assert subject is not None and subject.extent_w >= 0.85 * (x1 - x0) / 1280


def test_framed_needs_the_margin_and_the_fill_or_the_end_of_the_zoom_range():
    assert is_framed((200, 100, 440, 260), 640, 360, 5)  # fills 0.44 of the height
    assert not is_framed((5, 100, 440, 260), 640, 360, 5)  # inside the 3 % margin
    assert not is_framed((300, 170, 340, 190), 640, 360, 5)  # too small, and zoom could go on
    assert is_framed((300, 170, 340, 190), 640, 360, 16)  # too small at the top zoom level
    assert is_framed((40, 20, 600, 340), 640, 360, 0)  # over 80 % at zoom 0: as framed as it gets
    assert not is_framed((40, 20, 600, 340), 640, 360, 3)


def test_leaf_cut_wrong_subject_and_fitting_at_zoom_0():
    mask = np.zeros((36, 64), np.uint8)
    mask[10:20, 10:20] = 255
    assert not touches_edge(mask)
    mask[10, 63] = 255
    assert touches_edge(mask)
    assert fits_at_zero((1.5, 1.2), 10)  # seen at level 10 (half the window): 0.75, 0.6 at level 0
    assert not fits_at_zero((0.97, 0.5), 0)
    assert is_wrong_subject({"A": (0.3, 0.0), "B": (0.02, 0.01)}, "A")
    assert not is_wrong_subject({"A": (0.03, 0.0), "B": (0.02, 0.01)}, "A")  # both near: A is centred enough
    assert not is_wrong_subject({"A": (0.3, 0.0), "B": (0.5, 0.1)}, "A")


def test_photo_prints_come_from_the_background_assets():
    assert len(photo_plants.background_photos()) >= 3
    sprite, size = photo_plants.PhotoPrint.random(np.random.default_rng(0)).sprite()
    assert sprite.shape[2] == 4 and size[0] > 0


def test_a_failure_picture_shows_the_classical_policys_mask_and_subject_box():
    # 1280 px across: the policy analyses a half-size copy, so the box must be scaled back
    frame = np.full((720, 1280, 3), (120, 130, 150), np.uint8)
    cv2.ellipse(frame, (800, 400), (120, 80), 0, 0, 360, (40, 160, 60), -1)  # a plant, mask and box known
    cv2.line(frame, (800, 400), (800, 200), (40, 160, 60), 18)  # its upright leaf, so it is not a lime
    drawn = policy_view(frame, ClassicalPolicy())
    green = np.all(drawn == (0, 255, 0), axis=2)
    ys, xs = np.nonzero(green)
    assert abs(xs.min() - 680) <= 5 and abs(xs.max() - 920) <= 5  # the subject's box, at the frame's size
    assert abs(ys.min() - 191) <= 7 and abs(ys.max() - 480) <= 5
    assert np.all(drawn == (0, 255, 255), axis=2).any()  # the mask's outline
    assert not np.all(frame == (0, 255, 0), axis=2).any()  # the frame itself is left as it was
