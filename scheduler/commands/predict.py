"""`selfcam predict`: what the policy would do with one image."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

NAME = "predict"
HELP = """Run the policy on one image: print the action (pan/tilt offsets, zoom step,
directions, converged) and write the image with the saliency map and the move
drawn on it (an arrow from the centre to where the subject is).

examples:
  selfcam predict photo.jpg
  selfcam predict photo.jpg --policy classical --out photo-move.png --json"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image", type=Path, help="an image file (any size)")
    parser.add_argument(
        "--policy",
        default="learned",
        help="learned (the shipped model), classical, or a checkpoint folder (default: learned)",
    )
    parser.add_argument("--out", type=Path, help="annotated image (default: IMAGE-predict.png beside it)")
    parser.add_argument("--zoom-level", type=int, default=0, help="the rig's zoom level when taken (default: 0)")
    parser.add_argument("--json", action="store_true", help="print the action as JSON")


def run(args: argparse.Namespace) -> int:
    from rig.files import atomic_write_image
    from selfcam_jax.data import read_image
    from selfcam_jax.learned import LearnedPolicy
    from selfcam_jax.overlay import draw_prediction
    from selfcam_jax.policy import load_policy
    from validation.problems import bad_input

    if not args.image.is_file():
        raise bad_input(args.image, "image not found")
    frame = read_image(args.image)
    try:
        policy = load_policy(None if args.policy == "learned" else args.policy)
    except FileNotFoundError as error:
        raise bad_input("command line", f"cannot load {args.policy!r}: {error}", key="--policy") from None
    saliency = None
    if isinstance(policy, LearnedPolicy):
        analysis = policy.analyse(frame)
        action, saliency = analysis.action, analysis.saliency
    else:
        action = policy(frame, zoom_level=args.zoom_level)
    out = args.out or args.image.with_name(f"{args.image.stem}-predict.png")
    atomic_write_image(out, draw_prediction(frame, action, saliency))
    if args.json:
        print(
            json.dumps(
                {"image": str(args.image), "policy": policy.name, "model_id": policy.model_id, **action.as_dict()}
            )
        )
    else:
        print(
            f"{args.image}: {policy.name} ({policy.model_id}): pan {action.dx:+.3f}, tilt {action.dy:+.3f} "
            f"(normalised offsets), zoom {action.dz:+d} steps; directions pan {action.pan_dir:+d} "
            f"tilt {action.tilt_dir:+d} zoom {action.zoom_dir:+d}; "
            f"{'converged' if action.converged else 'move'}"
            f"{'' if action.saliency_found else '; no saliency map'}"
        )
        print(f"wrote {out}")
    return 0
