#!/usr/bin/env bash
# Reproduces models/selfdrsc-lite.safetensors (see models/selfdrsc-lite.md), the lite SelfDRSC
# network: photos → synthetic dual RS data → supervised warm-up (GT frames, geometric flow
# targets) → stage 1 (self-supervised BDWarping, as published) → stage 2 (self-distillation) →
# float16 export → evaluation on the held-out test split, recorded in the model file (what
# `--method auto` reads). Each stage resumes where it stopped: rerun the script after an
# interruption. On a CUDA machine (device = "auto") the same script runs on the GPU.
# Usage: scripts/train-selfdrsc-lite.sh   (about 55 min on 2 CPU cores; `make selfdrsc-lite`)
set -euo pipefail
WARMUP_STEPS=${WARMUP_STEPS:-600}
STAGE1_STEPS=${STAGE1_STEPS:-150}
STAGE2_STEPS=${STAGE2_STEPS:-60}
source "$(dirname "$0")/train-common.sh"
run_stage configs/lite-warmup.toml runs/lite-warmup "$WARMUP_STEPS"
run_stage configs/lite-stage1-warm.toml runs/lite-stage1-warm "$STAGE1_STEPS"
run_stage configs/lite-stage2-warm.toml runs/lite-stage2-warm "$STAGE2_STEPS"
mkdir -p models
"$drsc" convert runs/lite-stage2-warm/last.safetensors models/selfdrsc-lite.safetensors --half
"$drsc" eval --data .data/synth --model models/selfdrsc-lite.safetensors \
  --compare warmup=runs/lite-warmup/last.safetensors --compare stage1=runs/lite-stage1-warm/last.safetensors \
  --json models/selfdrsc-lite-eval.json --markdown models/selfdrsc-lite-eval.md --record
