#!/usr/bin/env bash
# Walk-through: two rolling-shutter videos (a t2b and a b2t camera) -> a global-shutter video,
# first by hand with curl, then with the Python client (clients/python/drsc_client.py).
#
#   make build && bash examples/videos-to-gs.sh [WORKDIR]      # from the repository root
#
# Needs ffmpeg, curl and python3. The Python client's packages go into WORKDIR/venv (from PyPI)
# unless PYTHON names an interpreter that has clients/python/requirements.txt installed.
# DRSC (default target/release/drsc) and PORT (default 8080) can be overridden.
set -euo pipefail
cd "$(dirname "$0")/.."
DRSC=${DRSC:-target/release/drsc}
PORT=${PORT:-8080}
work=${1:-/tmp/drsc-walkthrough}
http=http://127.0.0.1:$PORT
mkdir -p "$work"

echo "== 1. a synthetic rig recording: t2b.mkv, b2t.mkv, gt.mkv (GS at mid-readout), scene.json"
"$DRSC" synth --video-out --out "$work/clip" --size 120x160 --video-frames 48 --max-motion 8
readout_us=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["readout_us"])' \
  "$work/clip/scene.json")
echo "per-row readout: $readout_us us"

echo "== 2. the server (training-free geometric corrector)"
"$DRSC" serve --listen "127.0.0.1:$PORT" --method geometric &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
until curl -fsS "$http/v2/health/ready" >/dev/null 2>&1; do sleep 0.2; done

echo "== 3. curl: the first pair of the videos as PNGs, 9 GS frames back"
ffmpeg -v error -y -i "$work/clip/t2b.mkv" -frames:v 1 "$work/t2b_0.png"
ffmpeg -v error -y -i "$work/clip/b2t.mkv" -frames:v 1 "$work/b2t_0.png"
curl -fsS -F t2b=@"$work/t2b_0.png" -F b2t=@"$work/b2t_0.png" -F frames=9 \
  "$http/v1/correct" -o "$work/frames.zip"
python3 -m zipfile -l "$work/frames.zip"
# The same as JSON (manifest + base64 PNGs), with µs offsets inside the readout:
curl -fsS -F t2b=@"$work/t2b_0.png" -F b2t=@"$work/b2t_0.png" -F frames=3 \
  -F readout_us="$readout_us" -H 'Accept: application/json' "$http/v1/correct" |
  python3 -c 'import json, sys; m = json.load(sys.stdin); print([(f["time"], f["offset_us"]) for f in m["frames"]])'
# Errors are JSON: {"error": {"code": "bad_request", "message": "... fps needs readout_us ..."}}
curl -sS -F t2b=@"$work/t2b_0.png" -F b2t=@"$work/b2t_0.png" -F fps=120000 "$http/v1/correct"
echo

echo "== 4. the Python client"
if [[ -z "${PYTHON:-}" ]]; then
  [[ -x "$work/venv/bin/python" ]] || python3 -m venv "$work/venv"
  "$work/venv/bin/pip" install -q --disable-pip-version-check -r clients/python/requirements.txt
  PYTHON=$work/venv/bin/python
fi
client=clients/python/drsc_client.py
# REST: one pair, frame_000.png … frame_008.png + frames.json
"$PYTHON" "$client" rest --url "$http" --t2b "$work/t2b_0.png" --b2t "$work/b2t_0.png" \
  --out "$work/rest" --frames 9
# WebSocket: both videos, one GS frame per pair at mid-readout -> gs.mp4 at the cameras' 24 fps,
# paced like the live rig (one pair per frame period), plus gs.frames.json
"$PYTHON" "$client" stream --url "ws://127.0.0.1:$PORT/v1/stream" --live \
  --t2b-video "$work/clip/t2b.mkv" --b2t-video "$work/clip/b2t.mkv" --out "$work/gs.mp4"
# Every readout as 4 GS frames with absolute timestamps: a 96 fps clip
"$PYTHON" "$client" stream --url "ws://127.0.0.1:$PORT/v1/stream" --frames 4 \
  --readout-us "$readout_us" --t2b-video "$work/clip/t2b.mkv" --b2t-video "$work/clip/b2t.mkv" \
  --out "$work/gs-96fps.mp4"
# The library API, step by step: clients/python/example.py
"$PYTHON" clients/python/example.py --server "127.0.0.1:$PORT" \
  --t2b "$work/clip/t2b.mkv" --b2t "$work/clip/b2t.mkv" --out "$work/example"

echo "== 5. results"
for v in "$work/gs.mp4" "$work/gs-96fps.mp4"; do
  ffprobe -v error -count_frames -select_streams v:0 \
    -show_entries stream=width,height,r_frame_rate,nb_read_frames -of csv=p=0 "$v" |
    sed "s|^|$v: width,height,fps,frames = |"
done
echo "compare with the ground truth: ffplay $work/clip/gt.mkv; ffplay $work/gs.mp4"
