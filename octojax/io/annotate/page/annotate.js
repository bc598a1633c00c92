// octojax annotate: the page of one view. Plain JS, no libraries; talks to server.py's API.
// Coordinates sent to the server are the config's: video pixels (x, y), whole-video frames.
"use strict";

const V = Number((location.pathname.match(/\/view\/(\d+)/) || [0, "0"])[1]);
const $ = (id) => document.getElementById(id);
const api = `/api/view/${V}`;

let info = null;          // this view's entry of /api/session
let state = null;         // level, clicks, proximal_polygon, distal_polygon, chosen, note
let frame = 0;            // the whole-video frame shown in the segments picture
let labels = null;        // {key, w, h, ids: Int32Array}
let frameImage = null;    // {key, img}
let compositeImage = null;
let drawing = null;       // "proximal" | "distal" while a polygon is being drawn
let draft = [];           // its corners so far
let dragging = null;      // {key, index} while a corner is dragged
let previewTimer = null;
let previewCount = 0;     // previews asked for
let previewBusy = false;  // one in flight at a time
let previewAgain = false; // the state changed while it ran

function setStatus(text, kind) {
  const s = $("status");
  s.textContent = text;
  s.className = kind || "";
}

async function call(method, url, body) {
  const opts = {method};
  if (body !== undefined) {
    opts.headers = {"Content-Type": "application/json"};
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(url, opts);
  const type = r.headers.get("Content-Type") || "";
  if (!r.ok) {
    let message = `HTTP ${r.status}`;
    if (type.includes("json")) message = (await r.json()).error || message;
    throw new Error(message);
  }
  if (type.includes("json")) return r.json();
  return r;
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`could not load ${url}`));
    img.src = url;
  });
}

// --- segments (user action 1) ---------------------------------------------------------------

function colour(id) {  // a stable colour per segment id
  const h = Math.imul(id + 1, 2654435761) >>> 0;
  return [64 + (h & 255) * 0.75, 64 + ((h >>> 8) & 255) * 0.75, 64 + ((h >>> 16) & 255) * 0.75];
}

async function loadSegments() {
  const key = `${state.level}/${frame}`, f = frame;
  if (!labels || labels.key !== key) {
    const r = await call("GET", `${api}/labels?level=${state.level}&frame=${f}`);
    const w = Number(r.headers.get("X-Width")), h = Number(r.headers.get("X-Height"));
    const ids = new Int32Array(await r.arrayBuffer());
    if (key !== `${state.level}/${frame}`) return;  // a newer level or frame was asked for
    labels = {key, w, h, ids};
  }
  if (!frameImage || frameImage.key !== String(f)) {
    const img = await loadImage(`${api}/frame.png?frame=${f}`);
    if (f !== frame) return;
    frameImage = {key: String(f), img};
  }
  if (labels.key === `${state.level}/${frame}`) drawSegments();
}

function drawSegments() {
  const c = $("segments");
  const {w, h, ids} = labels;
  c.width = w;
  c.height = h;
  c.style.width = `${info.width}px`;
  const g = c.getContext("2d");
  g.drawImage(frameImage.img, 0, 0);
  const img = g.getImageData(0, 0, w, h);
  const px = img.data;
  const chosen = new Set(state.chosen);
  for (let i = 0; i < w * h; i++) {
    const id = ids[i];
    const inside = chosen.has(id);
    const edge = (i % w < w - 1 && ids[i + 1] !== id) || (i + w < w * h && ids[i + w] !== id);
    const [r, gg, b] = colour(id);
    const a = inside ? 0.7 : 0.3;
    if (edge && inside) {
      px[4 * i] = 255; px[4 * i + 1] = 255; px[4 * i + 2] = 255;
    } else {
      px[4 * i] = (1 - a) * px[4 * i] + a * r;
      px[4 * i + 1] = (1 - a) * px[4 * i + 1] + a * gg;
      px[4 * i + 2] = (1 - a) * px[4 * i + 2] + a * b;
    }
  }
  g.putImageData(img, 0, 0);
  c.dataset.level = String(state.level);
  c.dataset.frame = String(frame);
}

async function onSegmentClick(e) {
  const c = $("segments");  // the pyramid's pixel under the pointer, in video pixels
  const xs = Math.min(Math.floor(e.offsetX * c.width / c.clientWidth), c.width - 1);
  const ys = Math.min(Math.floor(e.offsetY * c.height / c.clientHeight), c.height - 1);
  const x = xs / info.sx, y = ys / info.sy;
  await change(() => call("POST", `${api}/toggle`, {x, y, frame}));
}

async function setLevel(value) {
  await change(() => call("POST", `${api}/state`, {level: value}));
}

// --- polygons (user action 2) ---------------------------------------------------------------

const KEYS = {proximal: "proximal_polygon", distal: "distal_polygon"};
const STROKE = {proximal: "#0a6cff", distal: "#ff2020"};

function drawComposite() {
  const c = $("composite");
  c.width = info.width;
  c.height = info.height;
  const g = c.getContext("2d");
  g.drawImage(compositeImage, 0, 0);
  for (const kind of ["proximal", "distal"]) {
    const pts = drawing === kind ? draft : state[KEYS[kind]];
    if (!pts.length) continue;
    g.strokeStyle = STROKE[kind];
    g.fillStyle = STROKE[kind] + "33";
    g.lineWidth = 2;
    g.beginPath();
    pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    if (drawing !== kind) {
      g.closePath();
      g.fill();
    }
    g.stroke();
    g.fillStyle = STROKE[kind];
    for (const [x, y] of pts) g.fillRect(x - 3, y - 3, 6, 6);
  }
}

function canvasPoint(e) {
  const c = $("composite");  // offsets are from the padding edge, inside the border
  return [e.offsetX * c.width / c.clientWidth, e.offsetY * c.height / c.clientHeight];
}

function nearestCorner(p) {
  let best = null;
  for (const kind of ["proximal", "distal"]) {
    state[KEYS[kind]].forEach(([x, y], index) => {
      const d = Math.hypot(x - p[0], y - p[1]);
      if (d <= 7 && (!best || d < best.d)) best = {key: KEYS[kind], index, d};
    });
  }
  return best;
}

function startDrawing(kind) {
  drawing = kind;
  draft = [];
  $("finish").disabled = false;
  $("draw-proximal").classList.toggle("active", kind === "proximal");
  $("draw-distal").classList.toggle("active", kind === "distal");
  setStatus(`drawing the ${kind === "proximal" ? "base" : "tip"} polygon: click its corners, ` +
            "then Finish", "busy");
  drawComposite();
}

function stopDrawing() {
  drawing = null;
  draft = [];
  $("finish").disabled = true;
  $("draw-proximal").classList.remove("active");
  $("draw-distal").classList.remove("active");
}

async function finishDrawing() {
  if (!drawing) return;
  const key = KEYS[drawing], pts = draft, kind = drawing;
  stopDrawing();
  if (pts.length < 3) {  // keep the polygon there was
    setStatus(`the ${kind === "proximal" ? "base" : "tip"} polygon needs 3 corners or more; ` +
              "it is unchanged", "error");
    drawComposite();
    return;
  }
  await change(() => call("POST", `${api}/state`, {[key]: pts}));
}

function onCompositeDown(e) {
  if (e.button !== 0) return;
  const p = canvasPoint(e);
  if (drawing) {
    draft.push([Math.round(p[0] * 100) / 100, Math.round(p[1] * 100) / 100]);
    drawComposite();
    return;
  }
  const hit = nearestCorner(p);
  if (hit) dragging = hit;
}

function onCompositeMove(e) {
  if (!dragging) return;
  const p = canvasPoint(e);
  state[dragging.key][dragging.index] = [Math.round(p[0] * 100) / 100,
                                         Math.round(p[1] * 100) / 100];
  drawComposite();
}

async function onCompositeUp() {
  if (!dragging) return;
  const key = dragging.key;
  dragging = null;
  await change(() => call("POST", `${api}/state`, {[key]: state[key]}));
}

async function onCompositeMenu(e) {
  e.preventDefault();
  if (drawing) return;
  const hit = nearestCorner(canvasPoint(e));
  if (!hit) return;
  const pts = state[hit.key].filter((_, i) => i !== hit.index);
  await change(() => call("POST", `${api}/state`, {[hit.key]: pts}));
}

// --- state, preview, save -------------------------------------------------------------------

async function change(request) {
  try {
    state = await request();
    setStatus("", "");
  } catch (err) {
    setStatus(err.message, "error");
    state = await call("GET", `${api}/state`);  // back to what the server holds
  }
  await show();
  document.body.dataset.changes = String(Number(document.body.dataset.changes || 0) + 1);
}

async function show(preview = true) {
  $("note").textContent = state.note + (state.clicks_elsewhere ?
    ` (${state.clicks_elsewhere} clicks in frames outside this window are kept)` : "");
  if (info.segmentation === "swa") {
    $("level").value = state.level;
    $("level-number").value = state.level;
    $("level-info").textContent = `of ${info.n_levels} · ${state.chosen.length} segment` +
      `${state.chosen.length === 1 ? "" : "s"} chosen · ${state.clicks.length} clicks`;
    $("frame-info").textContent = `${frame} (window ${info.window[0]}–${info.window[1] - 1})`;
    await loadSegments();
  }
  drawComposite();
  if (preview) schedulePreview();
}

function schedulePreview() {
  clearTimeout(previewTimer);
  const ready = state.proximal_polygon.length >= 3 && state.distal_polygon.length >= 3 &&
    (info.segmentation !== "swa" || state.chosen.length > 0);
  if (!ready) {
    $("preview-status").textContent =
      "the preview needs both polygons (3 corners or more) and a chosen segment";
    return;
  }
  previewTimer = setTimeout(updatePreview, 400);
}

async function updatePreview() {
  if (previewBusy) {  // one at a time: ask again when this one is done
    previewAgain = true;
    return;
  }
  previewBusy = true;
  const n = ++previewCount;
  $("preview-status").textContent = "computing the preview… (the first one compiles, " +
    "a few tens of seconds)";
  try {
    const r = await call("GET", `${api}/preview.png?t=${n}`);
    const blob = await r.blob();
    const img = $("preview");
    const old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    img.hidden = false;
    img.dataset.count = String(n);
    if (!previewAgain) $("preview-status").textContent = "preview up to date";
  } catch (err) {
    $("preview-status").textContent = `no preview: ${err.message}`;
  } finally {
    previewBusy = false;
    if (previewAgain) {
      previewAgain = false;
      schedulePreview();
    }
  }
}

async function save() {
  if (drawing) {  // an unfinished drawing is dropped, not saved
    stopDrawing();
    drawComposite();
  }
  setStatus("saving…", "busy");
  try {
    const r = await call("POST", "/api/save", {});
    setStatus(`${r.message}. Run \`octojax track\` on it; stop this server with Ctrl-C.`, "ok");
  } catch (err) {
    setStatus(err.message, "error");
  }
}

async function main() {
  const session = await call("GET", "/api/session");
  $("config").textContent = `config: ${session.config}`;
  const nav = $("views");
  session.views.forEach((view, v) => {
    const a = document.createElement("a");
    a.href = `/view/${v}`;
    a.textContent = view.name + (view.error ? " (error)" : "");
    if (v === V) a.className = "current";
    nav.appendChild(a);
  });
  for (const w of session.warnings) {
    const p = document.createElement("p");
    p.textContent = w;
    $("warnings").appendChild(p);
  }
  $("save").onclick = save;
  info = session.views[V];
  if (!info) {
    setStatus(`there is no view ${V}; this config has ${session.views.length}.`, "error");
    return;
  }
  document.title = `octojax annotate · ${info.name}`;
  if (info.error) {
    setStatus(info.error, "error");
    for (const s of document.querySelectorAll("main section")) s.classList.add("disabled");
    document.body.dataset.ready = "1";
    return;
  }
  state = await call("GET", `${api}/state`);
  compositeImage = await loadImage(`${api}/composite.png`);
  if (info.segmentation === "swa") {
    for (const id of ["level", "level-number"]) {
      $(id).min = 1;
      $(id).max = info.n_levels;
    }
    $("frame").min = info.clickable[0];  // the frames that take clicks
    $("frame").max = info.clickable[1] - 1;
    const [lo, hi] = info.clickable;
    const mine = state.clicks.filter(([, , f]) => f >= lo && f < hi);
    frame = mine.length ? Math.round(mine[0][2]) :
      Math.floor((info.clickable[0] + info.clickable[1]) / 2);
    $("frame").value = frame;
    $("level").addEventListener("change", () => setLevel(Number($("level").value)));
    $("level-number").addEventListener("change", () => setLevel(Number($("level-number").value)));
    $("frame").addEventListener("input", async () => {
      frame = Number($("frame").value);
      await show(false);  // the preview does not depend on the frame shown
    });
    $("segments").addEventListener("click", onSegmentClick);
    $("clear-segments").onclick = () => change(() => call("POST", `${api}/state`, {clicks: []}));
  } else {
    $("segments").hidden = true;
    $("masks-note").hidden = false;
    for (const id of ["level", "level-number", "frame", "clear-segments"]) $(id).disabled = true;
  }
  $("draw-proximal").onclick = () => startDrawing("proximal");
  $("draw-distal").onclick = () => startDrawing("distal");
  $("finish").onclick = finishDrawing;
  $("propose").onclick = () => change(() => call("POST", `${api}/propose`));
  const c = $("composite");
  c.addEventListener("mousedown", onCompositeDown);
  c.addEventListener("mousemove", onCompositeMove);
  window.addEventListener("mouseup", onCompositeUp);
  c.addEventListener("contextmenu", onCompositeMenu);
  document.addEventListener("keydown", (e) => {
    if (!drawing) return;
    if (e.key === "Enter") {
      e.preventDefault();  // not also a press of the focused button
      finishDrawing();
    } else if (e.key === "Escape") {
      stopDrawing();
      setStatus("", "");
      drawComposite();
    }
  });
  await show();
  document.body.dataset.ready = "1";
}

main().catch((err) => setStatus(`the page failed to start: ${err.message}`, "error"));
