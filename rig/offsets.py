"""Offset labels from image pairs (thesis 3.1, 3.1.3; docs/conventions.md, Labels CSV).

Given a centred image of a subject and an offset image of the same scene, the
label is where the centred image's centre (the subject) lands in the offset
image, in pixels from the offset image's centre, right and up positive.

The thesis took the plain mean displacement of SIFT matches that pass Lowe's
ratio test. A pan is a rotation, so the image does not shift rigidly: points
move by different amounts across the frame (and along curves when the head is
tilted), and the mean of all displacements is not the displacement of the
centre; one bad match moves the mean as well. Here the matches fit a
homography by MAGSAC++ (a camera that only rotates maps one view onto another
by exactly a homography, K₂·R·K₁⁻¹, at any depth, and across two cameras of
different resolution and focal length too), and the homography is evaluated
at the centre point. The thesis's method is kept as ``method="mean"`` so the
benchmarks can measure the difference.

Pixel coordinates in this module are edge-based: pixel (i, j) covers
[i, i+1) × [j, j+1), so the centre of a W×H image is (W/2, H/2) and
resizing an image scales coordinates exactly. OpenCV reports keypoints
centre-based (pixel i's centre at i); they are shifted by half a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

METHODS = ("homography", "mean")
FOREST_SEED = 0  # the k-d forest of the descriptor matcher (match_features)


@dataclass(frozen=True)
class OffsetSettings:
    """Knobs of the estimate; the defaults are the ones measured in docs/labels.md."""

    max_side: int = 1280  # longer images are matched at this size (speed; SIFT upsamples ×2)
    ratio: float = 0.75  # Lowe's ratio test
    min_matches: int = 12  # fewer ratio-test matches than this: no label
    min_inliers: int = 12  # fewer homography inliers than this: no label
    min_inlier_share: float = 0.25  # of the matches; below it the "fit" is chance
    ransac_px: float = 3.0  # MAGSAC++ noise bound, in pixels of the matched (resized) images
    max_rotation_deg: float = 15.0  # in-plane turn between the views a pan-tilt head or hand can give
    max_anisotropy: float = 1.25  # local stretch of one axis against the other at the centre
    scale_range: tuple[float, float] = (0.125, 8.0)  # of offset against centred image, at the centre


@dataclass(frozen=True)
class OffsetEstimate:
    """Where the centred image's centre landed in the offset image.

    ``x_px, y_px``: pixels from the offset image's centre, right and up
    positive; ``dx, dy``: the same over half the offset image's width and
    height (docs/conventions.md, Offsets). When ``ok`` is False they are NaN and ``reason`` says
    why: no label is ever made up.
    """

    x_px: float
    y_px: float
    dx: float
    dy: float
    matches: int  # ratio-test matches
    inliers: int  # matches the homography explains (all matches for "mean")
    ok: bool
    reason: str = ""
    width: int = 0  # of the offset image
    height: int = 0
    keypoints: tuple[int, int] = (0, 0)  # found in the centred and the offset image
    homography: np.ndarray | None = field(default=None, repr=False)  # centred -> offset, edge-based px
    method: str = "homography"

    @property
    def point(self) -> tuple[float, float]:
        """The landing point (u, v) in edge-based pixels of the offset image."""
        return self.width / 2.0 + self.x_px, self.height / 2.0 - self.y_px


@dataclass(frozen=True)
class Features:
    """SIFT keypoints of one image, in edge-based full-size pixels."""

    points: np.ndarray  # N×2
    descriptors: np.ndarray | None  # N×128 float32
    size: tuple[int, int]  # (width, height) of the full-size image
    scale: float  # full-size pixels per pixel of the (possibly reduced) image SIFT saw


@dataclass(frozen=True)
class Matches:
    """Ratio-test matches between two images, in edge-based full-size pixels."""

    centred: np.ndarray  # N×2
    offset: np.ndarray  # N×2
    keypoints: tuple[int, int]  # found in the centred and the offset image
    centred_size: tuple[int, int]
    offset_size: tuple[int, int]
    offset_scale: float = 1.0  # full-size pixels per matched pixel of the offset image


def estimate_offset(
    centred_bgr: np.ndarray,
    offset_bgr: np.ndarray,
    *,
    method: str = "homography",
    settings: OffsetSettings = OffsetSettings(),
) -> OffsetEstimate:
    """The offset label of ``offset_bgr`` against ``centred_bgr`` (docs/conventions.md, Labels CSV
    and Public contracts).
    The two images may differ in resolution and aspect ratio (phone and rig)."""
    if method not in METHODS:
        raise ValueError(f"unknown offset method {method!r}; allowed: {', '.join(METHODS)}")
    centred = detect_features(centred_bgr, settings, "centred image")
    offset = detect_features(offset_bgr, settings, "offset image")
    return estimate_from_matches(match_features(centred, offset, settings), method=method, settings=settings)


def estimate_from_matches(
    matches: Matches, *, method: str = "homography", settings: OffsetSettings = OffsetSettings()
) -> OffsetEstimate:
    """The label from matches already found (e.g. one centred image's features
    matched against many offset images)."""
    if method == "mean":
        return _mean_estimate(matches, settings)
    if method == "homography":
        return _homography_estimate(matches, settings)
    raise ValueError(f"unknown offset method {method!r}; allowed: {', '.join(METHODS)}")


def check_image(image: np.ndarray, name: str) -> None:
    if (
        not isinstance(image, np.ndarray)
        or image.dtype != np.uint8
        or image.ndim not in (2, 3)
        or (image.ndim == 3 and image.shape[2] not in (1, 3))
        or min(image.shape[:2]) < 16
    ):
        shape = getattr(image, "shape", None), getattr(image, "dtype", None)
        raise ValueError(f"{name}: expected a uint8 BGR or grey image of at least 16×16 pixels, got {shape}")


def detect_features(image: np.ndarray, settings: OffsetSettings = OffsetSettings(), name: str = "image") -> Features:
    """SIFT keypoints and descriptors; images longer than ``settings.max_side``
    are reduced first (SIFT doubles its input, so this bounds the time)."""
    check_image(image, name)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    grey = grey.reshape(grey.shape[:2])
    reduction = min(1.0, settings.max_side / max(grey.shape))
    if reduction < 1.0:
        size = (round(grey.shape[1] * reduction), round(grey.shape[0] * reduction))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    scale_x, scale_y = image.shape[1] / grey.shape[1], image.shape[0] / grey.shape[0]
    # Precise upscaling: without it OpenCV places keypoints a quarter pixel off,
    # which cancels between two images of one size but not across resolutions.
    sift = cv2.SIFT_create(enable_precise_upscale=True)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    points = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2) + 0.5
    return Features(points * (scale_x, scale_y), descriptors, (image.shape[1], image.shape[0]), scale_x)


def match_features(centred: Features, offset: Features, settings: OffsetSettings = OffsetSettings()) -> Matches:
    """The matches passing Lowe's ratio test."""

    def matched(index_c: list[int], index_o: list[int]) -> Matches:
        return Matches(
            centred.points[index_c].reshape(-1, 2),
            offset.points[index_o].reshape(-1, 2),
            (len(centred.points), len(offset.points)),
            centred.size,
            offset.size,
            offset.scale,
        )

    if len(centred.points) < 2 or len(offset.points) < 2:
        return matched([], [])
    # A k-d forest finds the two nearest descriptors about 5× faster than brute
    # force at these sizes and keeps almost every match that passes the ratio test.
    # Its trees split at random, drawn from OpenCV's generator: seeded here, the
    # same two frames always give the same matches, so a night labelled again
    # gives the same labels.
    cv2.setRNGSeed(FOREST_SEED)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    pairs = matcher.knnMatch(centred.descriptors, offset.descriptors, k=2)
    good = [pair[0] for pair in pairs if len(pair) == 2 and pair[0].distance < settings.ratio * pair[1].distance]
    return matched([m.queryIdx for m in good], [m.trainIdx for m in good])


def _failed(reason: str, matches: Matches, method: str, inliers: int = 0) -> OffsetEstimate:
    nan = math.nan
    width, height = matches.offset_size
    return OffsetEstimate(
        nan, nan, nan, nan, len(matches.centred), inliers, False, reason, width, height, matches.keypoints, None, method
    )


def _labelled(
    point: np.ndarray, matches: Matches, inliers: int, homography: np.ndarray | None, method: str
) -> OffsetEstimate:
    """The estimate for a landing point, or a failure if it is off the image."""
    width, height = matches.offset_size
    x_px, y_px = float(point[0] - width / 2.0), float(height / 2.0 - point[1])
    dx, dy = x_px / (0.5 * width), y_px / (0.5 * height)
    if abs(dx) > 1.0 or abs(dy) > 1.0:
        return _failed(
            f"the centred image's centre lands outside the offset image "
            f"(dx = {dx:+.2f}, dy = {dy:+.2f}; labels lie in [-1, 1])",
            matches,
            method,
            inliers,
        )
    return OffsetEstimate(
        x_px,
        y_px,
        dx,
        dy,
        len(matches.centred),
        inliers,
        True,
        "",
        width,
        height,
        matches.keypoints,
        homography,
        method,
    )


def _too_few(matches: Matches, settings: OffsetSettings) -> str:
    """Why the matches cannot carry a label, or "" if they might."""
    found_c, found_o = matches.keypoints
    if min(found_c, found_o) < settings.min_matches:
        return (
            f"too few features: {found_c} keypoints in the centred image, {found_o} in the "
            f"offset image (a plain or blurred view?)"
        )
    if len(matches.centred) < settings.min_matches:
        return (
            f"too few matches: {len(matches.centred)} pass the ratio test, "
            f"{settings.min_matches} needed (different scenes, or too little overlap?)"
        )
    return ""


def _centre(size: tuple[int, int]) -> tuple[float, float]:
    return size[0] / 2.0, size[1] / 2.0


def _homography_estimate(matches: Matches, settings: OffsetSettings) -> OffsetEstimate:
    reason = _too_few(matches, settings)
    if reason:
        return _failed(reason, matches, "homography")
    homography, inlier_mask = _fit_homography(matches, settings)
    inliers = 0 if inlier_mask is None else int(inlier_mask.sum())
    centre = _centre(matches.centred_size)
    reason = _fit_problem(homography, inliers, len(matches.centred), centre, settings)
    if reason:
        return _failed(reason, matches, "homography", inliers)
    return _labelled(apply_homography(homography, np.array([centre]))[0], matches, inliers, homography, "homography")


def _fit_homography(matches: Matches, settings: OffsetSettings) -> tuple[np.ndarray | None, np.ndarray | None]:
    """MAGSAC++ over the matches, then least squares over its inliers (MAGSAC's
    own polish weights points by residual; an unweighted refit is steadier at
    the centre). The threshold is in the matched images' pixels."""
    homography, mask = cv2.findHomography(
        matches.centred,
        matches.offset,
        cv2.USAC_MAGSAC,
        settings.ransac_px * matches.offset_scale,
        maxIters=5000,
        confidence=0.9999,
    )
    if homography is None or mask is None:
        return None, None
    mask = mask.ravel().astype(bool)
    if mask.sum() >= 8:
        refined, _ = cv2.findHomography(matches.centred[mask], matches.offset[mask], 0)
        if refined is not None:
            homography = refined
    return homography / homography[2, 2], mask


def _fit_problem(
    homography: np.ndarray | None, inliers: int, matches: int, centre: tuple[float, float], settings: OffsetSettings
) -> str:
    """Why a fitted homography cannot be trusted at the centre, or ""."""
    if homography is None:
        return f"no homography fits the {matches} matches"
    if inliers < settings.min_inliers:
        return f"too few inliers: {inliers} of {matches} matches agree, {settings.min_inliers} needed"
    if inliers < settings.min_inlier_share * matches:
        return (
            f"the matches disagree: only {inliers} of {matches} fit one homography "
            f"(repeated patterns, or a moving subject?)"
        )
    rotation, anisotropy, scale = local_distortion(homography, centre)
    if abs(rotation) > settings.max_rotation_deg:
        return (
            f"the offset image is turned {rotation:+.0f}° against the centred image "
            f"(more than {settings.max_rotation_deg:g}°; portrait against landscape?)"
        )
    if anisotropy > settings.max_anisotropy or not settings.scale_range[0] <= scale <= settings.scale_range[1]:
        return (
            f"implausible fit at the centre: scale {scale:.2f}, stretch {anisotropy:.2f} "
            f"(a camera turning on a head gives neither)"
        )
    return ""


def local_distortion(homography: np.ndarray, point: tuple[float, float]) -> tuple[float, float, float]:
    """(in-plane rotation in degrees, anisotropy σ₁/σ₂, scale √|det|) of the
    homography's local linear map at ``point``; a mirror gives infinite anisotropy."""
    x, y = point
    h = homography
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    jacobian = (
        np.array([[h[0, 0] - u * h[2, 0], h[0, 1] - u * h[2, 1]], [h[1, 0] - v * h[2, 0], h[1, 1] - v * h[2, 1]]]) / w
    )
    determinant = float(np.linalg.det(jacobian))
    singular = np.linalg.svd(jacobian, compute_uv=False)
    if determinant <= 0 or singular[1] <= 0:
        return 0.0, math.inf, math.sqrt(abs(determinant))
    rotation = math.degrees(math.atan2(jacobian[1, 0] - jacobian[0, 1], jacobian[0, 0] + jacobian[1, 1]))
    return rotation, float(singular[0] / singular[1]), math.sqrt(determinant)


def apply_homography(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    """N×2 points mapped by a 3×3 homography."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    mapped = np.c_[points, np.ones(len(points))] @ np.asarray(homography, dtype=np.float64).T
    return mapped[:, :2] / mapped[:, 2:3]


def _mean_estimate(matches: Matches, settings: OffsetSettings) -> OffsetEstimate:
    """The thesis's label: the centre moved by the mean match displacement.
    It assumes both images have the same resolution, as the thesis's did."""
    (wc, hc), (wo, ho) = matches.centred_size, matches.offset_size
    if (wc, hc) != (wo, ho):
        raise ValueError(f"the thesis's mean method needs equal resolutions, got {wc}×{hc} and {wo}×{ho}")
    reason = _too_few(matches, settings)
    if reason:
        return _failed(reason, matches, "mean")
    shift = np.mean(matches.offset - matches.centred, axis=0)
    return _labelled(np.asarray(_centre(matches.centred_size)) + shift, matches, len(matches.centred), None, "mean")
