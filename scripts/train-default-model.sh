#!/usr/bin/env bash
# Reproduces models/default.safetensors (see models/README.md): photos → synthetic dual RS data
# → stage 1 → stage 2 → float16 export → evaluation on the held-out test split.
# Each training stage resumes where it stopped (rerun the script after an interruption).
# Usage: scripts/train-default-model.sh   (about 1.5 h on 2 CPU cores)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-libtorch.sh
cargo build --release --locked
drsc=./target/release/drsc
bash scripts/fetch-photos.sh
if [ ! -f .data/synth/synth.json ]; then
  "$drsc" synth --images .data/photos --out .data/synth --sequences 300 --pairs-per-seq 4 \
    --objects 0.6 --max-motion 20 --seed 1 --no-flows
fi
for stage in 1 2; do
  out=runs/default-stage$stage
  resume=()
  [ -f "$out/state.json" ] && resume=(--resume)
  "$drsc" train --config configs/default-stage$stage.toml --out "$out" "${resume[@]}"
done
mkdir -p models
"$drsc" convert runs/default-stage2/best.safetensors models/default.safetensors --half
"$drsc" eval --data .data/synth --model models/default.safetensors \
  --compare stage1=runs/default-stage1/best.safetensors \
  --json models/eval.json --markdown models/eval.md
