"""The input pipeline: every augmentation moves the labels with the pixels,
the split is at object level, plants are oversampled, epochs are reproducible."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tiny_dataset import make_dataset

from rig.zoom import window_fraction
from selfcam_jax.binning import BinSpec
from selfcam_jax.data import (
    EVAL_AUGMENT,
    AugmentConfig,
    Batches,
    PipelineConfig,
    colour_jitter,
    draw_labels,
    epoch_order,
    load_examples,
    make_sample,
    object_split,
)
from validation.problems import BadInput

BINS = BinSpec()


@pytest.fixture(scope="module")
def examples(tmp_path_factory) -> list:
    return load_examples(make_dataset(tmp_path_factory.mktemp("tiny"), objects=8, views=6))


def mask_offset(mask: np.ndarray) -> tuple[float, float]:
    """The mask's bounding-box centre as normalised offsets (docs/conventions.md, Offsets)."""
    ys, xs = np.nonzero(mask > 0.5)
    size = mask.shape[0]
    u, v = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
    return (u - size / 2) / (size / 2), -(v - size / 2) / (size / 2)


def test_split_is_at_object_level(examples):
    train, val = object_split(examples, 0.25, seed=3)
    assert not {e.object_id for e in train} & {e.object_id for e in val}
    assert all(e.subset != "test" for e in train + val)
    assert len(train) + len(val) == sum(e.subset != "test" for e in examples)
    assert 0.5 <= len(train) / (len(train) + len(val)) <= 0.75


def test_a_csv_val_split_is_kept_and_checked(examples):
    marked = [dataclasses.replace(e, subset="val") if e.object_id == "obj1" else e for e in examples]
    train, val = object_split(marked)
    assert {e.object_id for e in val} == {"obj1"}
    leaky = marked + [dataclasses.replace(marked[0], subset="val")]
    with pytest.raises(BadInput, match="both the train and the val side"):
        object_split(leaky)


@pytest.mark.parametrize("seed", range(6))
def test_flip_and_zoom_crop_move_labels_with_pixels(examples, seed):
    """Whatever the draw, the subject's mask sits where the updated label says."""
    rng = np.random.default_rng(seed)
    size = 96
    for example in examples:
        sample = make_sample(
            example, size, AugmentConfig(), BINS, np.random.default_rng(rng.integers(1 << 30)), with_mask=True
        )
        if sample.mask[[0, -1], :].any() or sample.mask[:, [0, -1]].any():
            continue  # the subject is cut by the frame edge: its visible box is off-centre
        mx, my = mask_offset(sample.mask)
        # A pixel of the stored 96×54 image is at most ~2/54 of the half-height; crops magnify it.
        keep = example.dx / sample.dx if sample.dx else 1.0
        tolerance = 2.5 / (54 / 2) / max(abs(keep), 0.2)
        assert mx == pytest.approx(sample.dx, abs=tolerance)
        assert my == pytest.approx(sample.dy, abs=tolerance)


def test_zoom_labels_only_near_the_centre(examples):
    gate_x, gate_y = AugmentConfig().gate(BINS)
    assert (gate_x, gate_y) == (pytest.approx(7 / 30), pytest.approx(7 / 15))
    for index, example in enumerate(examples):
        draw = draw_labels(example, AugmentConfig(flip=False), BINS, np.random.default_rng(index))
        if abs(example.dx) >= gate_x or abs(example.dy) >= gate_y:
            assert (draw.level, draw.dz) == (0, 0)
        else:
            assert draw.dz == example.zoom - draw.level
            assert draw.dx == pytest.approx(example.dx / window_fraction(draw.level))
            assert max(abs(draw.dx), abs(draw.dy)) < 1


def test_flip_negates_dx(examples):
    example = next(e for e in examples if abs(e.dx) > 0.3)
    flips = {draw_labels(example, AugmentConfig(), BINS, np.random.default_rng(s)).dx for s in range(20)}
    assert sorted(flips) == pytest.approx(sorted({example.dx, -example.dx}))


def test_colour_jitter_changes_pixels_within_range():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (16, 16, 3)).astype(np.uint8)
    assert np.array_equal(colour_jitter(frame, EVAL_AUGMENT, rng), frame)
    jittered = colour_jitter(frame, AugmentConfig(), np.random.default_rng(1))
    assert jittered.shape == frame.shape and jittered.dtype == np.uint8
    assert not np.array_equal(jittered, frame)
    bright = colour_jitter(
        np.full((4, 4, 3), 100, np.uint8), AugmentConfig(brightness=0.2, contrast=0, saturation=0, hue=0), rng
    )
    assert 80 <= bright.mean() <= 120


def test_plant_oversampling_doubles_the_index_space(examples):
    order = epoch_order(examples, epoch=1, seed=0, oversample_plants=True, shuffle=False)
    n = len(examples)
    assert len(order) == 2 * n
    assert list(order[:n]) == list(range(n))
    assert all(examples[i].is_plant for i in order[n:])
    assert len(epoch_order(examples, 1, 0, oversample_plants=False)) == n


def test_epochs_are_reproducible_and_labels_match_batches(examples):
    config = PipelineConfig(image_size=32, batch_size=4, workers=2)
    first = list(Batches(examples, config, epoch=2))
    again = list(Batches(examples, config, epoch=2))
    other = list(Batches(examples, config, epoch=3))
    assert all(np.array_equal(a["frames"], b["frames"]) for a, b in zip(first, again))
    assert not all(np.array_equal(a["frames"], b["frames"]) for a, b in zip(first, other))
    dx, dy, dz = Batches(examples, config, epoch=2).labels()
    assert np.allclose(dx, np.concatenate([b["dx"] for b in first]))
    assert np.array_equal(dz, np.concatenate([b["dz"] for b in first]))
    batch = first[0]
    assert batch["frames"].shape == (4, 32, 32, 3) and batch["frames"].dtype == np.uint8


def test_eval_batches_cover_every_image_once_in_order(examples):
    config = PipelineConfig(image_size=24, batch_size=5)
    batches = list(Batches(examples, config, train=False))
    assert sum(len(b["dx"]) for b in batches) == len(examples)
    gate_x, _ = AugmentConfig().gate(BINS)
    far = [i for i, e in enumerate(examples) if abs(e.dx) >= gate_x]
    dx = np.concatenate([b["dx"] for b in batches])
    assert np.allclose(dx[far], [examples[i].dx for i in far])  # no flip at evaluation


def test_process_shards_split_each_batch(examples):
    config = PipelineConfig(image_size=16, batch_size=4)
    whole = next(iter(Batches(examples, config, epoch=1)))
    halves = [next(iter(Batches(examples, config, epoch=1, shard=(p, 2)))) for p in (0, 1)]
    assert np.array_equal(np.concatenate([h["frames"] for h in halves]), whole["frames"])


def test_an_unreadable_image_is_bad_input(examples, tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    example = dataclasses.replace(examples[0], image=broken)
    with pytest.raises(BadInput, match="cannot be read"):
        make_sample(example, 16, AugmentConfig(), BINS, np.random.default_rng(0))
    with pytest.raises(BadInput, match="cannot be read"):
        list(Batches([example] * 4, PipelineConfig(image_size=16, batch_size=2)))
