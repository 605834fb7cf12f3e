"""Input pipeline (thesis 4.4–4.5.1): labels CSV -> augmented batches. Where a
data set's images and masks are is selfcam_data/layout.py.

One example is read from disk, augmented and resized in NumPy/OpenCV:

1. the random **zoom crop** (thesis 3.1.1): a captured frame is at zoom level
   0 and its ``zoom`` column is the level n_gt that frames the subject once it
   is centred. Only when the subject is already near the centre (|dx| in the
   lowest 25 % of x bins and |dy| in the lowest 50 % of y bins) does the label
   ask for a zoom: the frame is cropped to a random level n (the centred
   window of 1 − n/20, as the digital zoom does) and labelled
   ``dz = n_gt − n``, with dx, dy rescaled to the cropped frame. Further out
   the label is ``dz = 0``: centre first, then zoom, which is also what keeps
   the subject in view in the closed loop.
2. the random **horizontal flip**, negating dx (so the pan direction swaps);
3. the resize to the network's square input;
4. the random **colour jitter** (brightness, contrast, saturation, hue).

Pixel-mean subtraction (Caffe BGR means for the saliency net, ImageNet
mean/std for the frame-to-action net) is the first thing the network's forward
pass does (``selfcam_jax.nets.pipeline``), on the device: the pipeline hands
over uint8 BGR frames, four times fewer bytes than float32.

Batches come from a thread pool (OpenCV releases the GIL) with a prefetch
queue. Every random draw is seeded by (seed, epoch, position in the epoch), so
an epoch is the same batches in the same order however often it is re-run:
that is what makes a killed-and-restarted training end where an uninterrupted
one does. Plant oversampling (thesis 4.5.1) doubles the index space and maps
the second half onto plant images. The train/val split is at object level.
"""

from __future__ import annotations

import concurrent.futures as futures
import hashlib
import json
import math
import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from rig.zoom import Z_MAX, window_fraction
from selfcam_data.labels import LabelRow, read_labels
from selfcam_data.layout import RECIPE_JSON, mask_name, resolve_image
from selfcam_jax.binning import BinSpec
from validation.problems import BadInput, bad_input


@dataclass(frozen=True)
class AugmentConfig:
    """What the training augmentations draw from (validation and test use
    only the zoom crop, seeded per image, as the thesis did)."""

    flip: bool = True
    brightness: float = 0.3  # multiply by 1 ± this
    contrast: float = 0.3  # blend with the mean grey by 1 ± this
    saturation: float = 0.3  # blend with the grey image by 1 ± this
    hue: float = 0.04  # rotate the hue by ± this share of the circle
    zoom_crop: bool = True
    zoom_gate_x: float = 0.25  # share of the x bins where zoom labels apply
    zoom_gate_y: float = 0.5  # share of the y bins

    def gate(self, bins: BinSpec) -> tuple[float, float]:
        """The |dx|, |dy| below which a frame gets a zoom label."""
        x = math.floor(self.zoom_gate_x * bins.x_bins) / bins.x_bins
        y = math.floor(self.zoom_gate_y * bins.y_bins) / bins.y_bins
        return x, y


EVAL_AUGMENT = AugmentConfig(flip=False, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


@dataclass(frozen=True)
class Example:
    """One labelled frame as the pipeline needs it."""

    image: Path
    mask: Path
    object_id: str
    scene_id: str
    subset: str
    is_plant: bool
    dx: float
    dy: float
    zoom: int  # the optimal level of the centred view
    width: int  # pixels across, as stored

    @classmethod
    def from_row(cls, csv_path: Path, row: LabelRow) -> Example:
        image = resolve_image(csv_path, row.image)
        return cls(
            image=image,
            mask=resolve_image(csv_path, mask_name(row.image)),
            object_id=row.object_id,
            scene_id=row.scene_id,
            subset=row.subset,
            is_plant=row.is_plant,
            dx=row.dx,
            dy=row.dy,
            zoom=row.zoom,
            width=row.width,
        )


def load_examples(csv_path: str | Path) -> list[Example]:
    """Every row of a labels CSV (checked by ``selfcam_data.labels.read_labels``)."""
    csv_path = Path(csv_path)
    rows = read_labels(csv_path)
    if not rows:
        raise bad_input(csv_path, "no labelled images")
    return [Example.from_row(csv_path, row) for row in rows]


def object_split(
    examples: Sequence[Example], val_fraction: float = 0.25, seed: int = 0
) -> tuple[list[Example], list[Example]]:
    """Train/val split at object level (thesis 4.5). A CSV that already has
    val rows (``selfcam synth`` splits its objects 75:25) keeps its split;
    otherwise the non-test objects, in an order fixed by the seed, fill the
    train side until it holds 1 − ``val_fraction`` of the images. No object
    is ever on both sides."""
    pool = [e for e in examples if e.subset != "test"]
    if any(e.subset == "val" for e in pool):
        train, val = subset(pool, "train"), subset(pool, "val")
        shared = {e.object_id for e in train} & {e.object_id for e in val}
        if shared:
            raise bad_input(
                "labels CSV",
                f"objects on both the train and the val side: {', '.join(sorted(shared)[:5])}",
                key="subset",
            )
        return train, val
    by_object: dict[str, list[Example]] = {}
    for example in pool:
        by_object.setdefault(example.object_id, []).append(example)
    order = sorted(by_object, key=lambda o: hashlib.sha256(f"{seed}:{o}".encode()).hexdigest())
    wanted, train, val = (1.0 - val_fraction) * len(pool), [], []
    for object_id in order:
        side = train if len(train) + len(by_object[object_id]) <= wanted else val
        side.extend(by_object[object_id])
    return train, val


def subset(examples: Sequence[Example], name: str) -> list[Example]:
    return [e for e in examples if e.subset == name]


def scene_kinds(dataset_dir: Path) -> dict[str, str]:
    """scene id -> "cluttered" / "uncluttered" from the data set's
    recipe.json: a ``scenes`` list of ``{"id", "cluttered"}``, or a
    ``selfcam synth`` recipe, whose scene plan is rebuilt from its seed."""
    recipe = dataset_dir / RECIPE_JSON
    if not recipe.is_file():
        return {}
    data = json.loads(recipe.read_text())
    if isinstance(data.get("scenes"), list):
        return {
            str(s["id"]): "cluttered" if s.get("cluttered", True) else "uncluttered"
            for s in data["scenes"]
            if isinstance(s, dict) and "id" in s
        }
    try:
        from selfcam_data.synth_recipe import SynthRecipe, plan_scenes

        plans = plan_scenes(SynthRecipe.from_json(data, str(recipe)))
    except (ImportError, BadInput):
        return {}
    return {p.scene_id: "cluttered" if p.cluttered else "uncluttered" for p in plans}


# ------------------------------------------------------------------ one example


@dataclass(frozen=True)
class Sample:
    frame: np.ndarray  # S×S×3 uint8 BGR
    mask: np.ndarray | None  # S×S float32 in {0, 1}
    dx: float
    dy: float
    dz: int


def read_image(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise bad_input(path, "cannot be read as an image")
    return image


def centre_crop(image: np.ndarray, level: int) -> np.ndarray:
    """The centred window the digital zoom keeps at ``level`` (rig.zoom)."""
    if level == 0:
        return image
    height, width = image.shape[:2]
    keep = window_fraction(level)
    w, h = max(1, round(width * keep)), max(1, round(height * keep))
    x0, y0 = (width - w) // 2, (height - h) // 2
    return image[y0 : y0 + h, x0 : x0 + w]


def zoom_choice(example: Example, augment: AugmentConfig, bins: BinSpec, rng: np.random.Generator) -> tuple[int, int]:
    """(crop level n, label dz) for one example (module doc, step 1)."""
    gate_x, gate_y = augment.gate(bins)
    if abs(example.dx) >= gate_x or abs(example.dy) >= gate_y:
        return 0, 0
    if not augment.zoom_crop:
        return 0, example.zoom
    # Levels that keep the subject's centre inside the cropped frame.
    levels = [n for n in range(Z_MAX + 1) if max(abs(example.dx), abs(example.dy)) < window_fraction(n)]
    level = int(rng.choice(levels))
    return level, example.zoom - level


def colour_jitter(frame: np.ndarray, augment: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation and hue changes, each by a random
    amount within the configured range, on a uint8 BGR frame."""
    image = frame.astype(np.float32)
    if augment.brightness:
        image *= rng.uniform(1 - augment.brightness, 1 + augment.brightness)
    if augment.contrast:
        grey = cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY).mean()
        image = grey + (image - grey) * rng.uniform(1 - augment.contrast, 1 + augment.contrast)
    if augment.saturation:
        grey = cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY)
        factor = rng.uniform(1 - augment.saturation, 1 + augment.saturation)
        image = grey[..., None] + (image - grey[..., None]) * factor
    image = np.clip(image, 0, 255).astype(np.uint8)
    if augment.hue:
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV_FULL)
        shift = int(round(rng.uniform(-augment.hue, augment.hue) * 256))
        hsv[..., 0] = (hsv[..., 0].astype(np.int32) + shift).astype(np.uint8)  # wraps mod 256
        image = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR_FULL)
    return image


@dataclass(frozen=True)
class Draw:
    """What the augmentations drew for one example, and its updated labels."""

    level: int  # zoom crop level
    flip: bool
    dx: float
    dy: float
    dz: int


def draw_labels(
    example: Example, augment: AugmentConfig, bins: BinSpec, rng: np.random.Generator, train: bool = True
) -> Draw:
    """The zoom crop and flip for one example and the labels they give; also
    used without the pixels (class weights see the labels training sees)."""
    level, dz = zoom_choice(example, augment, bins, rng)
    keep = window_fraction(level)
    flip = bool(train and augment.flip and rng.random() < 0.5)
    dx, dy = example.dx / keep, example.dy / keep
    return Draw(level, flip, -dx if flip else dx, dy, dz)


def make_sample(
    example: Example,
    size: int,
    augment: AugmentConfig,
    bins: BinSpec,
    rng: np.random.Generator,
    with_mask: bool = False,
    train: bool = True,
) -> Sample:
    """Read, crop, flip, resize and jitter one example; labels updated to match."""
    draw = draw_labels(example, augment, bins, rng, train)
    frame = _crop_flip_resize(read_image(example.image), draw, size)
    if train:
        frame = colour_jitter(frame, augment, rng)
    mask = None
    if with_mask:
        mask = _crop_flip_resize(read_image(example.mask, cv2.IMREAD_GRAYSCALE), draw, size)
        mask = (mask > 127).astype(np.float32)
    return Sample(frame, mask, draw.dx, draw.dy, draw.dz)


def _crop_flip_resize(image: np.ndarray, draw: Draw, size: int) -> np.ndarray:
    image = centre_crop(image, draw.level)
    if draw.flip:
        image = image[:, ::-1]
    return cv2.resize(np.ascontiguousarray(image), (size, size), interpolation=cv2.INTER_AREA)


# ------------------------------------------------------------------ batches


@dataclass(frozen=True)
class PipelineConfig:
    image_size: int = 128
    batch_size: int = 16
    oversample_plants: bool = True
    workers: int = 2
    prefetch: int = 2
    seed: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    bins: BinSpec = field(default_factory=BinSpec)


def epoch_order(
    examples: Sequence[Example], epoch: int, seed: int, oversample_plants: bool, shuffle: bool = True
) -> np.ndarray:
    """Example indices of one epoch. With oversampling the index space is
    doubled and the second half is mapped onto plant images (thesis 4.5.1)."""
    n = len(examples)
    rng = np.random.default_rng([seed, epoch, 0])
    indices = np.arange(n)
    plants = np.array([i for i, e in enumerate(examples) if e.is_plant])
    if oversample_plants and plants.size:
        second_half = plants[rng.integers(0, plants.size, n)]
        indices = np.concatenate([indices, second_half])
    return rng.permutation(indices) if shuffle else indices


class Batches:
    """Iterate one epoch's batches: dicts of NumPy arrays ``frames`` (B×S×S×3
    uint8), ``mask`` (B×S×S×1, when asked for) and the labels ``dx, dy``
    (float32) and ``dz`` (int32). ``train`` turns on shuffling, oversampling and the
    random augmentations; otherwise every image is seen once, in order, with
    a zoom crop seeded by its position."""

    def __init__(
        self,
        examples: Sequence[Example],
        config: PipelineConfig,
        epoch: int = 0,
        train: bool = True,
        with_mask: bool = False,
        shard: tuple[int, int] = (0, 1),
        drop_last: bool | None = None,
    ):
        self.examples = list(examples)
        self.config, self.epoch, self.train, self.with_mask = config, epoch, train, with_mask
        self.shard = shard  # (this process, processes): each reads its slice of every batch
        order = epoch_order(self.examples, epoch, config.seed, train and config.oversample_plants, shuffle=train)
        drop_last = train if drop_last is None else drop_last
        batch = config.batch_size
        count = len(order) // batch if drop_last else math.ceil(len(order) / batch)
        self.batches = [order[i * batch : (i + 1) * batch] for i in range(count)]

    def __len__(self) -> int:
        return len(self.batches)

    def _rng(self, position: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, self.epoch, 1, position])

    @property
    def augment(self) -> AugmentConfig:
        if self.train:
            return self.config.augment
        return replace(
            EVAL_AUGMENT,
            zoom_crop=self.config.augment.zoom_crop,
            zoom_gate_x=self.config.augment.zoom_gate_x,
            zoom_gate_y=self.config.augment.zoom_gate_y,
        )

    def _sample(self, position: int, index: int) -> Sample:
        return make_sample(
            self.examples[index],
            self.config.image_size,
            self.augment,
            self.config.bins,
            self._rng(position),
            self.with_mask,
            self.train,
        )

    def draws(self) -> list[Draw]:
        """What the augmentations draw for every sample of the epoch, in batch
        order, as its batches will carry them, without reading a pixel."""
        return [
            draw_labels(
                self.examples[int(index)],
                self.augment,
                self.config.bins,
                self._rng(number * self.config.batch_size + offset),
                self.train,
            )
            for number, batch in enumerate(self.batches)
            for offset, index in enumerate(batch)
        ]

    def labels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dx, dy, dz) of every sample of the epoch, as its batches will carry them."""
        draws = self.draws()
        return (
            np.array([d.dx for d in draws], np.float32),
            np.array([d.dy for d in draws], np.float32),
            np.array([d.dz for d in draws], np.int32),
        )

    def _assemble(self, batch_number: int, pool: futures.Executor) -> dict[str, np.ndarray]:
        indices = self.batches[batch_number]
        process, processes = self.shard
        per_process = math.ceil(len(indices) / processes)
        start = process * per_process
        positions = range(
            batch_number * self.config.batch_size + start,
            batch_number * self.config.batch_size + min(start + per_process, len(indices)),
        )
        samples = list(pool.map(lambda p: self._sample(p, int(indices[p % self.config.batch_size])), positions))
        return collate(samples)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Batches in order, assembled ahead by a background thread."""
        ready: queue.Queue = queue.Queue(maxsize=max(1, self.config.prefetch))
        stop = threading.Event()

        def produce() -> None:
            with futures.ThreadPoolExecutor(max(1, self.config.workers)) as pool:
                try:
                    for number in range(len(self.batches)):
                        if stop.is_set():
                            return
                        ready.put(self._assemble(number, pool))
                except BaseException as error:  # handed to the consumer, raised there
                    ready.put(error)
                    return
            ready.put(None)

        thread = threading.Thread(target=produce, daemon=True)
        thread.start()
        try:
            while (item := ready.get()) is not None:
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():  # unblock a producer waiting on a full queue
                try:
                    ready.get_nowait()
                except queue.Empty:
                    thread.join(0.05)


def collate(samples: Sequence[Sample]) -> dict[str, np.ndarray]:
    """Stack samples; the head targets are made on the device from dx, dy, dz."""
    dx = np.array([s.dx for s in samples], np.float32)
    dy = np.array([s.dy for s in samples], np.float32)
    dz = np.array([s.dz for s in samples], np.int32)
    batch = {"frames": np.stack([s.frame for s in samples]), "dx": dx, "dy": dy, "dz": dz}
    if samples and samples[0].mask is not None:
        batch["mask"] = np.stack([s.mask for s in samples])[..., None]
    return batch
