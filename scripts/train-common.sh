# Shared set-up of the model training scripts (sourced, not run): libtorch, the release build,
# the photos, the standard synthetic split, and resumable stages.
# After sourcing: $drsc is the binary; the working directory is the repository root.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup-libtorch.sh
cargo build --release --locked
drsc=./target/release/drsc
bash scripts/fetch-photos.sh
if [ ! -f .data/synth/synth.json ]; then
  "$drsc" synth --images .data/photos --out .data/synth --sequences 300 --pairs-per-seq 4 \
    --objects 0.6 --max-motion 20 --seed 1 --no-flows
fi

# Steps already done by a run folder (0 before it starts).
done_steps() {
  python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' "$1/state.json" 2>/dev/null || echo 0
}

# run_stage CONFIG OUT STEPS: trains OUT up to STEPS steps, resuming what is there.
run_stage() {
  local have
  have=$(done_steps "$2")
  if [ "$have" -lt "$3" ]; then
    local resume=()
    [ "$have" -gt 0 ] && resume=(--resume)
    "$drsc" train --config "$1" --out "$2" "${resume[@]}" --max-steps $(($3 - have))
  fi
}
