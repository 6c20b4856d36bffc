// DroneMotion preference study: two policies' flights from the same start, side by side.
// The page is blind: it knows trial ids, scenes and starts, never which policy is on
// which side (the server records that with each judgement).
"use strict";

const $ = (id) => document.getElementById(id);
// the server embeds a per-session token in the page; every POST must carry it (CSRF)
const CSRF = document.querySelector('meta[name="annotator-csrf"]').content;
const videos = { left: $("video-left"), right: $("video-right") };
const state = { items: [], index: 0, busy: false, paused: false, showing: 0 };

async function api(path, options) {
  const response = await fetch(path, options);
  if (!response.ok) throw new Error(`${path}: ${response.status} ${await response.text()}`);
  return response.json();
}

// -- playback: both flights start together; a shorter one (a crash) holds its last frame
// until the other ends, then both start again --------------------------------------------
function playBoth() {
  state.paused = false;
  for (const v of Object.values(videos)) v.play().catch(() => {});
  $("play").textContent = "❚❚";
}

function pauseBoth() {
  state.paused = true;
  for (const v of Object.values(videos)) v.pause();
  $("play").textContent = "▶";
}

function replay() {
  for (const v of Object.values(videos)) v.currentTime = 0;
  if (!state.paused) playBoth();
}

for (const [side, v] of Object.entries(videos)) {
  v.addEventListener("ended", () => {
    if (Object.values(videos).every((x) => x.ended)) setTimeout(() => { if (!state.paused) replay(); }, 700);
  });
  v.addEventListener("timeupdate", () => {
    $(`clock-${side}`).textContent = `${v.currentTime.toFixed(2)} / ${(v.duration || 0).toFixed(2)} s${v.ended ? " (end)" : ""}`;
  });
}

// -- trials and judgements ----------------------------------------------------------------
function progress() {
  const done = state.items.filter((i) => i.choice).length;
  const el = $("progress");
  el.textContent = `${done} / ${state.items.length} judged`;
  el.dataset.judged = String(done); el.dataset.total = String(state.items.length);
  const item = state.items[state.index];
  document.body.dataset.choice = (item && item.choice) || "";
}

async function show(index) {
  if (!state.items.length) { $("status").textContent = "this study has no trials"; return; }
  const n = state.items.length;
  state.index = ((index % n) + n) % n;
  const item = state.items[state.index];
  const showing = ++state.showing;  // a later show() wins over this one's pending loads
  document.body.dataset.trial = item.id;
  $("trial").textContent = `trial ${state.index + 1} / ${n} · ${item.kind} scene ${item.scene}, start ${item.start}` +
    (item.choice ? ` · judged: ${item.choice}` : "");
  let loaded = 0;
  for (const [side, v] of Object.entries(videos)) {
    v.addEventListener("loadeddata", () => {
      if (showing === state.showing && ++loaded === 2) replay();
    }, { once: true });
    v.src = `/video/${encodeURIComponent(item.id)}/${side}`;
  }
  progress();
}

function nextUnjudged() {
  const n = state.items.length;
  for (let k = 1; k <= n; k++) {
    const i = (state.index + k) % n;
    if (!state.items[i].choice) return i;
  }
  return -1;
}

async function judge(choice) {
  if (state.busy || !state.items.length) return;
  const item = state.items[state.index];
  if (item.choice) {  // the server refuses it too (409): a judgement made after peeking is not blind
    $("status").textContent = `trial ${state.index + 1} is already judged (${item.choice}): a judgement cannot be replaced`;
    return;
  }
  state.busy = true;
  try {
    await api("/api/judge", { method: "POST", headers: { "content-type": "application/json", "x-annotator-csrf": CSRF },
                              body: JSON.stringify({ id: item.id, choice }) });
    item.choice = choice;
    $("status").textContent = `saved: trial ${state.index + 1} → ${choice}`;
    progress();
    const next = nextUnjudged();
    if (next >= 0) await show(next);
    else {
      await showTally();  // the server opens it only now: before, it would tell the sides
      $("status").textContent = "every trial is judged: the preference is below"; $("results").open = true;
    }
  } catch (err) {
    $("status").textContent = `not saved: ${err.message}`;
  } finally { state.busy = false; }
}

// -- the tally (computed by the server from the labels file; served once this annotator has
// judged every trial) ---------------------------------------------------------------------
function percent(stat) {
  if (stat.rate === null) return "–";
  return `${(100 * stat.rate).toFixed(1)} % [${(100 * stat.low).toFixed(1)}, ${(100 * stat.high).toFixed(1)}]`;
}

async function showTally() {
  const tally = await api("/api/tally");
  const body = $("tally").querySelector("tbody");
  body.replaceChildren();
  for (const pair of tally.pairs) {
    for (const [me, other] of [pair.policies, [...pair.policies].reverse()]) {
      const stat = pair.preference[me];
      const row = document.createElement("tr");
      Object.assign(row.dataset, { policy: me, against: other, judgements: String(pair.judgements),
                                   rate: String(stat.rate), low: String(stat.low), high: String(stat.high) });
      for (const text of [me, other, pair.judgements, pair.wins[me], pair.wins[other], pair.ties, percent(stat)]) {
        const cell = document.createElement("td");
        cell.textContent = String(text);  // policy names are text, never markup
        row.appendChild(cell);
      }
      body.appendChild(row);
    }
  }
  $("formula").textContent = tally.formula;
  document.body.dataset.tallied = String(tally.pairs.reduce((s, p) => s + p.judgements, 0));
}

function toggle() { if (state.paused) playBoth(); else pauseBoth(); }

document.addEventListener("keydown", (e) => {
  const keys = { ArrowLeft: () => judge("left"), ArrowRight: () => judge("right"), ArrowDown: () => judge("tie"),
                 t: () => judge("tie"), " ": toggle, r: replay };
  if (keys[e.key]) { e.preventDefault(); keys[e.key](); }
});
$("choose-left").onclick = () => judge("left");
$("choose-right").onclick = () => judge("right");
$("choose-tie").onclick = () => judge("tie");
$("prev").onclick = () => show(state.index - 1);
$("next").onclick = () => show(state.index + 1);
$("play").onclick = toggle;
$("replay").onclick = replay;

(async function start() {
  const queue = await api("/api/queue");
  state.items = queue.items;
  $("who").textContent = `annotator: ${queue.annotator} · ${queue.pairs.map((p) => p.join(" vs ")).join(", ")} · ` +
    `labels: ${queue.labels_file}`;
  const first = state.items.findIndex((it) => !it.choice);  // resume where it stopped
  await show(first >= 0 ? first : 0);
  if (queue.closed) await showTally();
  document.body.dataset.ready = "1";
})().catch((err) => { $("status").textContent = err.message; });
