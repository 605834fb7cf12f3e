"""Offset labels from image pairs (rig/offsets.py) against exactly known answers:
crops of one photo (a pure shift, independent of any camera model) and views
of a rotating pinhole camera (bench/rotation_pairs.py)."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest

from bench import rotation_pairs as rp
from rig.offsets import OffsetSettings, detect_features, estimate_offset, local_distortion, match_features

RIG_720 = rp.rig_view(1280, 720)  # f = 3200 px
RIG_360 = rp.rig_view(640, 360)  # f = 1600 px: quicker, for the refusals


@pytest.fixture(scope="module")
def library() -> rp.PhotoLibrary:
    return rp.PhotoLibrary()


def pair_at(
    library,
    pan: float,
    tilt: float,
    scene: str = "cluttered",
    seed: int = 0,
    centred: rp.View = RIG_720,
    offset: rp.View = RIG_720,
) -> rp.Pair:
    """A pair whose offset view is turned by exactly (pan, tilt) from the centred
    one, which looks down at the bench a little off to the side."""
    centred = replace(centred, pan=6.0, tilt=-20.0)
    offset = replace(offset, pan=6.0 + pan, tilt=-20.0 + tilt)
    return rp.render_pair(centred, offset, scene, np.random.default_rng(seed), library)


def error_px(estimate, pair: rp.Pair) -> float:
    true_x, true_y = pair.truth
    return math.hypot(estimate.x_px - true_x, estimate.y_px - true_y)


def test_a_shifted_crop_gives_the_shift_with_spec_signs(library):
    photo = cv2.resize(library.photos[rp.PHOTO_NAMES.index("astronaut")], (1100, 1100))
    centred = photo[200:920, 100:1000]  # 900×720
    offset = photo[170:890, 160:1060]  # the window moved 60 px right and 30 px up
    estimate = estimate_offset(centred, offset)
    # The subject stays put, so in the moved window it is left of centre and lower.
    assert estimate.ok, estimate.reason
    assert estimate.x_px == pytest.approx(-60.0, abs=0.1)
    assert estimate.y_px == pytest.approx(-30.0, abs=0.1)
    assert estimate.dx == pytest.approx(-60.0 / 450.0, abs=1e-3)
    assert estimate.dy == pytest.approx(-30.0 / 360.0, abs=1e-3)
    assert estimate.point == pytest.approx((450.0 - 60.0, 360.0 + 30.0), abs=0.1)


def test_the_truth_of_a_pure_pan_is_f_tan_pan():
    centred = replace(RIG_720, pan=0.0, tilt=0.0)
    offset = replace(RIG_720, pan=5.0, tilt=0.0)
    x_px, y_px = rp.true_offset(centred, offset)
    assert x_px == pytest.approx(-3200.0 * math.tan(math.radians(5.0)))
    assert y_px == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("k1", [0.0, -0.2])
def test_a_rendered_dot_lands_where_the_truth_says(k1):
    centred = replace(RIG_360, pan=3.0, tilt=-25.0, k1=k1)
    offset = replace(RIG_360, pan=9.5, tilt=-21.0, k1=k1)
    canvas = rp.canvas_for([centred, offset], centred)
    image = np.zeros((canvas.height, canvas.width, 3), np.uint8)
    u, v, w = rp.homography_between(centred, canvas) @ np.array([*centred.undistort([centred.centre])[0], 1.0])
    # cv2.circle takes centre-based pixels: the edge-based point less half a pixel.
    centre = (round((u / w - 0.5) * 16), round((v / w - 0.5) * 16))
    cv2.circle(image, centre, 6 * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
    seen = rp.render(image, canvas, offset)[..., 0].astype(float)
    ys, xs = np.mgrid[0 : seen.shape[0], 0 : seen.shape[1]]
    # Centroid in centre-based pixels, + 0.5 for the module's edge-based ones.
    found = ((xs * seen).sum() / seen.sum() + 0.5, (ys * seen).sum() / seen.sum() + 0.5)
    # The dot was drawn at the nearest 1/16 pixel of the canvas.
    assert found == pytest.approx(rp.true_landing(centred, offset), abs=0.1)


@pytest.mark.parametrize("pan, tilt", [(8.0, 5.0), (-8.0, -5.0), (-3.0, 4.0)])
def test_rotating_views_are_labelled_within_half_a_pixel(library, pan, tilt):
    pair = pair_at(library, pan, tilt, seed=abs(int(pan * 10 + tilt)))
    estimate = estimate_offset(pair.centred, pair.offset)
    assert estimate.ok, estimate.reason
    assert error_px(estimate, pair) <= 0.5
    assert estimate.inliers >= 100 and estimate.matches >= estimate.inliers
    # Panning right moves the subject left of centre; tilting up moves it down.
    assert np.sign(estimate.x_px) == -np.sign(pan) and np.sign(estimate.y_px) == -np.sign(tilt)
    assert (estimate.width, estimate.height) == (1280, 720)


def test_the_thesis_mean_is_biased_where_the_homography_is_not(library):
    pair = pair_at(library, 8.0, 5.0, seed=7)
    robust = estimate_offset(pair.centred, pair.offset)
    mean = estimate_offset(pair.centred, pair.offset, method="mean")
    assert mean.ok and robust.ok
    assert error_px(robust, pair) < 0.5 < 2.0 < error_px(mean, pair)


def test_views_from_two_cameras_of_different_resolution(library):
    phone = rp.phone_view(1024, 768, 52.0)  # a 2× phone lens, 4:3
    pair = pair_at(library, -4.0, 2.0, seed=11, centred=phone, offset=RIG_720)
    estimate = estimate_offset(pair.centred, pair.offset)
    assert estimate.ok, estimate.reason
    assert error_px(estimate, pair) <= 0.5
    assert (estimate.width, estimate.height) == (1280, 720)
    assert estimate.dx == pytest.approx(estimate.x_px / 640.0)
    with pytest.raises(ValueError, match="equal resolutions"):
        estimate_offset(pair.centred, pair.offset, method="mean")


def test_a_featureless_pair_gets_no_label(library):
    pair = pair_at(library, 2.0, 1.0, scene="blank", centred=RIG_360, offset=RIG_360)
    estimate = estimate_offset(pair.centred, pair.offset)
    assert not estimate.ok
    assert "too few features" in estimate.reason
    assert math.isnan(estimate.x_px) and math.isnan(estimate.dx)


def test_two_different_scenes_get_no_label(library):
    first = pair_at(library, 1.0, 1.0, seed=1, centred=RIG_360, offset=RIG_360)
    second = pair_at(library, 1.0, 1.0, seed=2, centred=RIG_360, offset=RIG_360)
    estimate = estimate_offset(first.centred, second.offset)
    # The scenes share some photos, so a few matches are true ones, at the wrong
    # places: the fit is refused, whichever check sees it first.
    assert not estimate.ok and estimate.reason
    assert math.isnan(estimate.x_px)


def test_a_centre_that_lands_off_the_offset_image_gets_no_label(library):
    pair = pair_at(library, 13.0, 0.0, seed=3, centred=RIG_360, offset=RIG_360)  # half the view: 11.3°
    estimate = estimate_offset(pair.centred, pair.offset)
    assert not estimate.ok
    assert "outside the offset image" in estimate.reason
    assert estimate.inliers >= 12


def test_a_portrait_photo_against_a_landscape_one_is_refused(library):
    pair = pair_at(library, 2.0, 1.0, seed=4, centred=RIG_360, offset=RIG_360)
    turned = cv2.rotate(pair.offset, cv2.ROTATE_90_CLOCKWISE)
    estimate = estimate_offset(pair.centred, turned)
    assert not estimate.ok
    assert re.search(r"turned \+(89|90|91)°", estimate.reason), estimate.reason


def test_stricter_settings_refuse_a_thin_fit(library):
    pair = pair_at(library, 2.0, 1.0, seed=5, centred=RIG_360, offset=RIG_360)
    estimate = estimate_offset(pair.centred, pair.offset, settings=OffsetSettings(min_inliers=10**6))
    assert not estimate.ok and "too few inliers" in estimate.reason


def test_local_distortion_of_a_similarity():
    angle = math.radians(10.0)
    similarity = np.array(
        [
            [2 * math.cos(angle), -2 * math.sin(angle), 5.0],
            [2 * math.sin(angle), 2 * math.cos(angle), -3.0],
            [0.0, 0.0, 1.0],
        ]
    )
    rotation, anisotropy, scale = local_distortion(similarity, (100.0, 50.0))
    assert (rotation, anisotropy, scale) == pytest.approx((10.0, 1.0, 2.0))
    mirror = np.diag([-1.0, 1.0, 1.0])
    assert local_distortion(mirror, (0.0, 0.0))[1] == math.inf


def test_images_that_are_not_images_are_refused():
    with pytest.raises(ValueError, match="uint8"):
        estimate_offset(np.zeros((720, 1280, 3), np.float32), np.zeros((720, 1280, 3), np.uint8))
    with pytest.raises(ValueError, match="unknown offset method"):
        estimate_offset(np.zeros((32, 32, 3), np.uint8), np.zeros((32, 32, 3), np.uint8), method="median")


def test_the_same_pair_gives_the_same_matches_whatever_drew_from_opencvs_generator(library):
    """The matcher's k-d forest splits at random: a night labelled again must
    give the same labels, whatever else used OpenCV's generator in between."""
    pair = pair_at(library, 3.0, -2.0)
    centred, offset = detect_features(pair.centred), detect_features(pair.offset)
    first = match_features(centred, offset)
    cv2.randu(np.empty((1000,), np.float32), 0.0, 1.0)  # another user of the generator
    again = match_features(centred, offset)
    assert len(first.centred) > 100
    np.testing.assert_array_equal(first.centred, again.centred)
    np.testing.assert_array_equal(first.offset, again.offset)
