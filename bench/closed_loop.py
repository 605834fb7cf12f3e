"""Closed-loop success of the policies on the simulated rig: whole nights are
run and where each policy left the camera is compared with the world's truth
(the README's closed-loop tables).

    python -m bench.closed_loop [--policies classical learned] [--days 0 7 14] [--seeds 7 1234]

For each policy and world seed (7 = the demo bench, others = held-out benches
with the same roster), runs the nights of the given days and prints a Markdown
table: share converged, share truly centred and framed (|dx|, |dy| < 0.05 and
zoom within 2 levels of the framing rule, against the simulator's truth), the
share that did so within 4 moves, median moves and final errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import statistics
import tempfile
import time
from dataclasses import dataclass

from scheduler.captures import CaptureStore
from scheduler.night import LoopSettings, NightContext, PlantResult, image_plant
from scheduler.rigs import build_rig, sim_start_time
from scheduler.roster import Roster, load_roster
from scheduler.site import Site, load_site
from selfcam_jax.policy import Policy, load_policy

CENTRED_WITHIN = 0.05  # |dx| and |dy| below this (normalised) count as centred on the right plant
FRAMED_WITHIN = 2  # zoom within this many levels of the framing rule


@dataclass(frozen=True)
class LoopScore:
    plants: int
    converged: float  # share the policy declared converged
    success: float  # share truly centred and framed (against the truth)
    success_within_4: float  # ... and in at most 4 moves
    median_steps: float
    median_abs_dx: float
    median_abs_dy: float
    median_zoom_error: float

    def row(self, label: str) -> str:
        return (
            f"| {label} | {self.plants} | {self.converged:.0%} | {self.success:.0%} | "
            f"{self.success_within_4:.0%} | {self.median_steps:g} | {self.median_abs_dx:.4f} | "
            f"{self.median_abs_dy:.4f} | {self.median_zoom_error:g} |"
        )


HEADER = (
    "| policy / world | plants | converged | centred+framed | within 4 moves | median moves | "
    "median abs dx | median abs dy | median zoom error |\n|---|---|---|---|---|---|---|---|---|"
)


def with_seed(site: Site, seed: int) -> Site:
    return dataclasses.replace(site, sim=dataclasses.replace(site.sim, seed=seed))


def run_nights(site: Site, roster: Roster, policy: Policy, days: list[int], max_steps: int) -> list[PlantResult]:
    results: list[PlantResult] = []
    with tempfile.TemporaryDirectory() as folder:
        store = CaptureStore(folder)
        for day in days:
            results += run_day(site, roster, policy, store, day, max_steps)
    return results


def run_day(
    site: Site, roster: Roster, policy: Policy, store: CaptureStore, day: int, max_steps: int
) -> list[PlantResult]:
    """One simulated night; each plant's result carries the world's truth."""
    built = build_rig(site, roster, day)
    night = dt.date.fromisoformat(site.sim.planted) + dt.timedelta(days=day)
    start, zero = sim_start_time(site, night), built.rig.clock.now()
    ctx = NightContext(
        built.rig,
        built.calibration,
        policy,
        store,
        night,
        clock_to_time=lambda t: start + dt.timedelta(seconds=t - zero),
        settings=LoopSettings(max_steps=max_steps, conversion=site.policy.conversion),
    )
    camera = built.rig.camera

    def truth(plant_id: str) -> dict:
        t = camera.truth(plant_id)
        return {"dx": t.dx, "dy": t.dy, "optimal_zoom": t.optimal_zoom, "zoom": camera.zoom.level}

    return [image_plant(ctx, plant, truth) for plant in roster.enabled]


def score(results: list[PlantResult]) -> LoopScore:
    def good(r: PlantResult) -> bool:
        t = r.truth
        return (
            bool(t)
            and abs(t["dx"]) < CENTRED_WITHIN
            and abs(t["dy"]) < CENTRED_WITHIN
            and abs(t["optimal_zoom"] - t["zoom"]) <= FRAMED_WITHIN
        )

    truths = [r.truth for r in results if r.truth]
    n = len(results)
    return LoopScore(
        plants=n,
        converged=sum(r.converged for r in results) / n,
        success=sum(map(good, results)) / n,
        success_within_4=sum(good(r) and r.steps <= 4 for r in results) / n,
        median_steps=statistics.median(r.steps for r in results),
        median_abs_dx=statistics.median(abs(t["dx"]) for t in truths),
        median_abs_dy=statistics.median(abs(t["dy"]) for t in truths),
        median_zoom_error=statistics.median(abs(t["optimal_zoom"] - t["zoom"]) for t in truths),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["classical"],
        help='"classical", "classical-pixels" (the same, finding plant pixels with the fitted classifier), '
        '"learned" or a checkpoint folder',
    )
    parser.add_argument("--days", nargs="+", type=int, default=[0, 7, 14])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7, 1234])
    parser.add_argument("--max-steps", type=int, default=8)
    args = parser.parse_args()
    site = load_site(args.site)
    roster = load_roster(site.roster_path, site.limits)
    print(HEADER)
    for name in args.policies:
        policy = load_policy(None if name == "learned" else name)
        for seed in args.seeds:
            started = time.perf_counter()
            results = run_nights(with_seed(site, seed), roster, policy, args.days, args.max_steps)
            label = f"{name} / seed {seed}{' (demo)' if seed == site.sim.seed else ''}"
            print(score(results).row(label), f"<!-- {time.perf_counter() - started:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
