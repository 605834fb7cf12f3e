"""Closed-loop success of the policies on the simulated rig.

    python bench/closed_loop.py [--policies classical learned] [--days 0 7 14] [--seeds 7 1234]

For each policy and world seed (7 = the demo bench, others = held-out benches
with the same roster), runs the nights of the given days and prints a Markdown
table: share converged, share truly centred and framed (|dx|, |dy| < 0.05 and
zoom within 2 levels of the framing rule, against the simulator's truth), the
share that did so within 4 moves, median moves and final errors.
"""

from __future__ import annotations

import argparse
import time

from scheduler.closed_loop import HEADER, run_nights, score, with_seed
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_jax.policy import load_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default="configs/site.example.toml")
    parser.add_argument("--policies", nargs="+", default=["classical"])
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
            label = f"{name} / seed {seed}{' (demo)' if seed == site['sim']['seed'] else ''}"
            print(score(results).row(label), f"<!-- {time.perf_counter() - started:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
