// drsc web page: upload a t2b/b2t pair to POST /v1/correct (format=json), play the frames.
"use strict";
const $ = (id) => document.getElementById(id);
const files = { t2b: null, b2t: null };
let frames = [];   // [{index, time, offset_us, url}]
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
  $("preview-" + which).src = URL.createObjectURL(file);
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
  return q;
}

function body() {
  const fd = new FormData();
  fd.append("t2b", files.t2b, files.t2b.name || "t2b.png");
  fd.append("b2t", files.b2t, files.b2t.name || "b2t.png");
  return fd;
}

// API token, for servers started with --api-keys-file: asked for when /v1 answers 401, kept
// for this tab only (sessionStorage), sent as Authorization: Bearer.
function authHeaders() {
  const t = $("token").value.trim();
  if (t) sessionStorage.setItem("drsc-token", t);
  return t ? { Authorization: "Bearer " + t } : {};
}

function askToken(why) {
  $("token-row").hidden = false;
  $("token").focus();
  setStatus(why, true);
}

$("token").value = sessionStorage.getItem("drsc-token") || "";
fetch("/v1/models", { headers: authHeaders() }).then((r) => {
  if (r.status === 401) askToken("this server requires an API token");
}).catch(() => {});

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

function show(i) {
  if (!frames.length) return;
  current = (i + frames.length) % frames.length;
  const f = frames[current];
  $("frame").src = f.url;
  $("scrub").value = current;
  const us = f.offset_us !== undefined ? ", " + f.offset_us.toFixed(1) + " µs" : "";
  $("frame-info").textContent = "frame " + (current + 1) + "/" + frames.length +
    " (t = " + f.time.toFixed(3) + us + ")";
  document.querySelectorAll("#frames img").forEach((img, k) =>
    img.classList.toggle("current", k === current));
}

function play(on) {
  if (timer) { clearInterval(timer); timer = null; }
  if (on) timer = setInterval(() => show(current + 1), 120);
}

$("form").addEventListener("submit", async (e) => {
  e.preventDefault();
  if (!files.t2b || !files.b2t) { setStatus("pick a t2b and a b2t image", true); return; }
  setStatus("correcting…");
  $("run").disabled = true;
  play(false);
  try {
    const t0 = performance.now();
    const json = await (await request("json")).json();
    frames = json.frames.map((f) => ({
      index: f.index, time: f.time, offset_us: f.offset_us,
      url: "data:image/png;base64," + f.png_base64,
    }));
    const strip = $("frames");
    strip.replaceChildren(...frames.map((f, k) => {
      const img = document.createElement("img");
      img.src = f.url;
      img.alt = "frame " + k;
      img.dataset.time = f.time;
      img.addEventListener("click", () => { play(false); show(k); });
      return img;
    }));
    $("scrub").max = frames.length - 1;
    $("result").hidden = false;
    show(0);
    play(true);
    setStatus(frames.length + " frames, " + json.width + "x" + json.height + " in " +
      Math.round(performance.now() - t0) + " ms");
  } catch (err) {
    setStatus(err.message, true);
  } finally {
    $("run").disabled = false;
  }
});

$("prev").addEventListener("click", () => { play(false); show(current - 1); });
$("next").addEventListener("click", () => { play(false); show(current + 1); });
$("play").addEventListener("click", () => play(!timer));
$("scrub").addEventListener("input", () => { play(false); show(Number($("scrub").value)); });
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
