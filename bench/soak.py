"""Soak test of the nightly run: many simulated nights, each with random faults
(a camera or gimbal that drops out or is unplugged, a model that returns NaN,
raises, oscillates, wanders off or never converges, a disk that fills up, a
power cut at a random write), each night run again until complete, as the
service after a restart or a person in the morning would, then audited: no
image lost, duplicated or corrupt, and every failure recorded.

    python -m bench.soak --nights 30 --seed 1      # prints the summary as JSON
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as dt
import json
import math
import os
import random
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.faults import Fault, FaultPlan, FaultyCamera, FaultyGimbal
from rig.rig import Rig
from scheduler.captures import CaptureStore
from scheduler.journal import Journal, audit_night
from scheduler.rigs import BuiltRig, build_rig
from scheduler.roster import Roster, load_roster
from scheduler.runner import NightHooks, NightOutcome, NightRequest, run_night, sim_day
from scheduler.site import Site, load_site
from selfcam_jax.action import Action
from selfcam_jax.policy import Policy

EXAMPLE_SITE = Path(__file__).resolve().parents[1] / "configs" / "site.example.toml"
POLICY_FAULTS = ("nan", "raise", "oscillate", "wander", "stall")
MAX_RUNS_PER_NIGHT = 5


class PowerCut(BaseException):
    """The power went: nothing after this point of the night happened. A
    BaseException, so that nothing in the night mistakes it for an error it
    may handle and carry on."""


class MisbehavingPolicy:
    """A model that misbehaves on every frame, the way broken ones do."""

    def __init__(self, inner: Policy, kind: str, name: str = "faulty-model"):
        if kind not in POLICY_FAULTS:
            raise ValueError(f"policy faults are {', '.join(POLICY_FAULTS)}, not {kind!r}")
        self.inner, self.kind, self.name, self.model_id = inner, kind, name, f"faulty-{kind}"
        self.calls = 0

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action:
        self.calls += 1
        sign = 1 if self.calls % 2 else -1
        if self.kind == "nan":
            return Action(dx=math.nan, dy=0.0, dz=0, pan_dir=1, tilt_dir=0, zoom_dir=0)
        if self.kind == "raise":
            raise RuntimeError("model failed: shapes (1, 7, 7, 512) and (2048, 6) do not match")
        if self.kind == "oscillate":
            return Action.from_offsets(0.4 * sign, 0.0, 0)
        if self.kind == "wander":
            return Action.from_offsets(0.6, 0.0, 0)
        return Action.from_offsets(0.03 * sign, 0.03 * sign, 0)  # stall: small moves forever


@dataclass
class NightFaults:
    """What goes wrong on one simulated night."""

    camera: list[Fault] = field(default_factory=list)
    gimbal: list[Fault] = field(default_factory=list)
    policy: str = ""  # a POLICY_FAULTS kind for the model
    fallback_too: bool = False  # the classical fallback misbehaves as well
    disk_full_after: int | None = None  # free-space checks that pass before the disk reads as full
    power_cut_at: int | None = None  # the durable write (fsync or rename) at which the power goes

    def kinds(self) -> list[str]:
        return (
            [f"camera {f.kind}" + _length(f) for f in self.camera]
            + [f"gimbal {f.kind}" + _length(f) for f in self.gimbal]
            + ([f"policy {self.policy}" + (" + fallback" if self.fallback_too else "")] if self.policy else [])
            + (["disk full"] if self.disk_full_after is not None else [])
            + (["power cut"] if self.power_cut_at is not None else [])
        )


def _length(fault: Fault) -> str:
    if fault.kind != "unplug":
        return ""
    return " (for good)" if math.isinf(fault.seconds) else (" (long)" if fault.seconds > 20 else " (short)")


def draw_faults(rng: random.Random, plants: int) -> NightFaults:
    """One to three faults. Power cuts come alone: a torn journal line may hold
    the only record of a retry, and the audit counts those exactly."""
    faults = NightFaults()
    menu = ["camera", "gimbal", "policy", "disk", "power"]
    for pick in rng.sample(menu, rng.randint(1, 3)):
        if pick == "power":
            return NightFaults(power_cut_at=rng.randint(1, 12 * plants))
        if pick == "camera":
            faults.camera.append(_device_fault(rng, ("dropout", "unplug", "bad_frame"), calls=6 * plants))
        elif pick == "gimbal":
            faults.gimbal.append(_device_fault(rng, ("dropout", "unplug", "alarm"), calls=4 * plants))
        elif pick == "policy":
            faults.policy, faults.fallback_too = rng.choice(POLICY_FAULTS), rng.random() < 0.25
        else:
            faults.disk_full_after = rng.randint(0, plants - 1)
    return faults


def _device_fault(rng: random.Random, kinds: tuple[str, ...], calls: int) -> Fault:
    kind = rng.choice(kinds)
    at = rng.randint(1, calls)
    if kind == "dropout":
        return Fault(kind, at, calls=rng.randint(1, 3))
    if kind == "unplug":
        return Fault(kind, at, seconds=rng.choice([5.0, 120.0, math.inf]))
    return Fault(kind, at)


def faulty_rigs(
    camera: list[Fault], gimbal: list[Fault], plans: list[FaultPlan]
) -> Callable[[Site, Roster, int], BuiltRig]:
    """A rig builder whose camera and gimbal suffer these faults; each rig it
    builds appends its two fault plans (what fired) to ``plans``."""

    def build(site: Site, roster: Roster, day: int) -> BuiltRig:
        built = build_rig(site, roster, day)
        rig = built.rig
        camera_plan, gimbal_plan = FaultPlan("camera", list(camera)), FaultPlan("gimbal", list(gimbal))
        plans.extend([camera_plan, gimbal_plan])
        faulty = Rig(
            FaultyCamera(rig.camera, rig.clock, camera_plan),
            FaultyGimbal(rig.gimbal, rig.clock, gimbal_plan),
            rig.zoom,
            rig.clock,
        )
        return dataclasses.replace(built, rig=faulty)

    return build


class DiskGauge:
    """Free space that runs out after some checks (the captures filling a disk)."""

    def __init__(self, passes: int):
        self.passes, self.checks = passes, 0

    def __call__(self) -> int:
        self.checks += 1
        return 10**12 if self.checks <= self.passes else 10**6


@contextlib.contextmanager
def power_cut_at(write: int, rng: random.Random) -> Iterator[Counter]:
    """Cut the power at the ``write``-th durable write (fsync or rename) of the
    block. A cut at an append's fsync also loses an unsynced tail of the file,
    as a real one may: the last line is torn."""
    real_fsync, real_replace, seen = os.fsync, os.replace, Counter()

    def strike() -> None:
        seen["writes"] += 1
        if seen["writes"] == write:
            seen["cut"] += 1
            raise PowerCut(f"power cut at durable write {write}")

    def fsync(fd: int) -> None:
        strike_path = os.readlink(f"/proc/self/fd/{fd}")
        try:
            strike()
        except PowerCut:
            _tear_last_line(Path(strike_path), rng)
            raise
        real_fsync(fd)

    def replace(src, dst) -> None:
        strike()
        real_replace(src, dst)

    os.fsync, os.replace = fsync, replace
    try:
        yield seen
    finally:
        os.fsync, os.replace = real_fsync, real_replace


def _tear_last_line(path: Path, rng: random.Random) -> None:
    if path.suffix not in (".csv", ".jsonl") or not path.is_file():
        return
    data = path.read_bytes()
    start = data.rfind(b"\n", 0, len(data) - 1) + 1
    if len(data) - start > 1:
        os.truncate(path, start + rng.randint(1, len(data) - start - 1))


@dataclass
class Soak:
    site: Site
    roster: Roster
    out: Path
    rng: random.Random
    counts: Counter = field(default_factory=Counter)
    faults: Counter = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)

    def night(self, index: int) -> None:
        night = dt.date.fromisoformat(self.site.sim.planted) + dt.timedelta(days=index)
        faults = draw_faults(self.rng, len(self.roster.enabled))
        for kind in faults.kinds():
            self.faults[kind] += 1
        plans: list[FaultPlan] = []
        seen_images: set[str] = set()
        outcomes = []
        for attempt in range(MAX_RUNS_PER_NIGHT):
            outcome = self._run(night, faults if attempt == 0 else NightFaults(), plans)
            seen_images |= self._images_on_disk(night)
            outcomes.append(outcome)
            if outcome is not None and outcome.complete:
                break
        self._audit(night, faults, plans, outcomes, seen_images)

    def _run(self, night: dt.date, faults: NightFaults, plans: list[FaultPlan]) -> NightOutcome | None:
        self.counts["runs"] += 1
        request = NightRequest(self.site, self.roster, night, sim_day(self.site, night), out=self.out)
        hooks = NightHooks(
            build_rig=faulty_rigs(faults.camera, faults.gimbal, plans),
            wrap_policy=(lambda p: MisbehavingPolicy(p, faults.policy)) if faults.policy else (lambda p: p),
            wrap_fallback=(lambda p: MisbehavingPolicy(p, faults.policy, name=p.name))
            if faults.fallback_too
            else (lambda p: p),
            free_bytes=DiskGauge(faults.disk_full_after) if faults.disk_full_after is not None else None,
        )
        cut = power_cut_at(faults.power_cut_at, self.rng) if faults.power_cut_at else contextlib.nullcontext()
        try:
            with cut:
                return run_night(request, hooks=hooks)
        except PowerCut:
            self.counts["power cuts"] += 1
            return None

    def _images_on_disk(self, night: dt.date) -> set[str]:
        folder = self.out / night.isoformat()
        return {f"{night.isoformat()}/{p.name}" for p in folder.glob("*.png")} if folder.is_dir() else set()

    def _audit(
        self, night: dt.date, faults: NightFaults, plans: list[FaultPlan], outcomes: list, seen_images: set[str]
    ) -> None:
        store = CaptureStore(self.out)
        journal = Journal(self.out, night)
        problems = audit_night(store, night)
        on_disk = self._images_on_disk(night)
        lost = seen_images - on_disk
        per_plant = Counter(image.split("/")[1].split("_")[0] for image in on_disk)
        rows = [r for r in store.rows() if r["night"] == night.isoformat()]
        self.counts["nights"] += 1
        self.counts["images"] += len(on_disk)
        self.counts["expected images"] += len(self.roster.enabled)
        self.counts["images lost"] += len(lost)
        self.counts["images duplicated"] += sum(n - 1 for n in per_plant.values())
        self.counts["images corrupt"] += sum("does not decode" in p for p in problems)
        self.counts["plants without an image"] += sum(p.id not in per_plant for p in self.roster.enabled)
        self.counts["reruns"] += len(outcomes) - 1
        problems += [f"lost {image}" for image in sorted(lost)]
        problems += self._unrecorded(faults, plans, journal, rows, outcomes)
        self.problems += [f"{night}: {p}" for p in problems]

    def _unrecorded(
        self, faults: NightFaults, plans: list[FaultPlan], journal: Journal, rows: list[dict], outcomes: list
    ) -> list[str]:
        """Each fault that struck must be in the record: every device error
        (each ends a try) is a retry in the journal or a failed manifest row;
        every plant a broken model was asked about shows a fallback and why;
        every early stop is in the journal with its reason."""
        problems = []
        events = journal.events()
        struck = sum(len(plan.fired) for plan in plans)
        retries = sum(e["event"] == "retry" for e in events)
        struck_rows = [r for r in rows if r["status"] == "failed" and not r["error"].startswith("not tried")]
        # a plant the stopped night never tried names the fault that stopped it, but no fault struck it
        failed = sum("injected" in r["error"] or "expected a uint8" in r["error"] for r in struck_rows)
        self.counts["device errors injected"] += struck
        self.counts["device errors recorded as retries"] += retries
        self.counts["device errors recorded as failed plants"] += failed
        self.counts["reconnects"] += sum(plan.reconnects for plan in plans)
        if struck != retries + failed:
            problems.append(f"{struck} device errors struck but {retries} retries + {failed} failed rows recorded")
        if faults.policy:
            framed = [r for r in rows if r["status"] != "failed" and r["policy"] == "faulty-model"]
            for fallback, count in Counter(r["fallback"] for r in framed).items():
                self.counts[f"fallback: {fallback or 'none'}"] += count
            unexplained = [r["plant_id"] for r in framed if not r["fallback"] or not r["error"]]
            if unexplained:
                problems.append(f"model fault {faults.policy}: no fallback recorded for {unexplained}")
        for stop in (e for e in events if e["event"] == "stopped"):
            self.counts[f"stopped: {stop['reason']}"] += 1
        filled = faults.disk_full_after is not None and faults.disk_full_after < len(self.roster.enabled)
        if filled and not any(e["event"] == "stopped" and e["reason"] == "disk" for e in events):
            problems.append("the disk filled up but no stop was recorded")
        if any(o is None for o in outcomes):
            self.counts["runs resumed after a power cut"] += sum(e["event"] == "resume" for e in events)
            self.counts["crash recoveries"] += sum(e["event"] == "recovered" for e in events)
        return problems

    def summary(self) -> dict:
        return {
            "counts": dict(self.counts),
            "faults injected": dict(sorted(self.faults.items())),
            "problems": self.problems,
        }


def soak_site(site_path: Path, width: int = 320, height: int = 180, plants: int = 3) -> tuple[Site, Roster]:
    """The example bench at a small frame size with its first few plants."""
    site = load_site(site_path)
    site = dataclasses.replace(
        site,
        camera=dataclasses.replace(site.camera, width=width, height=height),
        sim=dataclasses.replace(site.sim, focal_px=4800.0 * width / 1920),
    )
    roster = load_roster(site.roster_path, site.limits)
    return site, Roster(roster.path, roster.plants[:plants])


class EarlierCaptures(Exception):
    """The folder to image into holds captures already: the soak's nights
    would join them, and every image would count twice."""


def soak(
    nights: int = 30,
    seed: int = 1,
    out: Path | None = None,
    site_path: Path = EXAMPLE_SITE,
    plants: int = 3,
    size: tuple[int, int] = (320, 180),
) -> dict:
    if out is not None and any(Path(out).glob("*/*.png")):
        raise EarlierCaptures(f"{out} holds captures already")
    site, roster = soak_site(site_path, *size, plants=plants)
    with tempfile.TemporaryDirectory(prefix="selfcam-soak-") as scratch:
        out = Path(out or scratch)
        site = dataclasses.replace(site, site=dataclasses.replace(site.site, state=str(out / ".selfcam")))
        run = Soak(site, roster, out, random.Random(seed))
        for index in range(nights):
            run.night(index)
        return run.summary()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nights", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--plants", type=int, default=3)
    parser.add_argument("--out", type=Path, help="keep the captures here (default: a temporary folder)")
    parser.add_argument(
        "--size", type=int, nargs=2, default=(320, 180), metavar=("WIDTH", "HEIGHT"), help="frame size (320 180)"
    )
    args = parser.parse_args()
    try:
        summary = soak(args.nights, args.seed, args.out, plants=args.plants, size=tuple(args.size))
    except EarlierCaptures as error:
        parser.exit(2, f"error: {error}; remove it, or choose another --out\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
