#!/usr/bin/env bash
# Reproduces models/guided.safetensors, the guided corrector (see models/guided.md): photos →
# synthetic dual RS data (the standard distribution and the --hard one, split by photo with the
# same seed so that both test splits hold the same held-out photos) → supervised training on
# both training splits → evaluation on both test splits. Training resumes where it stopped:
# rerun the script after an interruption. Usage: scripts/train-guided-model.sh (about 40 min on
# 2 CPU cores; `make guided-model`).
set -euo pipefail
STEPS=${STEPS:-1500}
source "$(dirname "$0")/train-common.sh"
if [ ! -f .data/synth-hard/synth.json ]; then
  "$drsc" synth --images .data/photos --out .data/synth-hard --sequences 150 --pairs-per-seq 4 \
    --objects 0.7 --max-motion 20 --hard --seed 1 --no-flows
fi
# Both training (and validation) splits in one folder, by symbolic links.
for split in train valid; do
  mkdir -p .data/mix/$split
  for src in synth synth-hard; do
    tag=$([ $src = synth ] && echo std || echo hard)
    for d in .data/$src/$split/seq_*; do
      ln -sfn "$(realpath "$d")" ".data/mix/$split/${tag}_$(basename "$d")"
    done
  done
done
out=runs/guided
run_stage configs/guided-supervised.toml "$out" "$STEPS"
mkdir -p models
# The last step (validation on 16 mixed pairs is too noisy to pick a checkpoint).
cp "$out/last.safetensors" models/guided.safetensors
"$drsc" eval --data .data/synth --model models/guided.safetensors \
  --json models/guided-eval.json --markdown models/guided-eval.md
"$drsc" eval --data .data/synth-hard --model models/guided.safetensors \
  --json models/guided-eval-hard.json --markdown models/guided-eval-hard.md
