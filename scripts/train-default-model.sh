#!/usr/bin/env bash
# Reproduces models/default.safetensors (see models/README.md): photos → synthetic dual RS data
# → stage 1 → stage 2 → float16 export → evaluation on the held-out test split, recorded in the
# model file (what `--method auto` reads). Each stage resumes where it stopped: rerun the script
# after an interruption. On a CUDA machine (device = "auto") the same script runs on the GPU;
# raise STAGE1_STEPS/STAGE2_STEPS there (the configs' schedules run to 1800 and 150 steps).
# Usage: scripts/train-default-model.sh   (about 1 h on 2 CPU cores with the defaults)
set -euo pipefail
cd "$(dirname "$0")/.."
STAGE1_STEPS=${STAGE1_STEPS:-800}
STAGE2_STEPS=${STAGE2_STEPS:-150}
bash scripts/setup-libtorch.sh
cargo build --release --locked
drsc=./target/release/drsc
bash scripts/fetch-photos.sh
if [ ! -f .data/synth/synth.json ]; then
  "$drsc" synth --images .data/photos --out .data/synth --sequences 300 --pairs-per-seq 4 \
    --objects 0.6 --max-motion 20 --seed 1 --no-flows
fi
# Steps already done by a stage (0 before it starts).
done_steps() {
  python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' "$1/state.json" 2>/dev/null || echo 0
}
for stage in 1 2; do
  out=runs/default-stage$stage
  want=$([ $stage = 1 ] && echo "$STAGE1_STEPS" || echo "$STAGE2_STEPS")
  have=$(done_steps "$out")
  if [ "$have" -lt "$want" ]; then
    resume=()
    [ "$have" -gt 0 ] && resume=(--resume)
    "$drsc" train --config configs/default-stage$stage.toml --out "$out" "${resume[@]}" \
      --max-steps $((want - have))
  fi
done
mkdir -p models
"$drsc" convert runs/default-stage2/best.safetensors models/default.safetensors --half
"$drsc" eval --data .data/synth --model models/default.safetensors \
  --compare stage1=runs/default-stage1/best.safetensors \
  --json models/eval.json --markdown models/eval.md --record
