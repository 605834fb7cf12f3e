"""The flywheel measured on the simulator: does a rig's model improve on its own plants?

    python -m bench.flywheel [--nights 14] [--size 640x360] [--budget-minutes 2] [--views 4] [--out DIR]

The rig starts from the shipped model, which was trained on drawn plants only
and has never seen a photographed one. Its roster is the example bench's
plants, drawn from the photo world's training sources (real plant
photographs among real clutter). Every night it images them with the
learned policy (the classical policy as its fallback), keeps the frames of
its moves, labels them against the converged frame by SIFT, and runs the
flywheel: a fine-tune on its own pairs plus simulated replay, promoted only
when it is better on the plants and the night it held out.

Per night it prints: the SIFT labels' error against the simulator's truth (in
pixels of the kept frames), the pairs kept, the fine-tune's time and whether
it was promoted, and for the model in use after the night the single-frame
direction accuracy and the closed-loop success (centred and framed within 4
moves, bench.photo_loop's rules) on **held-out plants**: the photo world's
test-only sources, which no model and no rule of the project is fitted on.
The model's loop success on the rig's own plants (their next visit, the
learned policy alone, no fallback) stands beside them. A plot of the
curves is written to ``<out>/flywheel.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import time
from pathlib import Path

import numpy as np

from bench.photo_loop import bench_site, closed_loop, share, single_frame
from rig.files import atomic_write_text
from scheduler.flywheel import run_flywheel
from scheduler.pairs import read_summary
from scheduler.roster import Roster, load_roster
from scheduler.runner import NightRequest, make_policy, run_night, sim_day
from scheduler.site import Site, load_site

MIN_PAIRS = 20  # a lab's default is 50; a small bench reaches 20 by its second or third night
HEADER = (
    "| night | pairs kept | SIFT error median / p90 (px) | fine-tune (s) | promoted | "
    "held-out single-frame model / X / Y | held-out loop success | own plants' loop success |\n"
    "|---|---|---|---|---|---|---|---|"
)


def rig_site(site: Site, size: tuple[int, int], seed: int, out: Path, budget_minutes: float) -> Site:
    """The rig under test: the photo world's training plants, the learned
    policy, pairs kept, captures and state under ``out``."""
    site = bench_site(site, "photo", "train", size, seed)
    return dataclasses.replace(
        site,
        site=dataclasses.replace(site.site, output=str(out / "captures"), state=str(out / "state")),
        policy=dataclasses.replace(site.policy, name="learned"),
        flywheel=dataclasses.replace(
            site.flywheel, keep_pairs=True, budget_minutes=budget_minutes, min_pairs=MIN_PAIRS
        ),
    )


def held_out_site(site: Site, size: tuple[int, int], seed: int) -> Site:
    """The same bench with the test-only plants: never trained or tuned on."""
    return bench_site(site, "photo", "test", size, seed)


def measure_night(rig: Site, held_out: Site, roster: Roster, night: dt.date, views: int, max_steps: int) -> dict:
    """One night of the rig, its flywheel, and the model in use measured after it."""
    day = sim_day(rig, night)
    outcome = run_night(NightRequest(rig, roster, night, day))
    summary = read_summary(rig.output, night)
    started = time.perf_counter()
    flywheel = run_flywheel(rig, progress=False)
    flywheel_s = time.perf_counter() - started
    policy = make_policy(rig)
    right = single_frame(held_out, roster, policy, day, views, seed=held_out.sim.seed + day)
    loop = closed_loop(held_out, roster, policy, [day], max_steps)
    own = closed_loop(rig, roster, policy, [day], max_steps)
    return {
        "night": night.isoformat(),
        "converged": sum(r.converged for r in outcome.results),
        "pairs": summary,
        "fine_tune_s": flywheel.seconds,
        "flywheel_s": flywheel_s,
        "flywheel": flywheel.describe(),
        "promoted": flywheel.promoted,
        "heldout": flywheel.heldout,
        "model_id": policy.model_id,
        "single_frame": {
            "model": float(np.mean(right[0] | right[1])),
            "x": float(np.mean(right[0])),
            "y": float(np.mean(right[1])),
        },
        "loop_success": share(loop, lambda o: o.success and o.moves <= 4),
        "own_loop_success": share(own, lambda o: o.success and o.moves <= 4),
    }


def table_row(record: dict) -> str:
    pairs, frame = record["pairs"], record["single_frame"]
    error = pairs.get("label_error_px") or {}
    sift = f"{error['median']:.2f} / {error['p90']:.2f}" if error else "-"
    return (
        f"| {record['night']} | {pairs.get('pairs', 0)} | {sift} | {record['fine_tune_s']:.0f} | "
        f"{'yes' if record['promoted'] else 'no'} | {frame['model']:.0%} / {frame['x']:.0%} / {frame['y']:.0%} | "
        f"{record['loop_success']:.0%} | {record['own_loop_success']:.0%} |"
    )


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nights = np.arange(1, len(records) + 1)
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    left.plot(nights, [r["loop_success"] for r in records], "o-", label="held-out plants, loop")
    left.plot(nights, [r["own_loop_success"] for r in records], "s--", label="the rig's own plants, loop")
    left.plot(nights, [r["single_frame"]["model"] for r in records], "^:", label="held-out, single-frame model")
    left.set(xlabel="night", ylabel="share", ylim=(0, 1), title="the model in use after each night")
    left.legend(fontsize=8)
    right.bar(nights, [r["pairs"].get("pairs", 0) for r in records], color="tab:green")
    right.set(xlabel="night", ylabel="pairs kept", title="labelled pairs per night")
    for axes in (left, right):
        axes.set_xticks(nights)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument("--nights", type=int, default=14)
    parser.add_argument("--size", default="640x360", help="camera width x height")
    parser.add_argument("--budget-minutes", type=float, default=2.0, help="each night's fine-tune budget")
    parser.add_argument("--views", type=int, default=4, help="single-frame views per held-out plant and night")
    parser.add_argument("--seed", type=int, default=7, help="the rig's bench; the held-out bench uses seed + 1000")
    parser.add_argument("--max-steps", type=int, default=8)
    parser.add_argument("--out", type=Path, default=Path("runs/flywheel-bench"))
    args = parser.parse_args()
    base = load_site(args.site)
    roster = load_roster(base.roster_path, base.limits)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    rig = rig_site(base, size, args.seed, args.out.resolve(), args.budget_minutes)
    held_out = held_out_site(base, size, args.seed + 1000)
    first = dt.date.fromisoformat(rig.sim.planted)
    print(HEADER, flush=True)
    records = []
    for index in range(args.nights):
        night = first + dt.timedelta(days=index)
        records.append(measure_night(rig, held_out, roster, night, args.views, args.max_steps))
        print(table_row(records[-1]), flush=True)
        atomic_write_text(args.out / "flywheel.json", json.dumps(records, indent=1) + "\n")
        plot(records, args.out / "flywheel.png")
    print(f"\nper-night records: {args.out / 'flywheel.json'}; curves: {args.out / 'flywheel.png'}")


if __name__ == "__main__":
    main()
