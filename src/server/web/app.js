// drsc web page: pick (or try the sample) t2b/b2t pair, POST /v1/correct (format=json) with
// the chosen method and rig, then compare the GS frames with the inputs (wipe) and scrub
// through them with each frame's scan time. The live mode is in live.js.
"use strict";
const $ = (id) => document.getElementById(id);
const files = { t2b: null, b2t: null };
let rigText = null;   // the rig.json chosen, as text
let frames = [];      // [{index, time, offset_us, url}]
let current = 0;
let timer = null;

function setStatus(text, isError) {
  const s = $("status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

function pick(which, file) {
  if (!file) return;
  files[which] = file;
  const name = $("name-" + which);
  name.textContent = file.name + " (" + Math.round(file.size / 1024) + " KiB)";
  // Browsers show PNG, JPEG, BMP and WebP but rarely TIFF; the server reads all of them.
  const img = $("preview-" + which);
  img.onerror = () => {
    img.removeAttribute("src");
    name.textContent += ", no preview in this browser";
  };
  img.src = URL.createObjectURL(file);
}

for (const which of ["t2b", "b2t"]) {
  const input = $(which);
  input.addEventListener("change", () => pick(which, input.files[0]));
  const zone = $("drop-" + which);
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    pick(which, e.dataTransfer.files[0]);
  });
}

// The rig calibration (drsc calibrate's rig.json): checked here for being JSON with a
// version, validated by the server.
$("rig").addEventListener("change", async () => {
  const f = $("rig").files[0];
  rigText = null;
  $("rig-info").textContent = "";
  if (!f) return;
  try {
    const text = await f.text();
    const v = JSON.parse(text);
    if (v.version === undefined) throw new Error("no \"version\" field: is this a drsc rig.json?");
    rigText = text;
    const lens = v.distortion && v.distortion.grid
      ? ", lens distortion on a " + v.distortion.grid.join("x") + " grid" : "";
    $("rig-info").textContent = f.name + ": " + (v.orientation || "none") + ", " +
      (v.size ? v.size.join("x") : "?") + " frames" + lens;
  } catch (err) {
    $("rig").value = "";
    $("rig-info").textContent = "not used: " + err.message;
  }
});
$("rig-clear").addEventListener("click", () => {
  $("rig").value = "";
  rigText = null;
  $("rig-info").textContent = "";
});

// API token, for servers started with --api-keys-file: asked for when /v1 answers 401, kept
// for this tab only (sessionStorage), sent as Authorization: Bearer.
function token() {
  const t = $("token").value.trim();
  if (t) sessionStorage.setItem("drsc-token", t);
  return t;
}

function authHeaders() {
  const t = token();
  return t ? { Authorization: "Bearer " + t } : {};
}

function askToken(why) {
  $("token-row").hidden = false;
  $("token").focus();
  setStatus(why, true);
}

function selectedMethod() {
  return $("method").value || "auto";
}

// What the server runs: the method menu, the line under the title.
async function loadModels() {
  try {
    const r = await fetch("/v1/models", { headers: authHeaders() });
    if (r.status === 401) { askToken("this server requires an API token"); return; }
    const m = await r.json();
    const primary = m.model ? m.model.method : "?";
    const sel = $("method");
    const keep = sel.value;
    sel.replaceChildren();
    const add = (value, label) => {
      const o = document.createElement("option");
      o.value = value;
      o.textContent = label;
      sel.append(o);
    };
    add("auto", "auto (" + primary + ")");
    for (const x of m.methods || []) {
      const what = x.method === "geometric" ? "training-free" :
        x.preset + ", " + x.parameters.toLocaleString() + " parameters";
      add(x.method, x.method + " (" + what + ")");
    }
    if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
    const others = (m.methods || []).slice(1).map((x) => x.method);
    $("server-info").textContent = "Serving " + primary + " (" + (m.model ? m.model.source : "") +
      ")" + (others.length ? "; also " + others.join(", ") + " on request" : "") + " · " +
      m.workers + " worker(s) × " + m.threads_per_worker + " thread(s)" +
      (m.rig ? " · server rig calibration: " + m.rig.orientation : "");
  } catch (err) {
    $("server-info").textContent = "could not read /v1/models: " + err.message;
  }
}

$("token").value = sessionStorage.getItem("drsc-token") || "";
loadModels();
$("token").addEventListener("change", loadModels);

function params(format) {
  const q = new URLSearchParams({ format });
  const mode = document.querySelector("input[name=mode]:checked").value;
  const readout = $("readout").value;
  if (mode === "frames") {
    q.set("frames", $("frames").value);
    if (readout && Number(readout) > 0) q.set("readout_us", readout);
  } else {
    q.set("fps", $("fps").value);
    q.set("readout_us", readout);
  }
  q.set("method", selectedMethod());
  return q;
}

function body() {
  const fd = new FormData();
  fd.append("t2b", files.t2b, files.t2b.name || "t2b.png");
  fd.append("b2t", files.b2t, files.b2t.name || "b2t.png");
  if (rigText) fd.append("rig", rigText);
  const d = syncOffset();
  if (d !== null) fd.append("sync_offset", String(d));
  return fd;
}

// The trigger offset field: a number of readouts, or null (empty: the rig's).
function syncOffset() {
  const v = $("sync-offset").value.trim();
  return v === "" || !Number.isFinite(Number(v)) ? null : Number(v);
}

async function request(format) {
  const resp = await fetch("/v1/correct?" + params(format),
    { method: "POST", body: body(), headers: authHeaders() });
  if (resp.status === 401) $("token-row").hidden = false;
  if (!resp.ok) {
    let msg = resp.status + " " + resp.statusText;
    try { msg = (await resp.json()).error.message; } catch (_) { /* not JSON */ }
    throw new Error(msg);
  }
  return resp;
}

// "decode;dur=1.2, queue;dur=0.1, ..." → {decode: 1.2, queue: 0.1, ...}
function serverTiming(header) {
  const out = {};
  for (const part of (header || "").split(",")) {
    const m = part.trim().match(/^([a-z]+);dur=([0-9.]+)$/);
    if (m) out[m[1]] = Number(m[2]);
  }
  return out;
}

function ms(x) {
  return x === undefined ? "?" : (x < 10 ? x.toFixed(1) : Math.round(x)) + " ms";
}

function show(i) {
  if (!frames.length) return;
  current = (i + frames.length) % frames.length;
  const f = frames[current];
  $("frame").src = f.url;
  $("scrub").value = current;
  const us = f.offset_us !== undefined ? ", " + f.offset_us.toFixed(1) + " µs" : "";
  $("frame-info").textContent = "frame " + (current + 1) + "/" + frames.length +
    " (t = " + f.time.toFixed(3) + us + ")";
  document.querySelectorAll("#strip figure").forEach((fig, k) =>
    fig.classList.toggle("current", k === current));
}

function play(on) {
  if (timer) { clearInterval(timer); timer = null; }
  if (on && frames.length > 1) timer = setInterval(() => show(current + 1), 150);
}

// The wipe: the GS frame is shown right of the line, the chosen input left of it.
function wipe() {
  const p = Number($("wipe").value);
  $("frame").style.clipPath = "inset(0 0 0 " + p + "%)";
  $("wipe-line").style.left = p + "%";
}

function compareWith() {
  const f = files[$("compare-with").value];
  if (f) $("base").src = URL.createObjectURL(f);
}

async function run() {
  if (!files.t2b || !files.b2t) { setStatus("pick a t2b and a b2t image", true); return; }
  setStatus("correcting…");
  $("run").disabled = true;
  $("sample").disabled = true;
  play(false);
  try {
    const t0 = performance.now();
    const resp = await request("json");
    const timing = serverTiming(resp.headers.get("server-timing"));
    const method = resp.headers.get("x-drsc-method") || "?";
    const rig = resp.headers.get("x-drsc-rig") || "none";
    const json = await resp.json();
    const wall = performance.now() - t0;
    frames = json.frames.map((f) => ({
      index: f.index, time: f.time, offset_us: f.offset_us,
      url: "data:image/png;base64," + f.png_base64,
    }));
    const strip = $("strip");
    strip.replaceChildren(...frames.map((f, k) => {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.src = f.url;
      img.alt = "frame " + k;
      img.dataset.time = f.time;
      const cap = document.createElement("figcaption");
      cap.textContent = "t = " + f.time.toFixed(3);
      fig.append(img, cap);
      fig.addEventListener("click", () => { play(false); show(k); });
      return fig;
    }));
    $("scrub").max = frames.length - 1;
    $("result").hidden = false;
    compareWith();
    wipe();
    show(Math.floor((frames.length - 1) / 2));
    const offset = json.sync_offset ? " · trigger offset " + json.sync_offset : "";
    $("timings").textContent = "method " + method + " · rig " + rig + offset + " · server: decode " +
      ms(timing.decode) + ", queue " + ms(timing.queue) + ", engine " + ms(timing.engine) +
      ", encode " + ms(timing.encode) + ", total " + ms(timing.total) + " · round trip " +
      ms(wall);
    setStatus(frames.length + " frames, " + json.width + "x" + json.height + " in " +
      Math.round(wall) + " ms");
  } catch (err) {
    setStatus(err.message, true);
  } finally {
    $("run").disabled = false;
    $("sample").disabled = false;
  }
}

// The built-in sample: a synthetic pair served by this server (/sample/t2b.png, b2t.png).
async function trySample() {
  setStatus("loading the sample…");
  try {
    for (const which of ["t2b", "b2t"]) {
      const r = await fetch("/sample/" + which + ".png");
      if (!r.ok) throw new Error("sample " + which + ": " + r.status);
      const blob = await r.blob();
      pick(which, new File([blob], "sample_" + which + ".png", { type: "image/png" }));
    }
  } catch (err) {
    setStatus(err.message, true);
    return;
  }
  await run();
}

$("form").addEventListener("submit", (e) => { e.preventDefault(); run(); });
$("sample").addEventListener("click", trySample);
$("prev").addEventListener("click", () => { play(false); show(current - 1); });
$("next").addEventListener("click", () => { play(false); show(current + 1); });
$("play").addEventListener("click", () => play(!timer));
$("scrub").addEventListener("input", () => { play(false); show(Number($("scrub").value)); });
$("wipe").addEventListener("input", wipe);
$("compare-with").addEventListener("change", compareWith);
$("download").addEventListener("click", async () => {
  try {
    const blob = await (await request("zip")).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = "frames.zip";
    a.click();
  } catch (err) {
    setStatus(err.message, true);
  }
});
