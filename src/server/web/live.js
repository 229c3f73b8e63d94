// drsc web page, live mode: two local videos (t2b, b2t) are stepped frame by frame (seeking
// both to k / fps), each pair drawn to a canvas, encoded as PNG and sent over GET /v1/stream
// (protobuf, pb.js) within the server's credits, as a rig would; the GS frames (JPEG) are shown
// as they arrive. Uses the page's method and rig.
"use strict";
const live = {
  ws: null,
  credits: 0,
  next: 0,         // index of the next pair to send
  sent: 0,
  done: 0,
  frames: 0,
  engineMs: 0,
  realigned: null, // the last pair's realignment (PairDone.realigned)
  offset: 0,       // the trigger offset the last pair was corrected with
  estimate: null,  // the server's SyncEstimate, once sent
  t0: 0,
  ending: false,
  pumping: false,
  lastUrl: null,
};

function liveStatus(text, isError) {
  const s = $("live-status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

function loadVideo(el, file) {
  return new Promise((resolve, reject) => {
    el.onloadeddata = () => resolve();
    el.onerror = () => reject(new Error(file.name + ": this browser cannot decode the video"));
    el.src = URL.createObjectURL(file);
    el.load();
  });
}

function seek(el, t) {
  return new Promise((resolve) => {
    if (Math.abs(el.currentTime - t) < 1e-6 && el.readyState >= 2) { resolve(); return; }
    el.onseeked = () => resolve();
    el.currentTime = t;
  });
}

// One video frame at time t as PNG bytes.
async function grab(el, t, canvas) {
  await seek(el, t);
  canvas.width = el.videoWidth;
  canvas.height = el.videoHeight;
  canvas.getContext("2d").drawImage(el, 0, 0);
  const blob = await new Promise((r) => canvas.toBlob(r, "image/png"));
  return new Uint8Array(await blob.arrayBuffer());
}

function liveProgress() {
  const s = (performance.now() - live.t0) / 1000;
  liveStatus(live.done + "/" + live.sent + " pairs corrected, " + live.frames + " GS frames, " +
    (live.done / Math.max(s, 1e-3)).toFixed(1) + " pairs/s, engine " +
    (live.done ? (live.engineMs / live.done).toFixed(0) : "?") + " ms/pair" +
    (live.realigned ? ", " + realignedText(live.realigned) : "") +
    offsetText());
}

// The trigger offset: the server's estimate once it has said (adopted or why not), else the
// one the last pair was corrected with.
function offsetText() {
  const e = live.estimate;
  if (e) {
    return ", " + (e.adopted ? "trigger offset " + e.offset.toFixed(3) + " estimated on " +
      e.pairs + " pairs" : e.message);
  }
  return live.offset ? ", trigger offset " + live.offset.toFixed(3) : "";
}

// The rig's misalignment the server measured and removed on the last pair.
function realignedText(r) {
  return "b2t realigned by (" + r.tx_px.toFixed(2) + ", " + r.ty_px.toFixed(2) + ") px, " +
    r.rotation_deg.toFixed(3) + "°, scale " + (100 * r.scale).toFixed(2) + " %" +
    (r.pooled ? " (pooled over the stream)" : "");
}

async function pump() {
  if (live.pumping) return;
  live.pumping = true;
  const a = $("live-video-t2b"), b = $("live-video-b2t");
  const fps = Number($("live-fps").value) || 30;
  const duration = Math.min(a.duration, b.duration);
  const ca = document.createElement("canvas"), cb = document.createElement("canvas");
  try {
    while (live.ws && live.credits > 0 && !live.ending) {
      // Mid-frame times, so that seeking lands inside frame k.
      const t = (live.next + 0.5) / fps;
      if (!(t < duration)) {
        live.ending = true;
        live.ws.send(pb.end());
        break;
      }
      const [ia, ib] = [await grab(a, t, ca), await grab(b, t, cb)];
      if (!live.ws) break;
      const tsNs = Math.round(live.next * 1e9 / fps);
      live.ws.send(pb.pair(live.next, tsNs, ia, ib));
      live.next += 1;
      live.sent += 1;
      live.credits -= 1;
      liveProgress();
    }
  } catch (err) {
    liveStatus(err.message, true);
    stopLive();
  } finally {
    live.pumping = false;
  }
}

function onServer(ev) {
  const m = pb.server(new Uint8Array(ev.data));
  switch (m.kind) {
    case "ready":
      live.credits = m.window;
      liveStatus("streaming with " + m.method + (m.rig ? " (rig calibration applied)" : "") +
        ", window " + m.window);
      pump();
      break;
    case "frame": {
      const url = URL.createObjectURL(new Blob([m.image], { type: "image/jpeg" }));
      $("live-frame").src = url;
      if (live.lastUrl) URL.revokeObjectURL(live.lastUrl);
      live.lastUrl = url;
      live.frames += 1;
      break;
    }
    case "pair_done":
      live.done += 1;
      live.engineMs += m.engine_ms;
      live.realigned = m.realigned;
      live.offset = m.sync_offset;
      liveProgress();
      break;
    case "sync_estimate":
      live.estimate = m;
      liveProgress();
      break;
    case "credit":
      live.credits += m.credits;
      pump();
      break;
    case "dropped":
      live.done += 1;
      break;
    case "error":
      liveStatus((m.seq !== null ? "pair " + m.seq + ": " : "") + m.code + ": " + m.message, true);
      if (m.seq === null) stopLive();
      break;
  }
}

async function startLive() {
  const fa = $("live-t2b").files[0], fb = $("live-b2t").files[0];
  if (!fa || !fb) { liveStatus("pick a t2b and a b2t video", true); return; }
  const a = $("live-video-t2b"), b = $("live-video-b2t");
  try {
    liveStatus("loading the videos…");
    await Promise.all([loadVideo(a, fa), loadVideo(b, fb)]);
  } catch (err) {
    liveStatus(err.message, true);
    return;
  }
  if (a.videoWidth !== b.videoWidth || a.videoHeight !== b.videoHeight) {
    liveStatus("the t2b video is " + a.videoWidth + "x" + a.videoHeight + " but the b2t video is " +
      b.videoWidth + "x" + b.videoHeight + ": both cameras of a rig must have the same size", true);
    return;
  }
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const t = token();
  const url = proto + "//" + location.host + "/v1/stream" + (t ? "?token=" + encodeURIComponent(t) : "");
  Object.assign(live, { credits: 0, next: 0, sent: 0, done: 0, frames: 0, engineMs: 0,
    realigned: null, offset: 0, estimate: null, t0: performance.now(), ending: false });
  const ws = new WebSocket(url, "drsc.v1");
  ws.binaryType = "arraybuffer";
  live.ws = ws;
  ws.onopen = () => {
    const time = Number($("live-time").value);
    ws.send(pb.config({ times: [Number.isFinite(time) ? time : 0.5], encoding: pb.ENCODING_JPEG,
      window: 2, method: selectedMethod(), rig: rigText || "", sync_offset: syncOffset(),
      estimate_sync_offset: $("live-sync-auto").checked }));
  };
  ws.onmessage = onServer;
  ws.onerror = () => liveStatus("the WebSocket connection failed", true);
  ws.onclose = (ev) => {
    if (live.ws === ws) live.ws = null;
    $("live-start").disabled = false;
    $("live-stop").disabled = true;
    if (ev.code === 1000 && live.ending) {
      liveProgress();
      $("live-status").textContent += " · finished";
    } else if (ev.code !== 1000 && ev.code !== 1005) {
      liveStatus("closed by the server (" + ev.code + (ev.reason ? ": " + ev.reason : "") + ")", true);
    }
  };
  $("live-start").disabled = true;
  $("live-stop").disabled = false;
}

function stopLive() {
  if (live.ws) {
    live.ending = true;
    try { live.ws.send(pb.end()); } catch (_) { live.ws.close(); }
  }
}

$("live-start").addEventListener("click", startLive);
$("live-stop").addEventListener("click", stopLive);
