"""Make a trained run the model shipped with selfcam (``selfcam_jax/shipped/``,
what ``selfcam_jax.load_policy()`` loads with no arguments).

    python scripts/ship_model.py runs/shipped --data data/synth-v2 [--preset configs/train/shipped.toml] \
        --eval data/synth-v2/labels.csv:test --eval data/synth-heldout/labels.csv:test

Copies the run's model, config, metrics and curves, the data set's
``recipe.json`` (the recipe that rebuilds the training data, with the
commands), and writes one evaluation report per ``--eval CSV:SUBSET``
(``eval-<data set>.md/json``: the policy the night runs, scored through the
same decode as ``selfcam eval``, with the raw network's row beside it). The new folder is assembled beside the old one
and swapped in with a rename, so a failure leaves the shipped model as it was.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from selfcam_data.synth_recipe import SynthRecipe
from selfcam_jax.evaluate import evaluate_policy, write_report
from selfcam_jax.learned import LearnedPolicy
from selfcam_jax.policy import SHIPPED_MODEL_DIR

RUN_FILES = ("model.json", "config.toml", "metrics.csv", "metrics.json", "curves.png")


def recipe(data: Path, run: Path, preset: Path) -> dict:
    """The data set's own recipe.json plus the two commands that rebuild the
    model: every recipe setting that is not the default is on the synth line."""
    made = json.loads((data / "recipe.json").read_text())
    defaults = SynthRecipe().to_json()
    flags = " ".join(
        f"--{key.replace('_', '-')} {value}"
        for key, value in made.items()
        if key != "generator" and value != defaults.get(key)
    )
    return {
        **made,
        "commands": [
            f"selfcam synth --out {data} {flags}",
            f"selfcam train --config {preset} --labels {data / 'labels.csv'} --out {run}",
        ],
    }


def assemble(run: Path, data: Path, preset: Path, evals: list[str], folder: Path) -> None:
    folder.mkdir(parents=True)
    shutil.copytree(run / "model", folder / "model")
    for name in RUN_FILES:
        shutil.copy2(run / name, folder / name)
    (folder / "recipe.json").write_text(json.dumps(recipe(data, run, preset), indent=1) + "\n")
    policy = LearnedPolicy.from_checkpoint(folder)
    for spec in evals:
        labels, _, subset = spec.partition(":")
        result = evaluate_policy(policy, labels, subset or "test")
        write_report(result, folder / f"eval-{Path(labels).parent.name}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a finished `selfcam train` run folder")
    parser.add_argument("--data", type=Path, required=True, help="the data set it was trained on")
    parser.add_argument(
        "--preset",
        type=Path,
        default=Path("configs/train/shipped.toml"),
        help="the training preset the run was made with (recorded in recipe.json)",
    )
    parser.add_argument(
        "--eval",
        action="append",
        default=[],
        metavar="CSV:SUBSET",
        help="evaluate on this labels CSV's subset (repeatable)",
    )
    parser.add_argument(
        "--into", type=Path, default=SHIPPED_MODEL_DIR, help="the folder to replace (default: selfcam_jax/shipped)"
    )
    args = parser.parse_args(argv)
    if not (args.run / "model.json").is_file():
        parser.error(f"{args.run}: no model.json; is the training finished?")
    target = args.into
    staging = target.with_name(target.name + ".new")
    shutil.rmtree(staging, ignore_errors=True)
    assemble(args.run, args.data, args.preset, args.eval, staging)
    retired = target.with_name(target.name + ".old")
    shutil.rmtree(retired, ignore_errors=True)
    if target.exists():
        target.rename(retired)
    staging.rename(target)
    shutil.rmtree(retired, ignore_errors=True)
    print(f"shipped {args.run} -> {target}")


if __name__ == "__main__":
    main()
