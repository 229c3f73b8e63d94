#!/usr/bin/env bash
# Reproduces models/default.safetensors (see models/README.md): photos → synthetic dual RS data
# → stage 1 → stage 2 → float16 export → evaluation on the held-out test split, recorded in the
# model file (what `--method auto` reads). Each stage resumes where it stopped: rerun the script
# after an interruption. On a CUDA machine (device = "auto") the same script runs on the GPU;
# raise STAGE1_STEPS/STAGE2_STEPS there (the configs' schedules run to 1800 and 150 steps).
# Usage: scripts/train-default-model.sh   (about 1 h on 2 CPU cores with the defaults)
set -euo pipefail
STAGE1_STEPS=${STAGE1_STEPS:-800}
STAGE2_STEPS=${STAGE2_STEPS:-150}
source "$(dirname "$0")/train-common.sh"
run_stage configs/default-stage1.toml runs/default-stage1 "$STAGE1_STEPS"
run_stage configs/default-stage2.toml runs/default-stage2 "$STAGE2_STEPS"
mkdir -p models
"$drsc" convert runs/default-stage2/best.safetensors models/default.safetensors --half
"$drsc" eval --data .data/synth --model models/default.safetensors \
  --compare stage1=runs/default-stage1/best.safetensors \
  --json models/eval.json --markdown models/eval.md --record
