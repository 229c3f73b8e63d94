#!/usr/bin/env python3
"""drsc_client as a library: two RS videos -> one pair over REST -> a few pairs over the
WebSocket with a callback -> the whole recording into a GS video.

    drsc synth --video-out --out clip --size 120x160 --video-frames 48 --max-motion 8
    drsc serve --method geometric &
    python clients/python/example.py --t2b clip/t2b.mkv --b2t clip/b2t.mkv --out out
"""

import argparse
import itertools
import json
from pathlib import Path

import drsc_client as drsc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:8080", help="host:port of drsc serve")
    ap.add_argument("--t2b", required=True, help="t2b video")
    ap.add_argument("--b2t", required=True, help="b2t video")
    ap.add_argument("--out", default="out", help="output folder")
    a = ap.parse_args()
    http, ws = f"http://{a.server}", f"ws://{a.server}/v1/stream"
    out = Path(a.out)

    # 1. REST: the first frame of each video as a PNG pair, three GS frames back.
    info = drsc.probe_video(a.t2b)
    w, h = info.width, info.height
    t2b = next(drsc.video_frames(a.t2b, w, h))
    b2t = next(drsc.video_frames(a.b2t, w, h))
    res = drsc.correct_pair(
        drsc.encode_png(t2b, w, h), drsc.encode_png(b2t, w, h),
        drsc.Timing(times=[0.0, 0.5, 1.0]), url=http,
    )
    drsc.write_rest_result(res, out / "rest")
    print(f"REST: {len(res.frames)} frames {res.width}x{res.height}, "
          f"engine {res.timings_ms.get('engine', 0):.1f} ms -> {out / 'rest'}")

    # Errors are the server's JSON error as an exception.
    try:
        drsc.correct_pair(drsc.encode_png(t2b, w, h), drsc.encode_png(b2t, w, h),
                          drsc.Timing(fps=120_000), url=http)
    except drsc.ApiError as e:
        print(f"REST error as expected: HTTP {e.status} {e.code}: {e.message}")

    # 2. WebSocket, low level: the first 8 pairs, 5 frames each, one callback per pair.
    def pairs():
        frames = zip(drsc.video_frames(a.t2b, w, h), drsc.video_frames(a.b2t, w, h))
        for seq, (fa, fb) in enumerate(itertools.islice(frames, 8)):
            ts = round(seq * 1e9 / float(info.fps))
            yield drsc.PairInput(seq, ts, drsc.encode_png(fa, w, h), drsc.encode_png(fb, w, h))

    def on_pair(p: drsc.PairResult) -> None:
        print(f"  pair {p.seq}: {p.outcome}, {len(p.frames)} frames, {p.latency_ms:.0f} ms")

    report = drsc.stream_pairs(pairs(), drsc.Timing(frames=5), url=ws, on_pair=on_pair)
    n = drsc.write_stream_result(report, out / "stream")
    print(f"stream: window {report.window}, {report.count('done')} pairs, {n} frames "
          f"-> {out / 'stream'}")

    # 3. The whole recording into a GS video (one frame per pair at scan time 0.5).
    summary = drsc.stream_videos(a.t2b, a.b2t, out / "gs.mp4", url=ws)
    print("video:", json.dumps(summary))


if __name__ == "__main__":
    main()
