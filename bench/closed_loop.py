"""Closed-loop evaluation on the simulated rig: run whole nights and compare
where each policy left the camera with the world's truth (README results;
`python bench/closed_loop.py`)."""

from __future__ import annotations

import dataclasses
import datetime as dt
import statistics
import tempfile
from dataclasses import dataclass

from scheduler.captures import CaptureStore
from scheduler.night import LoopSettings, NightContext, PlantResult, image_plant
from scheduler.rigs import build_rig, sim_start_time
from scheduler.roster import Roster
from scheduler.site import Site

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
        return (f"| {label} | {self.plants} | {self.converged:.0%} | {self.success:.0%} | {self.success_within_4:.0%} | "
                f"{self.median_steps:g} | {self.median_abs_dx:.4f} | {self.median_abs_dy:.4f} | {self.median_zoom_error:g} |")


HEADER = ("| policy / world | plants | converged | centred+framed | within 4 moves | median moves | "
          "median abs dx | median abs dy | median zoom error |\n|---|---|---|---|---|---|---|---|---|")


def with_seed(site: Site, seed: int) -> Site:
    sections = {**site.sections, "sim": {**site["sim"], "seed": seed}}
    return dataclasses.replace(site, sections=sections)


def run_nights(site: Site, roster: Roster, policy, days: list[int], max_steps: int) -> list[PlantResult]:
    results = []
    with tempfile.TemporaryDirectory() as folder:
        store = CaptureStore(folder)
        for day in days:
            built = build_rig(site, roster, day)
            night = dt.date.fromisoformat(site["sim"]["planted"]) + dt.timedelta(days=day)
            start, zero = sim_start_time(site, night), built.rig.clock.now()
            ctx = NightContext(built.rig, built.calibration, policy, store, night,
                               clock_to_time=lambda t: start + dt.timedelta(seconds=t - zero),
                               settings=LoopSettings(max_steps=max_steps, conversion=site["policy"]["conversion"]))
            camera = built.rig.camera
            for plant in roster.enabled:
                def truth(plant_id: str) -> dict:
                    t = camera.truth(plant_id)
                    return {"dx": t.dx, "dy": t.dy, "optimal_zoom": t.optimal_zoom, "zoom": camera.zoom.level}
                results.append(image_plant(ctx, plant, truth))
    return results


def score(results: list[PlantResult]) -> LoopScore:
    def good(r: PlantResult) -> bool:
        t = r.truth
        return bool(t) and abs(t["dx"]) < CENTRED_WITHIN and abs(t["dy"]) < CENTRED_WITHIN and \
            abs(t["optimal_zoom"] - t["zoom"]) <= FRAMED_WITHIN
    truths = [r.truth for r in results if r.truth]
    n = len(results)
    return LoopScore(
        plants=n, converged=sum(r.converged for r in results) / n, success=sum(map(good, results)) / n,
        success_within_4=sum(good(r) and r.steps <= 4 for r in results) / n,
        median_steps=statistics.median(r.steps for r in results),
        median_abs_dx=statistics.median(abs(t["dx"]) for t in truths),
        median_abs_dy=statistics.median(abs(t["dy"]) for t in truths),
        median_zoom_error=statistics.median(abs(t["optimal_zoom"] - t["zoom"]) for t in truths))
