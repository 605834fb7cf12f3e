"""The classical policy on frames where the answer is known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.sim.world import View, World, WorldConfig
from selfcam_jax import load_policy
from selfcam_jax.action import NEGATIVE, NONE, POSITIVE
from selfcam_jax.classical import find_subject, nearest_plant, plant_mask


def leafy_frame(centre: tuple[int, int], radius: int, size=(360, 640), background=(120, 130, 150)) -> np.ndarray:
    """A grey-brown frame with a green rosette of ``radius`` px at ``centre``
    (x, y), its leaves textured as a leaf's veins and cells are: a large
    leaf in flat paint is a made surface to the policy."""
    leaves = np.zeros(size, np.uint8)
    for angle in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        tip = (int(centre[0] + radius * np.cos(angle)), int(centre[1] + radius * np.sin(angle)))
        cv2.line(leaves, centre, tip, 255, max(3, radius // 4))
    texture = np.random.default_rng(0).integers(-25, 26, size + (1,))
    leaf = np.clip(np.array([40, 160, 60]) + texture, 0, 255)
    frame = np.zeros(size + (3,), np.uint8)
    frame[:] = background
    frame[leaves > 0] = leaf[leaves > 0]
    return frame


def test_a_plant_right_of_and_above_centre_gives_positive_offsets():
    frame = leafy_frame((480, 120), 40)
    subject = find_subject(frame)
    assert subject.dx == pytest.approx((480 - 320) / 320, abs=0.03)
    assert subject.dy == pytest.approx(-(120 - 180) / 180, abs=0.05)
    action = load_policy("classical")(frame, zoom_level=0)
    assert (action.pan_dir, action.tilt_dir) == (POSITIVE, POSITIVE)
    assert action.dz == 0  # too far off centre to zoom yet (the thesis's gate)


def test_a_centred_small_plant_asks_to_zoom_in_to_frame_it():
    frame = leafy_frame((320, 180), 36)  # about 0.2 of the height
    action = load_policy("classical")(frame, zoom_level=0)
    assert (action.pan_dir, action.tilt_dir) == (NONE, NONE)
    # framing: 0.2 of the height should fill 0.72 of the frame → keep 27.8 % → level 14
    assert action.dz == pytest.approx(14, abs=1) and action.zoom_dir == POSITIVE


def test_a_plant_cut_by_the_edge_asks_to_zoom_out():
    frame = leafy_frame((320, 180), 260)
    action = load_policy("classical")(frame, zoom_level=8)
    assert action.dz < 0 and action.zoom_dir == NEGATIVE


def test_a_framed_centred_plant_has_converged():
    frame = leafy_frame((320, 180), 150)
    action = load_policy("classical")(frame, zoom_level=0)
    assert action.converged


def test_no_subject_at_all():
    frame = np.full((240, 320, 3), 128, np.uint8)
    action = load_policy("classical")(frame)
    assert not action.saliency_found and action.converged


def test_a_green_surface_cut_by_the_edge_loses_to_the_plant():
    frame = leafy_frame((300, 200), 40)
    frame[:60, :] = (60, 170, 80)  # a green tray along the top edge
    subject = find_subject(frame)
    assert subject.dx == pytest.approx((300 - 320) / 320, abs=0.05)


def test_a_green_sheet_under_the_centre_is_not_the_subject():
    """A flat green sheet or backdrop covering the centre, cut by a tan bench
    and a pot (so neither box-like nor convex): a made surface, dropped; the
    plant in the pot beside the centre is the subject. The camera's noise on
    the sheet does not pass for a leaf's texture."""
    frame = np.zeros((360, 640, 3), np.uint8)
    frame[:] = (60, 170, 80)  # the sheet, flat green
    cv2.fillPoly(frame, [np.array([[0, 300], [640, 120], [640, 200], [0, 360]])], (110, 170, 200))  # tan bench
    cv2.circle(frame, (470, 150), 60, (70, 70, 70), -1)  # a grey pot on the sheet
    rosette = leafy_frame((470, 150), 40)
    in_pot = np.zeros(frame.shape[:2], np.uint8)
    cv2.circle(in_pot, (470, 150), 45, 255, -1)
    leafy = (in_pot > 0) & (rosette[..., 1] > 140)
    frame[leafy] = rosette[leafy]
    noise = np.random.default_rng(1).normal(0, 3, frame.shape)
    frame = np.clip(frame + noise, 0, 255).astype(np.uint8)
    subject = find_subject(frame)
    assert subject.dx == pytest.approx((470 - 320) / 320, abs=0.03)
    assert subject.dy == pytest.approx(-(150 - 180) / 180, abs=0.05)


def test_a_grass_plants_thin_blades_are_part_of_its_box_in_a_1280_px_frame():
    """Pale grey-green blades 3 px wide in a 1280×720 frame: the analysis size
    keeps them (at 320 px across they blend into the bench), so the box spans
    the blades and not only the tuft they grow from."""
    frame = np.zeros((720, 1280, 3), np.uint8)
    frame[:] = (120, 130, 150)
    texture = np.random.default_rng(2).integers(-20, 21, frame.shape[:2] + (1,))
    tuft = np.zeros(frame.shape[:2], np.uint8)
    cv2.ellipse(tuft, (640, 420), (40, 60), 0, 0, 360, 255, -1)
    for tip_x in (420, 860):  # two long blades arching out to either side
        cv2.line(tuft, (640, 400), (tip_x, 300), 255, 3)
    frame[tuft > 0] = np.clip(np.array([80, 140, 100]) + texture, 0, 255)[tuft > 0]
    subject = find_subject(frame)
    assert subject.extent_w * 1280 == pytest.approx(860 - 420, abs=24)


def flat_leaf(frame: np.ndarray, centre: tuple[int, int], axes: tuple[int, int], colour=(40, 160, 60)) -> None:
    """A flat-coloured oblong leaf: as smooth and convex as a lime, as a leaf seen zoomed in is."""
    cv2.ellipse(frame, centre, axes, 0, 0, 360, colour, -1)


def test_a_smooth_leaf_whose_stalk_is_lost_still_belongs_to_its_rosette():
    frame = leafy_frame((300, 180), 40)
    flat_leaf(frame, (384, 180), (30, 7))  # 14 px from the rosette's leaf: the stalk between is lost
    subject = find_subject(frame)
    assert subject.extent_w * 640 == pytest.approx(414 - 255, abs=8)
    assert subject.dx == pytest.approx(((255 + 414) / 2 - 320) / 320, abs=0.02)


def test_a_lone_smooth_green_blob_is_still_not_a_plant():
    frame = leafy_frame((200, 180), 40)
    flat_leaf(frame, (500, 180), (36, 30))  # a lime lying alone on the bench
    mask = plant_mask(cv2.resize(frame, (320, 180), interpolation=cv2.INTER_AREA))
    assert mask[90, 250] == 0 and mask[90, 100] == 255


def test_an_oblong_leaf_on_a_thin_stalk_is_not_cut_out_as_a_made_core():
    """A leaf that fills its rotated rectangle like a tray's core does, but is a
    small share of its plant: a leaf, kept."""
    frame = leafy_frame((300, 180), 70)
    cv2.rectangle(frame, (390, 172), (450, 188), (40, 160, 60), -1)  # an oblong leaf blade
    cv2.line(frame, (370, 180), (390, 180), (40, 160, 60), 2)  # on a thin stalk
    subject = find_subject(frame)
    assert subject.extent_w * 640 == pytest.approx(451 - 221, abs=8)  # the rosette's leaves are 17 px thick


def rosette_mask(leaf_angle_deg: float, leaf_gap: int, leaf_axes=(12, 5)) -> np.ndarray:
    """A working-size mask (320×180): a rosette's body at the centre, and one
    leaf apart from it whose stalk the mask lost, ``leaf_gap`` px from the body
    along the leaf's own axis, turned by ``leaf_angle_deg`` from pointing at it."""
    mask = np.zeros((180, 320), np.uint8)
    cv2.circle(mask, (160, 90), 20, 255, -1)
    centre_x = 160 + 20 + leaf_gap + leaf_axes[0]
    cv2.ellipse(mask, (centre_x, 90), leaf_axes, leaf_angle_deg, 0, 360, 255, -1)
    return mask


def test_a_leaf_that_points_at_the_subject_across_a_gap_is_its_leaf():
    """Zoomed in, the mask loses a rosette's pale leaf stalks: a leaf 8 px off
    (beyond the 3 px grow margin) that points at the body belongs to it."""
    region = nearest_plant(rosette_mask(0, 8))
    assert region[90, 160 + 20 + 8 + 12], "the leaf is part of the subject"


def test_a_leaf_that_points_past_the_subject_is_not_its_leaf():
    region = nearest_plant(rosette_mask(90, 8))
    assert region[90, 160] and not region[90, 160 + 20 + 8 + 12]


def test_a_leaf_too_far_for_its_length_is_not_the_subjects():
    region = nearest_plant(rosette_mask(0, 20))  # 20 px: more than 0.6 of its 24 px length
    assert not region[90, 160 + 20 + 20 + 12]


def test_a_larger_neighbour_pointing_at_a_small_subject_is_not_joined_to_it():
    """A whole plant is as oblong as a leaf, and may point at the one beside it."""
    mask = np.zeros((180, 320), np.uint8)
    cv2.circle(mask, (160, 90), 8, 255, -1)  # a seedling, the subject
    cv2.ellipse(mask, (160 + 8 + 10 + 30, 90), (30, 12), 0, 0, 360, 255, -1)  # its larger neighbour
    region = nearest_plant(mask)
    assert region[90, 160] and not region[90, 208]


def test_soil_on_a_red_bench_is_not_taken_for_a_plant():
    """Grey-world balance on a frame that is mostly red bench turns brown soil
    olive green; the soil is not green as the light came, a leaf is."""
    frame = leafy_frame((320, 180), 24, background=(30, 60, 200))  # BGR: a red bench
    soil = np.zeros(frame.shape[:2], np.uint8)
    cv2.ellipse(soil, (320, 180), (150, 80), 0, 0, 360, 255, -1)
    leaves = frame.copy()
    frame[soil > 0] = (28, 58, 84)  # brown soil, as the photo world's pots hold it
    on_soil = (soil > 0) & (leaves[..., 1] > 110)  # the rosette on it (the bench's green is 60)
    frame[on_soil] = leaves[on_soil]
    subject = find_subject(frame)
    assert subject.extent_w * 640 == pytest.approx(2 * 24 + 6, abs=8)


def test_it_finds_simulated_plants_against_the_truth():
    world = World.for_roster([("P", 0.0, -35.0)], seed=5, config=WorldConfig(clutter=10))
    errors = []
    for day in (3, 10):
        view = View(*world.centring_pose("P", day), zoom=4, width=640, height=360)
        view = View(view.pan + 1.0, view.tilt - 0.5, view.zoom, view.width, view.height)
        truth = world.truth(view, day, "P")
        subject = find_subject(world.render(view, day, np.random.default_rng(day)))
        errors.append(max(abs(subject.dx - truth.dx), abs(subject.dy - truth.dy)))
    assert max(errors) < 0.05
