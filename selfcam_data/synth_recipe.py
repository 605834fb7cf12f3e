"""What a synthetic data set is made from (``recipe.json``) and the scenes a
recipe plans: every draw comes from the recipe's seed, so a recipe rebuilds
its set exactly (selfcam_data/synth.py makes them).

Randomised so that a model trained here has a chance on real photographs:
plants and everyday objects (or, ``subjects = "plants"``, plants only among
neighbours, as on a lab bench; or ``subjects = "roster"``, rows of pots laid
out as a roster lays them out, seen through one fixed lens), cluttered and
plain scenes, camera height, lens (chosen per object so the optimal zoom
levels cover 0..16, except on a roster's bench), growth day, lighting, white
balance, vignetting, blur, sensor noise and JPEG artefacts.

The split is at object level: whole scenes are held out as test, the other
scenes' objects are split train/val 75:25.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from rig.sim.world import Lighting
from rig.zoom import Z_MAX
from validation.problems import ProblemList, bad_input
from validation.toml import Field, check_table, in_range, one_of

# Bump when a change here or in selfcam_data/synth.py makes a recipe give other images or labels.
GENERATOR_VERSION = 2
# 1: OpenCV's RNG was not reseeded per scene (sets rebuild exactly only with --workers 1).
ROSTER_LENS = (2.0, 3.2)  # a roster bench's lens, focal length / image width (the example site's: 2.5)


@dataclass(frozen=True)
class SynthRecipe:
    """Every setting that changes the data set (recipe.json)."""

    images: int = 1000  # at least this many images are planned (whole scenes)
    seed: int = 0
    width: int = 640  # images are stored at this size ...
    height: int = 360
    capture_width: int = 640  # ... after being rendered and labelled at this one
    capture_height: int = 360
    offsets: int = 12  # offset images per object and angle
    angles: int = 2
    attempts: int = 5
    reach: float = 0.9  # offsets put the centred point at most this far from the centre
    plain_share: float = 0.3  # uncluttered scenes (thesis 3.1.4.1)
    plant_share: float = 0.5
    test_share: float = 0.1  # of the scenes; 1 makes a held-out test set
    val_share: float = 0.25  # of the other scenes' objects
    max_subjects: int = 3
    max_day: int = 20
    world: str = "procedural"  # or "photo": real plant photographs (training sources only, never test-only ones)
    # or "mixed": each scene drawn photo or procedural, half and half
    subjects: str = "any"  # or "plants": a lab bench, see ScenePlan.plants_only; or "roster": see ScenePlan.roster
    generator: int = GENERATOR_VERSION

    @property
    def per_object(self) -> int:
        return self.angles * (self.offsets + 1)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: object, source: str) -> SynthRecipe:
        if not isinstance(data, dict):
            raise bad_input(source, "a recipe is a JSON object of settings")
        problems = ProblemList(source)
        checked = check_table(data, RECIPE_FIELDS, problems, None, "recipe")
        problems.raise_if_any()
        recipe = cls(**{key: (float(v) if isinstance(getattr(cls, key), float) else v) for key, v in checked.items()})
        recipe.check(source)
        return recipe

    def check(self, source: str = "command line") -> None:
        """Raise BadInput naming every setting out of range."""
        problems = ProblemList(source)
        key = (lambda name: "--" + name.replace("_", "-")) if source == "command line" else (lambda name: name)
        for name, rule in RECIPE_FIELDS.items():
            message = rule.problem(getattr(self, name))
            if message:
                problems.add(message, key=key(name), value=getattr(self, name))
        if (
            min(self.width, self.height, self.capture_width, self.capture_height) > 0
            and abs(self.width / self.height - self.capture_width / self.capture_height) > 0.01
        ):
            problems.add(
                f"the stored size must keep the capture's aspect ratio "
                f"({self.capture_width}×{self.capture_height}); images are resized, not cropped",
                key=key("width"),
                value=f"{self.width}×{self.height}",
            )
        if self.generator != GENERATOR_VERSION:
            problems.add(
                f"this selfcam makes sets with generator {GENERATOR_VERSION}; an older recipe cannot be "
                f"rebuilt exactly by it",
                key=key("generator"),
                value=self.generator,
            )
        problems.raise_if_any()


# What each setting may be (the whole numbers must be whole; the shares are numbers).
_CHOICES = {"world": one_of("procedural", "photo", "mixed"), "subjects": one_of("any", "plants", "roster")}
_RANGES = {
    "images": (1, 10**7),
    "width": (16, 8192),
    "height": (16, 8192),
    "capture_width": (64, 8192),
    "capture_height": (64, 8192),
    "offsets": (0, 1000),
    "angles": (1, 36),
    "attempts": (1, 100),
    "max_subjects": (1, 8),
    "max_day": (0, 365),
    "reach": (0.05, 1.0),
    "plain_share": (0, 1),
    "plant_share": (0, 1),
    "test_share": (0, 1),
    "val_share": (0, 1),
}
RECIPE_FIELDS: dict[str, Field] = {
    f.name: Field(
        (int, float) if isinstance(f.default, float) else (type(f.default),),
        default=f.default,
        check=in_range(*_RANGES[f.name]) if f.name in _RANGES else _CHOICES.get(f.name),
    )
    for f in fields(SynthRecipe)
}


@dataclass(frozen=True)
class ScenePlan:
    """One scene's draws: everything but what the world draws from its own seed."""

    index: int
    world_seed: int
    cluttered: bool
    clutter: int
    rig_height_m: float
    day: int
    lighting: Lighting
    jpeg_quality: int  # 0 = stored without JPEG artefacts
    zoom_targets: tuple[int, ...]  # per subject: the zoom level its lens is chosen for (none on a roster's bench)
    subsets: tuple[str, ...] = ()
    world: str = "procedural"  # the world kind this scene is drawn in
    # Every subject a plant among neighbours at a roster's spacing (everyday
    # objects only as distractors), and no offset image labelled about a plant
    # while another plant is nearer the image centre.
    plants_only: bool = False
    # A roster's bench instead (World.for_roster): each plant's id and stored
    # (pan, tilt), in rows; every plant a subject, all seen through one lens
    # (``focal_widths``), so a plant looks as large as it is, as on a site.
    roster: tuple[tuple[str, float, float], ...] = ()
    focal_widths: float = 2.5  # the lens where no subject's own is chosen: focal length / image width

    @property
    def scene_id(self) -> str:
        return f"w{self.world_seed}"

    @property
    def subject_count(self) -> int:
        return len(self.roster) or len(self.zoom_targets)


def plan_scenes(recipe: SynthRecipe) -> list[ScenePlan]:
    """Scenes until the planned images reach ``recipe.images``; scene i's draws
    depend only on (seed, i), so a larger set starts with the smaller one's scenes."""
    scenes: list[ScenePlan] = []
    planned = 0
    while planned < recipe.images:
        scenes.append(_draw_scene(recipe, len(scenes)))
        planned += recipe.per_object * scenes[-1].subject_count
    return _assign_subsets(recipe, scenes)


def _draw_scene(recipe: SynthRecipe, index: int) -> ScenePlan:
    rng = np.random.default_rng([recipe.seed, index, 7])
    cluttered = bool(rng.random() >= recipe.plain_share)
    plan = ScenePlan(
        index=index,
        world_seed=recipe.seed * 1_000_000 + index,
        cluttered=cluttered,
        clutter=int(rng.integers(10, 71)) if cluttered else 0,
        rig_height_m=float(rng.uniform(0.35, 1.1)),
        day=int(rng.integers(0, recipe.max_day + 1)),
        lighting=_lighting(rng, cluttered),
        jpeg_quality=int(rng.integers(55, 96)) if rng.random() < 0.5 else 0,
        zoom_targets=tuple(
            int(z) for z in rng.integers(0, Z_MAX + 1, size=int(rng.integers(1, recipe.max_subjects + 1)))
        ),
    )
    plan = replace(plan, world=_scene_world(recipe, index), plants_only=recipe.subjects != "any")
    if recipe.subjects == "roster":
        # Its own stream, so the other draws are those of a "plants" recipe with the same seed.
        roster_rng = np.random.default_rng([recipe.seed, index, 9])
        roster = _draw_roster(roster_rng, plan.rig_height_m, f"s{plan.world_seed}")
        plan = replace(plan, zoom_targets=(), roster=roster, focal_widths=float(roster_rng.uniform(*ROSTER_LENS)))
    return plan


def _draw_roster(rng: np.random.Generator, rig_height_m: float, scene: str) -> tuple[tuple[str, float, float], ...]:
    """One or two rows of two to four pots, as a lab sets them out in front of
    the rig: the front row 0.7–1.3 m out, the rows 0.3–0.55 m apart, the pots
    0.12–0.25 m apart along a row (the example roster's: 0.16–0.19 m), each
    stored position a little off the regular grid. Ids are "<scene>-r<row>p<k>",
    so no two scenes share a plant (the split is by plant)."""
    rows, per_row = int(rng.integers(1, 3)), int(rng.integers(2, 5))
    front, row_gap, spacing = rng.uniform(0.7, 1.3), rng.uniform(0.3, 0.55), rng.uniform(0.12, 0.25)
    centre_pan = rng.uniform(-15.0, 15.0)
    plants = []
    for row in range(rows):
        distance = front + row * row_gap
        tilt = -math.degrees(math.atan2(rig_height_m, distance))
        step = math.degrees(spacing / distance)
        for k in range(per_row):
            pan = centre_pan + (k - (per_row - 1) / 2) * step + rng.normal(0, 0.5)
            plants.append(
                (f"{scene}-r{row + 1}p{k + 1}", round(float(pan), 2), round(float(tilt + rng.normal(0, 0.5)), 2))
            )
    return tuple(plants)


def _scene_world(recipe: SynthRecipe, index: int) -> str:
    """The recipe's world, or for "mixed" a draw of its own (so the other draws
    are those of a single-world recipe with the same seed)."""
    if recipe.world != "mixed":
        return recipe.world
    return "photo" if np.random.default_rng([recipe.seed, index, 8]).random() < 0.5 else "procedural"


def _lighting(rng: np.random.Generator, cluttered: bool) -> Lighting:
    """Wide for cluttered scenes; the plain ones had 'a strong overhead lamp' (thesis 3.1.4.1)."""
    if not cluttered:
        return Lighting(
            gain=float(rng.uniform(0.9, 1.2)),
            white_balance=tuple(float(v) for v in rng.uniform(0.95, 1.05, 3)),
            vignette=float(rng.uniform(0.0, 0.15)),
            blur_sigma=float(rng.choice([0.0, 0.0, 1.0])),
            noise_sigma=float(rng.uniform(0.5, 3.0)),
        )
    return Lighting(
        gain=float(rng.uniform(0.45, 1.5)),
        white_balance=tuple(float(v) for v in rng.uniform(0.7, 1.3, 3)),
        vignette=float(rng.uniform(0.0, 0.5)),
        blur_sigma=float(rng.choice([0.0, 0.0, 0.0, 1.0, 2.0, 3.5])),
        noise_sigma=float(rng.uniform(0.5, 8.0)),
    )


def _assign_subsets(recipe: SynthRecipe, scenes: list[ScenePlan]) -> list[ScenePlan]:
    """Whole scenes to test (so test objects sit in scenes training never saw),
    then the other scenes' objects to train/val by object."""
    rng = np.random.default_rng([recipe.seed, 2])
    test_count = round(recipe.test_share * len(scenes))
    if recipe.test_share > 0 and len(scenes) > 1:
        test_count = max(1, test_count)
    test = set(rng.permutation(len(scenes))[:test_count].tolist())
    objects = [(s.index, k) for s in scenes if s.index not in test for k in range(s.subject_count)]
    val_count = round(recipe.val_share * len(objects))
    val = {objects[i] for i in rng.permutation(len(objects))[:val_count].tolist()}
    return [
        replace(
            s,
            subsets=tuple(
                "test" if s.index in test else "val" if (s.index, k) in val else "train" for k in range(s.subject_count)
            ),
        )
        for s in scenes
    ]
