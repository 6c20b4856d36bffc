// DroneMotion annotator: the clip's video beside its reconstructed camera path.
// No libraries: a canvas, an orbit camera and a perspective projection are enough.
"use strict";

const $ = (id) => document.getElementById(id);
const video = $("video"), canvas = $("view"), ctx = canvas.getContext("2d");
// the server embeds a per-session token in the page; every POST must carry it (CSRF)
const CSRF = document.querySelector('meta[name="annotator-csrf"]').content;
const state = { items: [], index: 0, item: null, frames: [], current: -1,
                yaw: 0.8, pitch: 0.45, zoom: 2.0, basis: null, busy: false };

async function api(path, options) {
  const response = await fetch(path, options);
  if (!response.ok) throw new Error(`${path}: ${response.status} ${await response.text()}`);
  return response.json();
}

// -- vectors --------------------------------------------------------------------------
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return mul(a, 1 / n); };

function setupBasis(frames) {
  const posed = frames.filter((f) => f.c);
  const centre = mul(posed.reduce((s, f) => add(s, f.c), [0, 0, 0]), 1 / posed.length);
  // SfM has no gravity: "up" is the cameras' mean up axis
  const up = norm(posed.reduce((s, f) => add(s, f.u), [0, 0, 0]));
  let fwd = posed.reduce((s, f) => add(s, f.f), [0, 0, 0]);
  fwd = norm(sub(fwd, mul(up, dot(fwd, up))));
  if (!isFinite(fwd[0])) fwd = norm(cross(up, [1, 0, 0]));
  const side = cross(fwd, up);
  const radius = Math.max(1e-6, ...posed.map((f) => Math.hypot(...sub(f.c, centre))));
  state.basis = { centre, up, fwd, side, radius };
}

function project(p) {
  const { centre, up, fwd, side, radius } = state.basis;
  const d = mul(sub(p, centre), 1 / radius);
  let x = dot(d, side), y = dot(d, fwd), z = dot(d, up);
  const cy = Math.cos(state.yaw), sy = Math.sin(state.yaw);
  [x, y] = [cy * x - sy * y, sy * x + cy * y];
  const cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
  const depth = cp * y + sp * z + state.zoom, height = -sp * y + cp * z;
  const f = canvas.height * 0.9;
  return [canvas.width / 2 + (f * x) / depth, canvas.height / 2 - (f * height) / depth, depth];
}

function frustum(frame, size, colour, width) {
  const right = cross(mul(frame.u, -1), frame.f); // camera x = y × z, y = −up
  const base = add(frame.c, mul(frame.f, size));
  const corners = [[1, 1], [1, -1], [-1, -1], [-1, 1]].map(([a, b]) =>
    project(add(base, add(mul(right, a * size * 0.6), mul(frame.u, b * size * 0.35)))));
  const apex = project(frame.c);
  ctx.strokeStyle = colour; ctx.lineWidth = width;
  ctx.beginPath();
  for (const c of corners) { ctx.moveTo(apex[0], apex[1]); ctx.lineTo(c[0], c[1]); }
  corners.forEach((c, i) => (i ? ctx.lineTo(c[0], c[1]) : ctx.moveTo(c[0], c[1])));
  ctx.closePath();
  ctx.stroke();
  const top = project(add(base, mul(frame.u, size * 0.6))); // a tick marks "up"
  const mid = project(add(base, mul(frame.u, size * 0.35)));
  ctx.beginPath(); ctx.moveTo(mid[0], mid[1]); ctx.lineTo(top[0], top[1]); ctx.stroke();
}

function drawGrid(frames) {
  // a faint ground grid under the lowest camera, for depth cues
  const { centre, up, fwd, side, radius } = state.basis;
  const low = Math.min(...frames.filter((f) => f.c).map((f) => dot(sub(f.c, centre), up))) - 0.3 * radius;
  const origin = add(centre, mul(up, low));
  ctx.strokeStyle = "rgba(120,130,150,0.18)"; ctx.lineWidth = 1;
  for (let k = -4; k <= 4; k++) {
    for (const [a, b] of [[side, fwd], [fwd, side]]) {
      const p = project(add(origin, add(mul(a, (k * radius) / 3), mul(b, -1.4 * radius))));
      const q = project(add(origin, add(mul(a, (k * radius) / 3), mul(b, 1.4 * radius))));
      if (p[2] > 0.05 && q[2] > 0.05) { ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke(); }
    }
  }
}

function draw() {
  ctx.fillStyle = "#0e1014";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  const frames = state.frames;
  if (!frames.length || !state.basis) return;
  const n = frames.length, size = 0.09 * state.basis.radius;
  drawGrid(frames);
  ctx.lineWidth = 2;
  for (let i = 1; i < n; i++) {
    const a = frames[i - 1], b = frames[i];
    if (!a.c || !b.c) continue;
    const pa = project(a.c), pb = project(b.c);
    ctx.strokeStyle = `hsl(${200 - (160 * i) / n}, 80%, ${a.interpolated ? 45 : 60}%)`;
    ctx.beginPath(); ctx.moveTo(pa[0], pa[1]); ctx.lineTo(pb[0], pb[1]); ctx.stroke();
  }
  for (let i = 0; i < n; i++) {  // unregistered frames: grey marks where the path breaks
    if (frames[i].c) continue;
    const prev = frames.slice(0, i).reverse().find((f) => f.c);
    if (prev) { const p = project(prev.c); ctx.fillStyle = "#777"; ctx.fillRect(p[0] - 3, p[1] - 3, 6, 6); }
  }
  const every = Math.max(1, Math.round(n / 14));
  frames.forEach((f, i) => { if (f.c && i % every === 0) frustum(f, size, "rgba(200,210,230,0.55)", 1); });
  const now = frames[state.current];
  if (now && now.c) {
    frustum(now, size * 1.6, "#ff4d4d", 2.5);
    const p = project(now.c);
    ctx.fillStyle = "#ff4d4d"; ctx.beginPath(); ctx.arc(p[0], p[1], 4, 0, 7); ctx.fill();
  }
  ctx.fillStyle = "#9aa"; ctx.font = "12px system-ui";
  ctx.fillText(`frame ${Math.max(0, state.current) + 1} / ${n}`, 10, 18);
}

// -- video sync -------------------------------------------------------------------------
function frameAt(t) {
  let best = 0, gap = Infinity;
  state.frames.forEach((f, i) => { const d = Math.abs(f.t - t); if (d < gap) { gap = d; best = i; } });
  return best;
}

function tick() {
  const item = state.item;
  if (item) {
    const t = video.currentTime;
    if (t >= item.end_s - 0.01 && !video.paused) video.currentTime = item.start_s; // loop the clip
    if (t < item.start_s - 0.05) video.currentTime = item.start_s;
    const k = frameAt(t);
    if (k !== state.current) { state.current = k; document.body.dataset.frame = String(k); draw(); }
    $("scrub").value = String(Math.round((1000 * (t - item.start_s)) / Math.max(1e-3, item.end_s - item.start_s)));
    $("clock").textContent = `${(t - item.start_s).toFixed(2)} / ${(item.end_s - item.start_s).toFixed(2)} s`;
    $("play").textContent = video.paused ? "▶" : "❚❚";
  }
  requestAnimationFrame(tick);
}

// -- queue and labels -------------------------------------------------------------------
function progress() {
  const done = state.items.filter((i) => i.label).length;
  const el = $("progress");
  el.textContent = `${done} / ${state.items.length} labeled`;
  el.dataset.labeled = String(done); el.dataset.total = String(state.items.length);
  const label = state.items[state.index] && state.items[state.index].label;
  document.body.className = label ? `done-${label}` : "";
}

function describe(item) {
  const f = (v, d = 3) => (v === null || v === undefined ? "–" : typeof v === "number" ? v.toFixed(d) : v);
  const verdict = item.status === "ok" ? "kept" : `dropped: ${item.reason}`;
  return `${item.clip_id}  (${item.title || item.video_id})\n` +
    `UKF score ${f(item.ukf_score)} vs threshold ${f(state.threshold)} → ${verdict}\n` +
    `registered ${item.registered}/${item.reconstructed} (${f(item.registered_fraction, 2)})  ` +
    `reprojection ${f(item.reproj_error, 2)} px  focal ${f(item.focal_px, 0)} px  ` +
    `max speed ${f(item.max_speed_ratio, 2)}× mean  rotation deviation ${f(item.ukf_rotation_deviation_deg, 2)}°  ` +
    `${item.preset}/${item.mapper}`;
}

async function show(index) {
  if (!state.items.length) { $("status").textContent = "nothing to label: every sampled reconstruction has a label"; return; }
  state.index = (index + state.items.length) % state.items.length;
  const summary = state.items[state.index];
  const item = await api(`/api/item/${encodeURIComponent(summary.id)}`);
  state.item = item; state.frames = item.path.frames; state.current = -1;
  setupBasis(state.frames);
  document.body.dataset.item = item.id;
  $("stats").textContent = describe(item);
  video.src = `/video/${encodeURIComponent(item.id)}#t=${item.start_s},${item.end_s}`;
  // each clip starts playing on its own (muted): label with one key per clip
  video.addEventListener("loadedmetadata", () => { video.currentTime = item.start_s; video.play().catch(() => {}); },
                         { once: true });
  progress(); draw();
}

async function label(value) {
  if (state.busy || !state.item) return;
  state.busy = true;
  try {
    await api("/api/label", { method: "POST", headers: { "content-type": "application/json", "x-annotator-csrf": CSRF },
                              body: JSON.stringify({ id: state.item.id, label: value }) });
    state.items[state.index].label = value;
    $("status").textContent = `${state.item.clip_id}: ${value}`;
    progress();
    const next = state.items.findIndex((it, i) => i > state.index && !it.label);
    const any = state.items.findIndex((it) => !it.label);
    if (next >= 0 || any >= 0) await show(next >= 0 ? next : any);
  } catch (err) {
    $("status").textContent = `not saved: ${err.message}`;
  } finally { state.busy = false; }
}

function toggle() { if (video.paused) video.play().catch(() => {}); else video.pause(); }

document.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT" && e.target.type !== "range") return;
  const keys = { c: () => label("correct"), x: () => label("incorrect"), s: () => label("skip"),
                 ArrowRight: () => show(state.index + 1), ArrowLeft: () => show(state.index - 1), " ": toggle };
  if (keys[e.key]) { e.preventDefault(); keys[e.key](); }
});
$("correct").onclick = () => label("correct");
$("incorrect").onclick = () => label("incorrect");
$("skip").onclick = () => label("skip");
$("next").onclick = () => show(state.index + 1);
$("prev").onclick = () => show(state.index - 1);
$("play").onclick = toggle;
$("scrub").oninput = (e) => {
  const item = state.item; if (!item) return;
  video.currentTime = item.start_s + (Number(e.target.value) / 1000) * (item.end_s - item.start_s);
};

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  state.yaw += (e.clientX - drag[0]) * 0.01;
  state.pitch = Math.max(-1.5, Math.min(1.5, state.pitch + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY]; draw();
});
canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.zoom *= e.deltaY > 0 ? 1.1 : 1 / 1.1; draw(); });

(async function start() {
  const queue = await api("/api/queue");
  state.items = queue.items; state.threshold = queue.threshold;
  $("who").textContent = `annotator: ${queue.annotator} · labels: ${queue.labels_file}`;
  const first = state.items.findIndex((it) => !it.label);  // resume where it stopped
  await show(first >= 0 ? first : 0);
  document.body.dataset.ready = "1";
  requestAnimationFrame(tick);
})().catch((err) => { $("status").textContent = err.message; });
