#!/usr/bin/env bash
# Thesis Table 6.1, CPU-sized: train every preset of configs/train/ablation/
# (the saliency row first: the others reuse its saliency net) and print the
# table of their test-split rows beside the thesis's eight rows.
#
#   selfcam synth --out data/synth-v2 --images 12000 --width 320 --height 180 --seed 2
#   bash bench/ablation.sh            # about an hour on 2 cores; resumable
#
# A run folder that already holds a model is not retrained, so after a kill
# the same command goes on where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
SELFCAM=${SELFCAM:-selfcam}
PYTHON=${PYTHON:-python}
LABELS=${LABELS:-data/synth-v2/labels.csv}
OUT=runs/ablation  # the saliency rows' [saliency] from_run points here
FIRST=class_resnet18_sal
presets=("$FIRST")
for preset in configs/train/ablation/*.toml; do
  name=$(basename "$preset" .toml)
  [[ $name == "$FIRST" ]] || presets+=("$name")
done
runs=()
for name in "${presets[@]}"; do
  run="$OUT/$name"
  runs+=("$run")
  if [[ -f $run/model.json ]]; then
    echo "== $name: trained already ($run)"
    continue
  fi
  echo "== $name"
  "$SELFCAM" train --config "configs/train/ablation/$name.toml" --labels "$LABELS" --out "$run" --quiet
done
"$PYTHON" -m bench.table61 --labels "$LABELS" "${runs[@]}" | tee "$OUT/table61.md"
