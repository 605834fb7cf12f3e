"""Thesis Table 6.1 for trained run folders, beside the thesis's own rows.

    python -m bench.table61 --labels data/synth-heldout/labels.csv runs/shipped runs/cpu_class_nosal ...

Evaluates each run folder on the CSV's test rows (``selfcam eval`` does the
same for one model and writes the full report) and prints one Markdown table:
our rows first, then the thesis's eight rows (ResNet-101/50/152 and
MobileNetV2 at 224 px on a TITAN X, tested on 1065 real photographs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from selfcam_jax.evaluate import TABLE_HEADER, evaluate_policy, table_row
from selfcam_jax.learned import LearnedPolicy

THESIS_ROWS = """| thesis CLASS_RESNET_101 | yes | yes | 1065 | 87% | 80% | 67% | 5.0 | 3.0 | 2.9 | 0.27 |
| thesis REGR_RESNET_101 | yes | yes | 1065 | 82% | 73% | 67% | 5.4 | 3.5 | 2.4 | 0.20 |
| thesis CLASS_RESNET_101 | yes | no | 1065 | 84% | 73% | 67% | 5.6 | 3.7 | 3.4 | 0.27 |
| thesis CLASS_RESNET_101 | no | yes | 1065 | 83% | 72% | 69% | 6.0 | 3.7 | 2.9 | 0.06 |
| thesis CLASS_RESNET_50 | yes | yes | 1065 | 83% | 74% | 69% | 5.2 | 3.2 | 2.3 | 0.26 |
| thesis CLASS_RESNET_152 | yes | yes | 1065 | 85% | 77% | 71% | 5.3 | 3.5 | 3.1 | 0.26 |
| thesis CLASS_MOBILE_V2 | yes | yes | 1065 | 81% | 72% | 67% | 4.0 | 3.0 | 2.2 | 0.18 |
| thesis CLASS_MOBILE_V2 | no | yes | 1065 | 82% | 77% | 70% | 4.3 | 2.9 | 2.3 | 0.04 |"""


def label(policy: LearnedPolicy) -> str:
    d = policy.description
    kind = "CLASS" if d["head_kind"] == "classification" else "REGR"
    return f"{kind}_{d['arch'].upper()} ×{d['width']:g} {d['image_size']}px ({d['name']})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--labels", type=Path, required=True)
    parser.add_argument("--subset", default="test")
    args = parser.parse_args()
    rows = []
    for run in args.runs:
        policy = LearnedPolicy.from_checkpoint(run)
        result = evaluate_policy(policy, args.labels, args.subset, quiet=True)
        saliency = "yes" if policy.description.get("saliency") else "no"
        transfer = "yes" if policy.description.get("pretrained") else "no"
        rows.append(table_row(label(policy), result["all"], saliency, transfer))
        print(rows[-1], flush=True)
    print(f"\nTest rows of {args.labels}:\n")
    print("\n".join([TABLE_HEADER, *rows, THESIS_ROWS]))


if __name__ == "__main__":
    main()
