"""`selfcam eval`: the thesis's Table 6.1 row of a trained model."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "eval"
HELP = """Evaluate a trained model on a labelled set (docs/training.md): model accuracy,
X and Y direction accuracy, magnitude RMSEs in bins and inference time (thesis
Table 6.1), the same split by whether a saliency map was produced (thesis 6.2),
by subset (cluttered, uncluttered, plants, objects) and by how far the subject
is off centre, and a confusion matrix per direction head. What is scored is
the policy the night runs (mirror averaging, settling, zoom range); the raw
network's row stands beside it.
Writes PREFIX.md and PREFIX.json.

examples:
  selfcam eval --checkpoint runs/shipped --labels data/synth-heldout/labels.csv
  selfcam eval --labels data/synth-v2/labels.csv --subset val --out reports/shipped-val"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", type=Path, help="trained model folder (default: the model shipped with selfcam)"
    )
    parser.add_argument("--labels", type=Path, required=True, help="labels CSV")
    parser.add_argument(
        "--subset", default="test", choices=("train", "val", "test"), help="rows of the CSV to evaluate (default: test)"
    )
    parser.add_argument("--out", type=Path, help="report prefix (default: CHECKPOINT/eval-<subset>)")
    parser.add_argument(
        "--timing-frames", type=int, default=20, help="frames timed one at a time for the inference time (default: 20)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from selfcam_jax.evaluate import evaluate_policy, markdown, write_report
    from selfcam_jax.learned import LearnedPolicy
    from selfcam_jax.policy import SHIPPED_MODEL_DIR
    from validation.problems import bad_input

    folder = args.checkpoint or SHIPPED_MODEL_DIR
    try:
        policy = LearnedPolicy.from_checkpoint(folder)
    except FileNotFoundError as error:
        raise bad_input(folder, str(error), key="--checkpoint") from None
    result = evaluate_policy(policy, args.labels, args.subset, timing_frames=args.timing_frames, quiet=args.quiet)
    prefix = args.out or folder / f"eval-{args.subset}"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    json_path, md_path = write_report(result, prefix)
    print(markdown(result))
    print(f"\nwrote {md_path} and {json_path}")
    return 0
