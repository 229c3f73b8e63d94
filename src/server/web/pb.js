// drsc web page: the few protobuf messages of proto/drsc/v1/stream.proto the live mode needs,
// encoded and decoded by hand (no dependencies). Wire format: varint keys (field << 3 | type),
// types 0 varint, 1 fixed64, 2 length-delimited, 5 fixed32.
"use strict";
const pb = (() => {
  const utf8 = new TextEncoder();
  const utf8d = new TextDecoder();

  class Writer {
    constructor() { this.parts = []; this.len = 0; }
    bytes(b) { this.parts.push(b); this.len += b.length; }
    varint(n) {
      // Non-negative integers up to 2^53.
      const out = [];
      let v = Math.floor(n);
      while (v >= 0x80) { out.push((v % 0x80) | 0x80); v = Math.floor(v / 0x80); }
      out.push(v);
      this.bytes(Uint8Array.from(out));
    }
    key(field, type) { this.varint(field * 8 + type); }
    uint(field, n) { if (n) { this.key(field, 0); this.varint(n); } }
    double(field, x) {
      if (!x) return;
      this.key(field, 1);
      const b = new Uint8Array(8);
      new DataView(b.buffer).setFloat64(0, x, true);
      this.bytes(b);
    }
    // A double that is sent even when 0 (a proto3 `optional` field: present means given).
    present(field, x) {
      this.key(field, 1);
      const b = new Uint8Array(8);
      new DataView(b.buffer).setFloat64(0, x, true);
      this.bytes(b);
    }
    blob(field, b) { this.key(field, 2); this.varint(b.length); this.bytes(b); }
    string(field, s) { if (s) this.blob(field, utf8.encode(s)); }
    message(field, w) { this.blob(field, w.finish()); }
    finish() {
      const out = new Uint8Array(this.len);
      let o = 0;
      for (const p of this.parts) { out.set(p, o); o += p.length; }
      return out;
    }
  }

  // ClientMessage{config}: c = {frames | times | fps, readout_us, encoding, drop_policy,
  // window, method, rig, sync_offset (a number, or null: the rig's), estimate_sync_offset}.
  function config(c) {
    const w = new Writer();
    if (c.frames) w.uint(1, c.frames);
    if (c.times) {
      const t = new Writer();
      const packed = new Writer();
      for (const x of c.times) {
        const b = new Uint8Array(8);
        new DataView(b.buffer).setFloat64(0, x, true);
        packed.bytes(b);
      }
      t.blob(1, packed.finish());
      w.message(2, t);
    }
    if (c.fps) w.double(3, c.fps);
    w.double(4, c.readout_us || 0);
    w.uint(5, c.encoding || 0);
    w.uint(6, c.drop_policy || 0);
    w.uint(7, c.window || 0);
    w.string(8, c.method || "");
    w.string(9, c.rig || "");
    if (typeof c.sync_offset === "number") w.present(10, c.sync_offset);
    w.uint(11, c.estimate_sync_offset ? 1 : 0);
    const m = new Writer();
    m.message(1, w);
    return m.finish();
  }

  // ClientMessage{pair}.
  function pair(seq, captureTsNs, t2b, b2t) {
    const w = new Writer();
    w.uint(1, seq);
    w.uint(2, captureTsNs);
    w.blob(3, t2b);
    w.blob(4, b2t);
    const m = new Writer();
    m.message(2, w);
    return m.finish();
  }

  // ClientMessage{end}.
  function end() {
    const m = new Writer();
    m.blob(3, new Uint8Array(0));
    return m.finish();
  }

  // Reads the fields of one message: {field: [values]}, varints as Numbers, fixed64 as
  // doubles, length-delimited as Uint8Array views.
  function fields(buf) {
    const dv = new DataView(buf.buffer, buf.byteOffset, buf.byteLength);
    const out = {};
    let i = 0;
    const varint = () => {
      let v = 0, mul = 1, b;
      do {
        if (i >= buf.length) throw new Error("truncated protobuf varint");
        b = buf[i++];
        v += (b & 0x7f) * mul;
        mul *= 128;
      } while (b & 0x80);
      return v;
    };
    while (i < buf.length) {
      const key = varint();
      const field = Math.floor(key / 8), type = key % 8;
      let v;
      if (type === 0) v = varint();
      else if (type === 1) { v = dv.getFloat64(i, true); i += 8; }
      else if (type === 2) { const n = varint(); v = buf.subarray(i, i + n); i += n; }
      else if (type === 5) { v = dv.getUint32(i, true); i += 4; }
      else throw new Error("unsupported protobuf wire type " + type);
      (out[field] = out[field] || []).push(v);
    }
    return out;
  }

  const one = (f, k, d) => (f[k] ? f[k][f[k].length - 1] : d);
  const str = (f, k) => (f[k] ? utf8d.decode(one(f, k)) : "");

  // ServerMessage → {kind, ...fields}.
  function server(buf) {
    const top = fields(buf);
    const kinds = { 1: "ready", 2: "frame", 3: "pair_done", 4: "dropped", 5: "error", 6: "credit",
      7: "sync_estimate" };
    for (const k of Object.keys(top)) {
      const kind = kinds[k];
      if (!kind) continue;
      const f = fields(one(top, k));
      switch (kind) {
        case "ready": return { kind, window: one(f, 1, 0), model: str(f, 2),
          max_frames: one(f, 3, 0), method: str(f, 4), rig: !!one(f, 5, 0),
          sync_offset: one(f, 6, 0) };
        case "frame": return { kind, seq: one(f, 1, 0), index: one(f, 2, 0),
          time: one(f, 3, 0), timestamp_ns: one(f, 4, 0), offset_us: one(f, 5, 0),
          width: one(f, 6, 0), height: one(f, 7, 0), encoding: one(f, 8, 0),
          image: one(f, 9, new Uint8Array(0)) };
        case "pair_done": {
          // realigned: how b2t was resampled onto t2b (a misaligned rig), when it was.
          const r = f[4] ? fields(one(f, 4)) : null;
          return { kind, seq: one(f, 1, 0), frames: one(f, 2, 0), engine_ms: one(f, 3, 0),
            realigned: r && { tx_px: one(r, 1, 0), ty_px: one(r, 2, 0), scale: one(r, 3, 0),
              rotation_deg: one(r, 4, 0), pooled: !!one(r, 5, 0) },
            sync_offset: one(f, 5, 0) };
        }
        case "dropped": return { kind, seq: one(f, 1, 0), reason: str(f, 2) };
        case "error": return { kind, seq: f[1] ? one(f, 1) : null, code: str(f, 2),
          message: str(f, 3) };
        case "credit": return { kind, credits: one(f, 1, 0) };
        case "sync_estimate": return { kind, offset: one(f, 1, 0), adopted: !!one(f, 2, 0),
          pairs: one(f, 3, 0), spread: one(f, 4, 0), message: str(f, 5) };
      }
    }
    return { kind: "unknown" };
  }

  return { config, pair, end, server, ENCODING_PNG: 0, ENCODING_JPEG: 1 };
})();
