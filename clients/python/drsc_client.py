#!/usr/bin/env python3
"""A Python client for the drsc server (dual reversed rolling-shutter correction).

Two APIs (README.md, "Server"):

* REST, ``POST /v1/correct``: one pair (t2b, b2t) in, its global-shutter frames and the
  ``frames.json`` manifest out (:func:`correct_pair`).
* WebSocket, ``GET /v1/stream`` (subprotocol ``drsc.v1``, protobuf messages from
  ``proto/drsc/v1/stream.proto``): Config -> Ready{window}; pairs sent within the credits the
  server grants; per pair its Frames, then PairDone (or Error / Dropped) and a Credit; End;
  the server answers what is outstanding and closes (:func:`stream_pairs`,
  :func:`stream_folder`, :func:`stream_videos`).

Videos are decoded and encoded by ``ffmpeg``/``ffprobe`` subprocesses with raw RGB pipes (the
``DRSC_FFMPEG``/``DRSC_FFPROBE`` variables point at other binaries), PNGs are written with
zlib, so the only dependencies are ``requests``, ``websockets`` and ``protobuf``.

Command line (``python drsc_client.py --help``)::

    python drsc_client.py rest --t2b A.png --b2t B.png --out DIR --frames 9
    python drsc_client.py stream --pairs DIR --out OUT --frames 3 --readout-us 10
    python drsc_client.py stream --t2b-video t2b.mkv --b2t-video b2t.mkv --out gs.mp4 --live
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Sequence, Union

import requests
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.sync.client import connect as ws_connect

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # the generated package lives beside this file
    sys.path.insert(0, _HERE)
from drsc.v1 import stream_pb2 as pb  # noqa: E402  (generated; see check_generated.sh)

__all__ = [
    "DrscError",
    "ApiError",
    "Timing",
    "RestFrame",
    "RestResult",
    "correct_pair",
    "write_rest_result",
    "PairInput",
    "Frame",
    "PairResult",
    "StreamReport",
    "stream_pairs",
    "folder_pairs",
    "stream_folder",
    "write_stream_result",
    "VideoInfo",
    "probe_video",
    "video_frames",
    "VideoWriter",
    "stream_videos",
    "encode_png",
    "main",
]

SUBPROTOCOL = "drsc.v1"
DEFAULT_HTTP_URL = "http://127.0.0.1:8080"
DEFAULT_WS_URL = "ws://127.0.0.1:8080/v1/stream"
ImageInput = Union[str, os.PathLike, bytes]


class DrscError(Exception):
    """Client-side failures: a missing tool, unreadable input, a protocol violation."""


class ApiError(DrscError):
    """An error answered by the server: REST ``{"error": {"code", "message"}}`` (``status``
    is the HTTP status), or a WebSocket ``Error`` message (``status`` is None; ``seq`` the
    pair, None for connection-level errors such as ``bad_config``)."""

    def __init__(
        self,
        code: str,
        message: str,
        status: Optional[int] = None,
        seq: Optional[int] = None,
        context: str = "",
    ):
        self.code = code
        self.message = message  # the server's message, verbatim
        self.status = status
        self.seq = seq
        where = f"HTTP {status}, " if status is not None else ""
        super().__init__(f"{context}{message} ({where}{code})")


@dataclass
class Timing:
    """Frame times, as ``drsc correct``: N frames at k/(N-1), explicit times in [0, 1], or
    frames 1/fps apart across the readout (needs ``readout_us``). ``readout_us`` alone makes
    timestamps absolute. All None: the server's default (9 frames)."""

    frames: Optional[int] = None
    times: Optional[Sequence[float]] = None
    fps: Optional[float] = None
    readout_us: Optional[float] = None

    def form_fields(self) -> dict:
        f = {}
        if self.frames is not None:
            f["frames"] = str(int(self.frames))
        if self.times is not None:
            f["times"] = ",".join(repr(float(t)) for t in self.times)
        if self.fps is not None:
            f["fps"] = repr(float(self.fps))
        if self.readout_us is not None:
            f["readout_us"] = repr(float(self.readout_us))
        return f

    def config(self) -> "pb.Config":
        c = pb.Config()
        given = [x is not None for x in (self.frames, self.times, self.fps)]
        if sum(given) > 1:
            raise DrscError("give one of frames, times and fps")
        if self.frames is not None:
            c.frames = int(self.frames)
        elif self.times is not None:
            c.times.times.extend(float(t) for t in self.times)
        elif self.fps is not None:
            c.fps = float(self.fps)
        if self.readout_us is not None:
            c.readout_us = float(self.readout_us)
        return c


def _auth(token: Optional[str]) -> dict:
    return {"Authorization": f"Bearer {token}"} if token else {}


def _read(img: ImageInput, what: str) -> bytes:
    if isinstance(img, (bytes, bytearray, memoryview)):
        return bytes(img)
    try:
        return Path(img).read_bytes()
    except OSError as e:
        raise DrscError(f"{what}: cannot read {img}: {e}") from e


def _rig_text(rig: Optional[Union[str, os.PathLike]]) -> Optional[str]:
    """A ``rig`` option as sent: ``None`` (the server's ``--rig``), ``"none"``, the JSON text of
    a rig.json, or the path of one (read here)."""
    if rig is None:
        return None
    text = str(rig)
    if text == "none" or text.lstrip().startswith("{"):
        return text
    try:
        return Path(text).read_text()
    except OSError as e:
        raise DrscError(f"rig: cannot read {text}: {e}") from e


def _mime(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return "image/png"
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    return "application/octet-stream"


def _part(name: str, data: bytes) -> tuple:
    mime = _mime(data)
    ext = {"image/png": ".png", "image/jpeg": ".jpg"}.get(mime, "")
    return (name + ext, data, mime)


def _api_error(status: int, body: bytes) -> ApiError:
    try:
        e = json.loads(body)["error"]
        return ApiError(str(e["code"]), str(e["message"]), status)
    except (ValueError, KeyError, TypeError):
        text = body.decode("utf-8", "replace").strip()[:500]
        return ApiError("http_error", text or f"HTTP {status}", status)


# ---------------------------------------------------------------------------------------------
# REST


@dataclass
class RestFrame:
    index: int
    time: float
    file: str
    offset_us: Optional[float]
    png: bytes = field(repr=False)


@dataclass
class RestResult:
    """The frames of one pair and ``frames.json`` as the server wrote it (``manifest``:
    width, height, readout_us, model, bits, frames[{index, file, time, offset_us}])."""

    manifest: dict
    frames: list
    width: int
    height: int
    # X-Drsc-*-Ms headers: engine, queue, decode, encode (ms).
    timings_ms: dict


def correct_pair(
    t2b: ImageInput,
    b2t: ImageInput,
    timing: Optional[Timing] = None,
    *,
    url: str = DEFAULT_HTTP_URL,
    token: Optional[str] = None,
    timeout: float = 120.0,
    session: Optional[requests.Session] = None,
    method: Optional[str] = None,
    rig: Optional[Union[str, os.PathLike]] = None,
    rig_session: Optional[str] = None,
    depth: Optional[int] = None,
    sync_offset: Optional[float] = None,
) -> RestResult:
    """``POST {url}/v1/correct`` with parts ``t2b``, ``b2t`` (PNG, JPEG, TIFF, BMP or WebP paths or bytes) and
    the timing as form fields; reads the zip answer (``frame_NNN.png`` + ``frames.json``).
    ``method``: the server corrector (``geometric``, ``network``, ``guided``; default the
    server's); ``rig``: a rig.json path or text, or ``"none"`` (default the server's ``--rig``);
    ``rig_session``: an id of your choice (1-128 characters of ``A-Z a-z 0-9 - _ . :``, e.g. a
    UUID) shared by successive pairs of one rig, so that the server pools the rig's
    misalignment over them (``manifest["realigned"]["pooled"]``); ``depth``: ``16`` for 16-bit
    PNG frames (keeps what a 16-bit source resolves; ``manifest["bits"]``), default 8;
    ``sync_offset``: the cameras' trigger offset in readouts, in [-0.5, 0.5] (b2t starts
    reading this long after t2b; default the rig's, else 0; only the geometric corrector models
    it; ``manifest["sync_offset"]``).

    Raises :class:`ApiError` with the server's code and message for any error answer."""
    a, b = _read(t2b, "t2b"), _read(b2t, "b2t")
    fields = (timing or Timing()).form_fields()
    fields["format"] = "zip"
    if method:
        fields["method"] = method
    rig_text = _rig_text(rig)
    if rig_text is not None:
        fields["rig"] = rig_text
    if rig_session is not None:
        fields["session"] = rig_session
    if depth is not None:
        fields["depth"] = str(depth)
    if sync_offset == "auto":
        raise DrscError("sync_offset 'auto' needs a stream (stream_pairs): one pair cannot "
                        "tell the trigger offset; give a number of readouts")
    if sync_offset is not None:
        fields["sync_offset"] = repr(float(sync_offset))
    http = session or requests
    r = http.post(
        url.rstrip("/") + "/v1/correct",
        files={"t2b": _part("t2b", a), "b2t": _part("b2t", b)},
        data=fields,
        headers=_auth(token),
        timeout=timeout,
    )
    if r.status_code != 200:
        raise _api_error(r.status_code, r.content)
    try:
        z = zipfile.ZipFile(io.BytesIO(r.content))
        manifest = json.loads(z.read("frames.json"))
        frames = [
            RestFrame(
                index=int(f["index"]),
                time=float(f["time"]),
                file=f["file"],
                offset_us=f.get("offset_us"),
                png=z.read(f["file"]),
            )
            for f in manifest["frames"]
        ]
    except (zipfile.BadZipFile, KeyError, ValueError) as e:
        raise DrscError(f"unexpected answer from {url}: {e}") from e
    timings = {}
    for k in ("engine", "queue", "decode", "encode"):
        v = r.headers.get(f"x-drsc-{k}-ms")
        if v is not None:
            timings[k] = float(v)
    return RestResult(manifest, frames, int(manifest["width"]), int(manifest["height"]), timings)


def write_rest_result(result: RestResult, out: Union[str, os.PathLike]) -> Path:
    """Writes ``OUT/frame_NNN.png`` and ``OUT/frames.json`` (what ``drsc correct`` writes)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for f in result.frames:
        (out / Path(f.file).name).write_bytes(f.png)
    (out / "frames.json").write_text(json.dumps(result.manifest, indent=2) + "\n")
    return out


# ---------------------------------------------------------------------------------------------
# WebSocket stream


@dataclass
class PairInput:
    seq: int
    capture_ts_ns: int
    t2b: bytes = field(repr=False)
    b2t: bytes = field(repr=False)


# "png16" and "raw16": 16 bits per sample (a 16-bit PNG; raw RGB16 big-endian, 6 bytes per
# pixel), keeping what a 16-bit PNG or TIFF pair resolves.
ENCODINGS = {
    "png": pb.ENCODING_PNG,
    "jpeg": pb.ENCODING_JPEG,
    "raw": pb.ENCODING_RAW_RGB8,
    "png16": pb.ENCODING_PNG16,
    "raw16": pb.ENCODING_RAW_RGB16,
}
POLICIES = {"block": pb.DROP_POLICY_BLOCK, "drop-oldest": pb.DROP_POLICY_DROP_OLDEST}
_ENCODING_NAMES = {v: k for k, v in ENCODINGS.items()}


@dataclass
class Frame:
    """A GS frame received on the stream (``image`` per ``encoding``: PNG, JPEG, raw RGB8, a
    16-bit PNG, or raw RGB16 big-endian)."""

    seq: int
    index: int
    time: float
    timestamp_ns: int
    offset_us: float
    width: int
    height: int
    encoding: str
    image: bytes = field(repr=False)

    def png(self) -> bytes:
        """The frame as PNG bytes (raw frames are encoded here, at their depth; JPEG is
        refused)."""
        if self.encoding in ("png", "png16"):
            return self.image
        if self.encoding == "raw":
            return encode_png(self.image, self.width, self.height)
        if self.encoding == "raw16":
            return encode_png(self.image, self.width, self.height, bits=16)
        raise DrscError("a JPEG frame cannot be turned into PNG without an image library")


@dataclass
class PairResult:
    """How one pair ended: outcome ``done`` (engine_ms, and ``realigned`` when the server
    resampled the pair's b2t image onto t2b for a misaligned rig: a dict with tx_px, ty_px,
    scale, rotation_deg and pooled), ``dropped`` (reason) or ``error`` (code, message)."""

    seq: int
    outcome: str
    frames: list = field(default_factory=list)
    engine_ms: Optional[float] = None
    reason: Optional[str] = None
    code: Optional[str] = None
    message: Optional[str] = None
    latency_ms: float = 0.0
    realigned: Optional[dict] = None
    # The trigger offset the pair was corrected with (readouts).
    sync_offset: Optional[float] = None


@dataclass
class StreamReport:
    window: int
    model: str
    max_frames: int
    # The trigger offset the server corrects this stream's pairs with (readouts; 0: none).
    sync_offset: float = 0.0
    # sync_offset="auto": the server's estimate on the stream's pairs (offset, adopted, pairs,
    # spread, message), once made.
    sync_estimate: Optional[dict] = None
    # In the order the answers completed.
    pairs: list = field(default_factory=list)
    # Connection-level errors ("code: message") and pairs left unanswered.
    errors: list = field(default_factory=list)
    close_code: Optional[int] = None
    wall_s: float = 0.0

    def count(self, outcome: str) -> int:
        return sum(1 for p in self.pairs if p.outcome == outcome)

    def to_json(self) -> dict:
        d = asdict(self)
        for p in d["pairs"]:
            for f in p["frames"]:
                del f["image"]
        return d


def _ws_error_from_handshake(e: InvalidStatus) -> ApiError:
    resp = e.response
    return _api_error(resp.status_code, resp.body or b"")


def stream_pairs(
    pairs: Iterable[PairInput],
    timing: Optional[Timing] = None,
    *,
    url: str = DEFAULT_WS_URL,
    encoding: str = "png",
    policy: str = "block",
    window: int = 0,
    pace_s: Optional[float] = None,
    token: Optional[str] = None,
    on_pair: Optional[Callable[[PairResult], None]] = None,
    keep_frames: bool = True,
    open_timeout: float = 30.0,
    method: Optional[str] = None,
    rig: Optional[Union[str, os.PathLike]] = None,
    sync_offset: Union[float, str, None] = None,
) -> StreamReport:
    """Streams ``pairs`` over ``GET /v1/stream`` and collects every answer.

    Policy ``block`` sends a pair only while the client holds a credit (``Ready.window`` at
    the start, one more per ``Credit``); ``drop-oldest`` sends freely and the server drops
    stale pairs. ``pace_s`` waits that long between pairs (a live camera). ``pairs`` is read
    only when a pair may be sent, so a generator that decodes video holds one pair at a time.
    ``on_pair`` gets each answered pair as it completes; with ``keep_frames`` False the report
    keeps outcomes but not frames. ``method``, ``rig`` and ``sync_offset`` as in
    :func:`correct_pair` (``report.sync_offset``: the offset the server uses); ``sync_offset``
    ``"auto"`` asks the server to estimate it on the stream's pairs and to correct the pairs
    after a confident estimate with it (``report.sync_estimate``; each pair's
    ``sync_offset`` says which it had).

    Raises :class:`ApiError` when the server refuses the upgrade (HTTP status and JSON error)
    or the Config (``bad_config``)."""
    if encoding not in ENCODINGS:
        raise DrscError(f"encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
    if policy not in POLICIES:
        raise DrscError(f"policy must be one of {sorted(POLICIES)}, got {policy!r}")
    config = (timing or Timing()).config()
    config.encoding = ENCODINGS[encoding]
    config.drop_policy = POLICIES[policy]
    config.window = int(window)
    config.method = method or ""
    config.rig = _rig_text(rig) or ""
    if sync_offset == "auto":
        config.estimate_sync_offset = True
    elif sync_offset is not None:
        config.sync_offset = float(sync_offset)
    t0 = time.monotonic()
    try:
        with ws_connect(
            url,
            subprotocols=[SUBPROTOCOL],
            additional_headers=_auth(token),
            max_size=None,
            compression=None,
            open_timeout=open_timeout,
        ) as ws:
            report = _session(ws, url, config, pairs, policy, pace_s, on_pair, keep_frames)
    except InvalidStatus as e:  # the upgrade was refused: the server's JSON error
        raise _ws_error_from_handshake(e) from None
    report.wall_s = time.monotonic() - t0
    return report


def _session(ws, url, config, pairs, policy, pace_s, on_pair, keep_frames) -> StreamReport:
    """Config -> Ready, then pairs within the credits, answers collected, End, close."""
    ws.send(pb.ClientMessage(config=config).SerializeToString())
    report = None
    while report is None:
        try:
            data = ws.recv()
        except ConnectionClosed as e:
            raise DrscError(f"{url}: the server closed the stream before Ready ({e})") from e
        if not isinstance(data, bytes):
            continue
        m = pb.ServerMessage.FromString(data)
        kind = m.WhichOneof("msg")
        if kind == "ready":
            report = StreamReport(m.ready.window, m.ready.model, m.ready.max_frames,
                                  sync_offset=m.ready.sync_offset)
        elif kind == "error":
            raise ApiError(m.error.code, m.error.message, context="server refused the config: ")
    credits = report.window
    source = iter(pairs)
    pending = next(source, None)
    sent_at: dict = {}
    frames: dict = {}
    total = answered = 0
    ended = False
    next_send = time.monotonic()

    def finish(r: PairResult) -> None:
        r.latency_ms = (time.monotonic() - sent_at.pop(r.seq, time.monotonic())) * 1e3
        if on_pair is not None:
            on_pair(r)
        if not keep_frames:
            r.frames = []
        report.pairs.append(r)

    while True:
        try:
            if not ended and pending is None:
                ws.send(pb.ClientMessage(end=pb.End()).SerializeToString())
                ended = True
            timeout = None
            if not ended and (policy == "drop-oldest" or credits > 0):
                now = time.monotonic()
                if now >= next_send:
                    p = pending
                    msg = pb.ClientMessage(
                        pair=pb.Pair(
                            seq=p.seq, capture_ts_ns=p.capture_ts_ns, t2b=p.t2b, b2t=p.b2t
                        )
                    )
                    sent_at[p.seq] = now
                    ws.send(msg.SerializeToString())
                    total += 1
                    credits -= 1
                    next_send = now + (pace_s or 0.0)
                    pending = next(source, None)
                    continue
                timeout = next_send - now
            data = ws.recv(timeout=timeout)
        except TimeoutError:
            continue
        except ConnectionClosed as e:
            report.close_code = e.rcvd.code if e.rcvd is not None else None
            break
        if not isinstance(data, bytes):
            continue
        m = pb.ServerMessage.FromString(data)
        kind = m.WhichOneof("msg")
        if kind == "frame":
            f = m.frame
            frames.setdefault(f.seq, []).append(
                Frame(
                    f.seq,
                    f.index,
                    f.time,
                    f.timestamp_ns,
                    f.offset_us,
                    f.width,
                    f.height,
                    _ENCODING_NAMES.get(f.encoding, str(f.encoding)),
                    f.image,
                )
            )
        elif kind == "pair_done":
            answered += 1
            d = m.pair_done
            realigned = None
            if d.HasField("realigned"):
                r = d.realigned
                realigned = {
                    "tx_px": r.tx_px,
                    "ty_px": r.ty_px,
                    "scale": r.scale,
                    "rotation_deg": r.rotation_deg,
                    "pooled": r.pooled,
                }
            finish(
                PairResult(
                    d.seq,
                    "done",
                    frames.pop(d.seq, []),
                    engine_ms=d.engine_ms,
                    realigned=realigned,
                    sync_offset=d.sync_offset,
                )
            )
        elif kind == "dropped":
            answered += 1
            frames.pop(m.dropped.seq, None)
            finish(PairResult(m.dropped.seq, "dropped", reason=m.dropped.reason))
        elif kind == "error":
            e = m.error
            if e.HasField("seq"):
                answered += 1
                frames.pop(e.seq, None)
                finish(PairResult(e.seq, "error", code=e.code, message=e.message))
            else:
                report.errors.append(f"{e.code}: {e.message}")
        elif kind == "credit":
            credits += m.credit.credits
        elif kind == "sync_estimate":
            e = m.sync_estimate
            report.sync_estimate = {"offset": e.offset, "adopted": e.adopted, "pairs": e.pairs,
                                    "spread": e.spread, "message": e.message}
    if answered < total:
        report.errors.append(
            f"{total - answered} of {total} pairs got no answer before the connection closed"
        )
    return report


_PAIR_NAME = re.compile(r"^(\d+)_(t2b|b2t)\.(png|jpe?g|tiff?|bmp|webp)$", re.IGNORECASE)


def folder_pairs(folder: Union[str, os.PathLike]) -> list:
    """``(n, t2b_path, b2t_path)`` of the files ``N_t2b.png`` / ``N_b2t.png`` (or .jpg, .tif, .bmp, .webp) of a
    folder, sorted by N (``drsc stream --pairs``' layout)."""
    folder = Path(folder)
    found: dict = {"t2b": {}, "b2t": {}}
    for p in folder.iterdir():
        m = _PAIR_NAME.match(p.name)
        if m:
            found[m.group(2).lower()][int(m.group(1))] = p
    t2b, b2t = found["t2b"], found["b2t"]
    for n in sorted(set(t2b) ^ set(b2t)):
        have, miss = ("t2b", "b2t") if n in t2b else ("b2t", "t2b")
        raise DrscError(f"{folder}: {n}_{have} has no {n}_{miss}")
    if not t2b:
        raise DrscError(f"{folder}: no pairs (expected files N_t2b.png and N_b2t.png)")
    return [(n, t2b[n], b2t[n]) for n in sorted(t2b)]


def stream_folder(
    folder: Union[str, os.PathLike],
    timing: Optional[Timing] = None,
    *,
    capture_interval_us: float = 33_333.0,
    live: bool = False,
    **kwargs,
) -> StreamReport:
    """Streams a folder of pairs (:func:`folder_pairs`); pair N's capture timestamp is
    N x ``capture_interval_us``; ``live`` paces one pair per interval. Other keyword
    arguments as :func:`stream_pairs`."""
    files = folder_pairs(folder)

    def source() -> Iterator[PairInput]:
        for n, a, b in files:
            ts = round(n * capture_interval_us * 1e3)
            yield PairInput(n, ts, _read(a, "t2b"), _read(b, "b2t"))

    if live:
        kwargs.setdefault("pace_s", capture_interval_us / 1e6)
    return stream_pairs(source(), timing, **kwargs)


def write_stream_result(report: StreamReport, out: Union[str, os.PathLike]) -> int:
    """Writes ``OUT/N_frame_KKK.png`` (``.jpg`` for JPEG frames; raw frames as PNG) and
    ``OUT/stream.json``; returns the number of frames written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = 0
    for p in report.pairs:
        for f in p.frames:
            ext = "jpg" if f.encoding == "jpeg" else "png"
            data = f.image if f.encoding == "jpeg" else f.png()
            (out / f"{p.seq}_frame_{f.index:03d}.{ext}").write_bytes(data)
            written += 1
    (out / "stream.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    return written


# ---------------------------------------------------------------------------------------------
# PNG and video (ffmpeg subprocesses, raw RGB pipes)


def encode_png(rgb: bytes, width: int, height: int, level: int = 6, bits: int = 8) -> bytes:
    """RGB, rows top to bottom, as a PNG (filter 0, zlib): 8-bit, or with ``bits=16``
    16-bit big-endian samples (PNG's order)."""
    if bits not in (8, 16):
        raise DrscError(f"bits must be 8 or 16, got {bits}")
    stride = width * 3 * (bits // 8)
    if len(rgb) != stride * height:
        raise DrscError(f"{len(rgb)} bytes are not a {width}x{height} {bits}-bit RGB image")
    view = memoryview(rgb)
    raw = b"".join(b"\x00" + view[y * stride : (y + 1) * stride] for y in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, bits, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, level))
        + chunk(b"IEND", b"")
    )


def _tool(name: str) -> str:
    env = "DRSC_" + name.upper()
    path = os.environ.get(env) or shutil.which(name)
    if not path:
        raise DrscError(
            f"{name} not found on PATH: install ffmpeg (apt-get install ffmpeg) or set {env}"
        )
    return path


@dataclass
class VideoInfo:
    width: int
    height: int
    fps: Fraction
    # Bits per sample (8; 10 for yuv420p10le, 16 for gbrp16le ...).
    bits: int = 8


def _pix_fmt_bits(name: str) -> int:
    """Bits per sample an ffmpeg pixel format states (``yuv420p10le`` 10, ``gbrp16le`` and
    ``rgb48be`` 16, ``p010le`` 10), else 8 (``nv12``, ``rgb24``: layouts, not depths)."""
    n = re.sub(r"(le|be)$", "", name)
    if n.startswith(("rgb48", "bgr48", "rgba64", "bgra64")):
        return 16
    if n.startswith("nv"):
        return 10 if n == "nv20" else 8
    m = re.search(r"(\d+)$", n)
    if not m:
        return 8
    digits = m.group(1)
    if len(n) == 4 and n.startswith("p"):  # semi-planar p010 / p016 / p210 / p416
        digits = digits[1:]
    b = int(digits)
    return b if 9 <= b <= 16 else 8


def probe_video(path: Union[str, os.PathLike]) -> VideoInfo:
    """Size, frame rate and bits per sample of the first video stream (ffprobe)."""
    r = subprocess.run(
        [_tool("ffprobe"), "-v", "error", "-select_streams", "v:0", "-show_entries",
         "stream=width,height,avg_frame_rate,r_frame_rate,pix_fmt,bits_per_raw_sample",
         "-of", "json", str(path)],
        capture_output=True,
        text=True,
    )
    streams = []
    if r.returncode == 0:
        streams = json.loads(r.stdout or "{}").get("streams", [])
    if not streams:
        raise DrscError(f"{path}: not a readable video ({r.stderr.strip() or 'no video stream'})")
    s = streams[0]
    rate = s.get("avg_frame_rate", "0/0")
    if rate in ("0/0", "", None):
        rate = s.get("r_frame_rate", "0/0")
    num, _, den = rate.partition("/")
    if int(den or 1) == 0 or int(num) == 0:
        raise DrscError(f"{path}: unknown frame rate {rate!r}")
    raw_bits = str(s.get("bits_per_raw_sample", ""))
    bits = int(raw_bits) if raw_bits.isdigit() and 1 <= int(raw_bits) <= 32 else 0
    bits = bits or _pix_fmt_bits(s.get("pix_fmt", ""))
    return VideoInfo(int(s["width"]), int(s["height"]), Fraction(int(num), int(den or 1)), bits)


def video_frames(
    path: Union[str, os.PathLike], width: int, height: int, bits: int = 8
) -> Iterator[bytes]:
    """Yields the video's frames as raw RGB8 (``width`` x ``height`` x 3 bytes each), or with
    ``bits=16`` as RGB16 big-endian (6 bytes per pixel, PNG's order), one at a time, from an
    ``ffmpeg`` child."""
    if bits not in (8, 16):
        raise DrscError(f"bits must be 8 or 16, got {bits}")
    n = width * height * 3 * (bits // 8)
    with tempfile.TemporaryFile() as err:
        p = subprocess.Popen(
            [_tool("ffmpeg"), "-v", "error", "-nostdin", "-i", str(path), "-map", "0:v:0",
             "-f", "rawvideo", "-pix_fmt", "rgb24" if bits == 8 else "rgb48be", "-"],
            stdout=subprocess.PIPE,
            stderr=err,
            start_new_session=True,  # Ctrl-C reaches this process, which stops the child
        )
        complete = False
        try:
            while True:
                frame = p.stdout.read(n)
                if len(frame) < n:
                    break
                yield frame
            complete = True
        finally:
            if not complete:  # the consumer stopped early (closed the generator)
                p.kill()
            p.stdout.close()
            rc = p.wait()
        if complete and rc != 0:
            err.seek(0)
            msg = err.read().decode("utf-8", "replace").strip()
            raise DrscError(f"ffmpeg failed decoding {path} (exit {rc}): {msg}")


class VideoWriter:
    """Raw RGB8 frames into a video by an ``ffmpeg`` child: ``h264`` (libx264, yuv420p,
    ``crf``; odd sizes padded by one row/column), ``ffv1`` or ``png`` (lossless, .mkv). With
    ``bits=16`` the frames are RGB16 big-endian, stored at 16 bits (``ffv1`` gbrp16le,
    ``png`` rgb48be; not ``h264``)."""

    def __init__(self, path, width: int, height: int, fps: Fraction, codec="h264", crf=18,
                 bits: int = 8):
        if bits not in (8, 16):
            raise DrscError(f"bits must be 8 or 16, got {bits}")
        if bits == 16 and codec == "h264":
            raise DrscError("16-bit frames need codec ffv1 or png")
        self.path, self.size, self.bits = Path(path), (width, height), bits
        args = [_tool("ffmpeg"), "-y", "-v", "error", "-f", "rawvideo",
                "-pix_fmt", "rgb24" if bits == 8 else "rgb48be",
                "-s", f"{width}x{height}", "-r", f"{fps.numerator}/{fps.denominator}",
                "-i", "-"]
        if codec == "h264":
            args += ["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264",
                     "-pix_fmt", "yuv420p", "-crf", str(crf)]
        elif codec in ("ffv1", "png"):
            args += ["-c:v", codec]
            if bits == 16:
                args += ["-pix_fmt", "gbrp16le" if codec == "ffv1" else "rgb48be"]
        else:
            raise DrscError(f"codec must be h264, ffv1 or png, got {codec!r}")
        self._err = tempfile.TemporaryFile()
        # Its own session: on Ctrl-C this process closes ffmpeg's input, which then finalises
        # a playable file of the frames so far.
        self._p = subprocess.Popen(
            args + [str(path)], stdin=subprocess.PIPE, stderr=self._err, start_new_session=True
        )
        self._closed = False
        self.frames = 0

    def write(self, rgb: bytes) -> None:
        w, h = self.size
        if len(rgb) != w * h * 3 * (self.bits // 8):
            raise DrscError(f"frame of {len(rgb)} bytes for a {w}x{h} {self.bits}-bit RGB video")
        try:
            self._p.stdin.write(rgb)
        except BrokenPipeError:
            self.close()
            raise DrscError(f"ffmpeg stopped writing {self.path}") from None
        self.frames += 1

    def close(self) -> None:
        """Ends the input and waits for ffmpeg to finish the file."""
        if self._closed:
            return
        self._closed = True
        if self._p.stdin and not self._p.stdin.closed:
            try:
                self._p.stdin.close()
            except BrokenPipeError:
                pass
        rc = self._p.wait()
        self._err.seek(0)
        msg = self._err.read().decode("utf-8", "replace").strip()
        self._err.close()
        if rc != 0:
            raise DrscError(f"ffmpeg failed writing {self.path} (exit {rc}): {msg}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _rgb(frame: Frame, bits: int) -> bytes:
    want = "raw16" if bits == 16 else "raw"
    if frame.encoding != want:
        raise DrscError(f"video streaming asked the server for {want} frames, got {frame.encoding}")
    return frame.image


def stream_videos(
    t2b_video: Union[str, os.PathLike],
    b2t_video: Union[str, os.PathLike],
    out: Union[str, os.PathLike],
    timing: Optional[Timing] = None,
    *,
    url: str = DEFAULT_WS_URL,
    codec: str = "h264",
    crf: int = 18,
    live: bool = False,
    policy: str = "block",
    window: int = 0,
    token: Optional[str] = None,
    method: Optional[str] = None,
    rig: Optional[Union[str, os.PathLike]] = None,
    sync_offset: Union[float, str, None] = None,
) -> dict:
    """Streams two recorded RS videos (same size and frame rate) pair by pair and writes the
    GS video ``out`` plus ``<stem>.frames.json`` beside it (per GS frame: the pair, its scan
    time, the pair's time in the t2b video, its absolute timestamp). One frame per pair at
    scan time 0.5 unless ``timing`` says otherwise; the output plays at N x the input rate
    (N frames per pair), or at ``timing.fps``. ``live`` sends one pair per frame period.
    Returns the summary (also the manifest's ``summary``)."""
    a, b = probe_video(t2b_video), probe_video(b2t_video)
    if (a.width, a.height) != (b.width, b.height):
        raise DrscError(
            f"the videos differ in size: t2b {a.width}x{a.height}, b2t {b.width}x{b.height}"
        )
    if a.fps != b.fps:
        raise DrscError(f"the videos differ in frame rate: t2b {a.fps}, b2t {b.fps}")
    timing = timing or Timing()
    if timing.frames is None and timing.times is None and timing.fps is None:
        timing = Timing(times=[0.5], readout_us=timing.readout_us)
    if timing.fps is not None:
        out_fps = Fraction(timing.fps).limit_denominator(1_000_000)
    else:
        per_pair = timing.frames if timing.frames is not None else len(timing.times)
        out_fps = a.fps * per_pair
    w, h = a.width, a.height
    period_ns = 1e9 / float(a.fps)
    out = Path(out)
    manifest_path = out.with_name(out.stem + ".frames.json")
    entries = []
    # A deep source (10 bits or more) stays deep where the output holds it (FFV1, PNG): 16-bit
    # PNG pairs up, raw RGB16 frames back, as `drsc stream --t2b-video` does.
    bits = 16 if max(a.bits, b.bits) > 8 and codec in ("ffv1", "png") else 8

    def source() -> Iterator[PairInput]:
        # Pairs until the shorter video ends; both decoders stop with the stream.
        ga, gb = video_frames(t2b_video, w, h, bits), video_frames(b2t_video, w, h, bits)
        try:
            for seq, (fa, fb) in enumerate(zip(ga, gb)):
                yield PairInput(seq, round(seq * period_ns), encode_png(fa, w, h, 1, bits),
                                encode_png(fb, w, h, 1, bits))
        finally:
            ga.close()
            gb.close()

    with VideoWriter(out, w, h, out_fps, codec, crf, bits) as writer:

        def on_pair(p: PairResult) -> None:
            if p.outcome != "done":
                return
            for f in p.frames:
                if (f.width, f.height) != (w, h):
                    raise DrscError(
                        f"pair {p.seq}: the server sent a {f.width}x{f.height} frame "
                        f"for {w}x{h} inputs"
                    )
                writer.write(_rgb(f, bits))
                entries.append({
                    "index": len(entries), "pair": p.seq, "time": f.time,
                    "pair_time_s": p.seq / float(a.fps),
                    "timestamp_ns": f.timestamp_ns, "offset_us": f.offset_us,
                })

        report = stream_pairs(
            source(), timing, url=url, encoding="raw16" if bits == 16 else "raw",
            policy=policy, window=window,
            pace_s=(1.0 / float(a.fps)) if live else None, token=token,
            on_pair=on_pair, keep_frames=False, method=method, rig=rig,
            sync_offset=sync_offset,
        )
    summary = {
        "pairs_sent": len(report.pairs),
        "pairs_done": report.count("done"),
        "pairs_dropped": report.count("dropped"),
        "pairs_failed": report.count("error"),
        "gs_frames": len(entries),
        "output_fps": str(out_fps),
        "sync_offset": report.sync_offset,
        "sync_estimate": report.sync_estimate,
        "wall_s": report.wall_s,
        "out": str(out),
        "manifest": str(manifest_path),
        "errors": report.errors
        + [f"pair {p.seq}: {p.code}: {p.message}" for p in report.pairs if p.outcome == "error"],
    }
    manifest = {
        "t2b": str(t2b_video), "b2t": str(b2t_video), "width": w, "height": h,
        "input_fps": str(a.fps), "output_fps": str(out_fps), "readout_us": timing.readout_us,
        "bits": bits,
        "server": url, "model": report.model, "frames": entries, "summary": summary,
    }
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return summary


# ---------------------------------------------------------------------------------------------
# Command line


def _times(s: str) -> list:
    try:
        return [float(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {s!r}")


def _sync_offset(s: str) -> Union[float, str]:
    if s == "auto":
        return s
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"neither 'auto' nor a number of readouts: {s!r}")


def _timing_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--frames", type=int, help="N frames at k/(N-1)")
    g.add_argument("--times", type=_times, help="explicit scan times in [0, 1], e.g. 0,0.5,1")
    g.add_argument("--fps", type=float, help="frames 1/F s apart across the readout")
    p.add_argument("--readout-us", type=float, help="per-row readout time, microseconds")
    p.add_argument("--token", default=os.environ.get("DRSC_TOKEN"),
                   help="API token (default: $DRSC_TOKEN), sent as Authorization: Bearer")
    p.add_argument("--method", choices=["auto", "geometric", "network", "guided"],
                   default="auto", help="server corrector (default: the server's)")
    p.add_argument("--rig", help="rig.json for b2t, or 'none' (default: the server's --rig)")
    p.add_argument("--sync-offset", type=_sync_offset, default=None,
                   help="cameras' trigger offset in readouts, in [-0.5, 0.5] (b2t starts this "
                        "long after t2b; default: the rig's); stream: 'auto' has the server "
                        "estimate it on the stream's pairs")


def _method(a: argparse.Namespace) -> Optional[str]:
    return None if a.method == "auto" else a.method


def _timing(a: argparse.Namespace) -> Timing:
    return Timing(a.frames, a.times, a.fps, a.readout_us)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="drsc_client", description="Client of a drsc server (REST and WebSocket stream)."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("rest", help="correct one pair with POST /v1/correct")
    r.add_argument("--url", default=DEFAULT_HTTP_URL, help="server base URL")
    r.add_argument("--t2b", required=True, help="top-to-bottom RS image (PNG, JPEG, TIFF, BMP or WebP)")
    r.add_argument("--b2t", required=True, help="bottom-to-top RS image, same size")
    r.add_argument("--out", required=True, help="folder for frame_NNN.png and frames.json")
    r.add_argument("--depth", type=int, choices=[8, 16], default=None,
                   help="bits per sample of the frame PNGs (default 8; 16 keeps a 16-bit source's precision)")
    _timing_args(r)
    s = sub.add_parser("stream", help="stream a folder of pairs or two videos over /v1/stream")
    s.add_argument("--url", default=DEFAULT_WS_URL, help="stream URL")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--pairs", help="folder of N_t2b.png / N_b2t.png (or .jpg, .tif, .bmp, .webp)")
    src.add_argument("--t2b-video", help="recorded t2b video (needs --b2t-video)")
    s.add_argument("--b2t-video", help="recorded b2t video, same size and frame rate")
    s.add_argument("--out", required=True,
                   help="output folder (pairs) or GS video file (videos)")
    s.add_argument("--encoding", choices=sorted(ENCODINGS), default="png",
                   help="frame encoding the server sends (pairs; videos always use raw)")
    s.add_argument("--policy", choices=sorted(POLICIES), default="block")
    s.add_argument("--window", type=int, default=0, help="pairs in flight (0: server default)")
    s.add_argument("--capture-interval-us", type=float, default=33_333.0,
                   help="pairs: capture interval, pair N is captured at N x this")
    s.add_argument("--live", action="store_true",
                   help="send one pair per capture interval / video frame period")
    s.add_argument("--codec", choices=["h264", "ffv1", "png"], default="h264",
                   help="videos: output codec")
    s.add_argument("--crf", type=int, default=18, help="videos: H.264 quality")
    _timing_args(s)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """The command line; prints one JSON summary line on stdout. Exit 0 when every pair was
    corrected (or dropped by the drop-oldest policy), 1 on errors, 2 on usage errors."""
    a = _parser().parse_args(argv)
    try:
        if a.cmd == "rest":
            if a.sync_offset == "auto":
                print("drsc_client: error: --sync-offset auto needs a stream (one pair cannot "
                      "tell the offset); give a number", file=sys.stderr)
                return 2
            res = correct_pair(a.t2b, a.b2t, _timing(a), url=a.url, token=a.token,
                               method=_method(a), rig=a.rig, depth=a.depth,
                               sync_offset=a.sync_offset)
            out = write_rest_result(res, a.out)
            print(json.dumps({"frames": len(res.frames), "width": res.width,
                              "height": res.height, "out": str(out),
                              "timings_ms": res.timings_ms}))
            return 0
        if a.t2b_video:
            if not a.b2t_video:
                print("drsc_client: error: --t2b-video needs --b2t-video", file=sys.stderr)
                return 2
            summary = stream_videos(a.t2b_video, a.b2t_video, a.out, _timing(a), url=a.url,
                                    codec=a.codec, crf=a.crf, live=a.live, policy=a.policy,
                                    window=a.window, token=a.token, method=_method(a),
                                    rig=a.rig, sync_offset=a.sync_offset)
            print(json.dumps(summary))
            errors = summary["errors"]
        else:
            report = stream_folder(a.pairs, _timing(a), url=a.url, encoding=a.encoding,
                                   policy=a.policy, window=a.window, token=a.token,
                                   method=_method(a), rig=a.rig, sync_offset=a.sync_offset,
                                   capture_interval_us=a.capture_interval_us, live=a.live)
            written = write_stream_result(report, a.out)
            errors = report.errors + [f"pair {p.seq}: {p.code}: {p.message}"
                                      for p in report.pairs if p.outcome == "error"]
            print(json.dumps({"pairs": len(report.pairs), "done": report.count("done"),
                              "dropped": report.count("dropped"),
                              "failed": report.count("error"), "frames": written,
                              "window": report.window, "close_code": report.close_code,
                              "sync_offset": report.sync_offset,
                              "sync_estimate": report.sync_estimate,
                              "wall_s": report.wall_s, "out": str(a.out)}))
        for e in errors:
            print(f"drsc_client: {e}", file=sys.stderr)
        return 1 if errors else 0
    except (DrscError, OSError, requests.RequestException, WebSocketException) as e:
        print(f"drsc_client: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
