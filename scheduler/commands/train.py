"""`selfcam train`: train the saliency net, then the frame-to-action net."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "train"
HELP = """Train a model from a preset (configs/train/*.toml; docs/training.md): the PFA
saliency net on the data set's subject masks, then the frame-to-action net
with the saliency frozen. A checkpoint is written after every epoch; run the
same command again after an interruption and it resumes. The kept model
(best validation model accuracy) is RUN/model with RUN/model.json; load it with
`selfcam night --policy RUN` or selfcam_jax.load_policy("RUN").

examples:
  selfcam train --config configs/train/shipped.toml --labels data/synth-v2/labels.csv
  selfcam train --config configs/train/class_resnet101_sal_tl.toml --out runs/r101 --distributed"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        default=Path("configs/train/shipped.toml"),
        help="training preset (default: configs/train/shipped.toml)",
    )
    parser.add_argument("--labels", type=Path, help="labels CSV (default: the preset's [data] labels)")
    parser.add_argument("--out", type=Path, help="run folder (default: runs/<preset name>)")
    parser.add_argument("--epochs", type=int, help="override [train] epochs")
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() first (every host runs this same command)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from selfcam_jax.config import load_config
    from selfcam_jax.placement import initialize_distributed
    from selfcam_jax.train import RunOptions, train
    from validation.problems import bad_input

    config = load_config(args.config)
    if args.labels:
        config = config.with_changes(data={"labels": str(args.labels.resolve())})
    if args.epochs is not None:
        if args.epochs < 1:
            raise bad_input("command line", "must be 1 or more", key="--epochs", value=args.epochs)
        config = config.with_changes(train={"epochs": args.epochs})
    if args.distributed:
        initialize_distributed()
    run_folder = args.out or Path("runs") / config.name
    description = train(config, run_folder, RunOptions(quiet=args.quiet))
    if not description:
        return 1
    val = description["val"]
    print(
        f"kept epoch {description['best_epoch']}: validation model accuracy "
        f"{val['val_model_accuracy']:.1%}, X {val['val_x_accuracy']:.1%}, Y {val['val_y_accuracy']:.1%}; "
        f"model in {run_folder} (metrics.csv, curves.png)"
    )
    return 0
