// cmpc monitor page: draws each snapshot the server pushes over /ws. Everything from the wire is
// shown with textContent (never as HTML): ids and STATUSTEXT come from other machines.
"use strict";

const $ = (id) => document.getElementById(id);
const trails = new Map();           // aircraft id -> [{t, p: [n, e, d]}]
const strip = [];                   // {t, solve, sep}
const STRIP_S = 60;
const stats = { updates: 0, badMessages: 0, latencies: [], lastPositionRx: new Map(), snapshot: null };
window.cmpcStats = stats;           // read by the tests and the benchmark
let pending = null;                 // the confirmed action waiting for the operator
let updateTimes = [];
let lastUpdate = 0;
let socketOpen = false;

const fmt = (v, digits = 2) => (v === null || v === undefined ? "-" : Number(v).toFixed(digits));

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => { socketOpen = true; showLink(); };
  ws.onclose = () => {
    socketOpen = false;
    $("link-state").textContent = "disconnected: retrying"; $("link-state").className = "bad";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    let snap;
    try { snap = JSON.parse(ev.data); } catch (e) { stats.badMessages++; return; }
    try { update(snap); } catch (e) { stats.badMessages++; console.error(e); }
  };
}

function update(snap) {
  stats.snapshot = snap;
  const cfg = snap.config;
  const present = new Set();
  for (const v of snap.vehicles) if (v.pos_ned_m) { addTrail(v.id, snap.t, v.pos_ned_m, cfg.trail_s); present.add(v.id); }
  for (const t of snap.traffic) if (!t.own) { addTrail(t.id, snap.t, t.pos_ned_m, cfg.trail_s); present.add(t.id); }
  for (const id of [...trails.keys()]) if (!present.has(id)) trails.delete(id);  // forgotten by the monitor
  const seps = snap.traffic.filter((t) => t.distance_m !== null && !t.stale).map((t) => t.distance_m);
  const solve = snap.plans.length ? Math.max(...snap.plans.map((p) => p.solve_ms)) : null;
  strip.push({ t: snap.t, solve, sep: seps.length ? Math.min(...seps) : null });
  while (strip.length && strip[0].t < snap.t - STRIP_S) strip.shift();

  renderHeader(snap);
  renderVehicles(snap);
  renderTraffic(snap);
  renderPlans(snap);
  renderMessages(snap);
  drawMap(snap);
  drawAltitude(snap);
  drawStrip();

  // end-to-end latency: the vehicle's position message arrived at the monitor at position_rx (UNIX s)
  const now = Date.now() / 1000;
  for (const v of snap.vehicles) {
    if (v.position_rx && stats.lastPositionRx.get(v.system_id) !== v.position_rx) {
      stats.lastPositionRx.set(v.system_id, v.position_rx);
      stats.latencies.push(now - v.position_rx);
      if (stats.latencies.length > 5000) stats.latencies.shift();
    }
  }
  stats.updates++;
  lastUpdate = now;
  updateTimes.push(now);
  while (updateTimes.length && updateTimes[0] < now - 2) updateTimes.shift();
}

function addTrail(id, t, p, keep) {
  let tr = trails.get(id);
  if (!tr) trails.set(id, (tr = []));
  tr.push({ t, p });
  while (tr.length && tr[0].t < t - keep) tr.shift();
}

function renderHeader(snap) {
  const banner = $("alert-banner");
  banner.className = `level-${snap.level}`;
  if (snap.alerts.length) {
    const a = snap.alerts[0];
    banner.textContent = `${a.level.toUpperCase()}: ${a.intruder} ${fmt(a.distance_m)} m from ${a.ownship}`;
  } else banner.textContent = "clear";
  showLink();
  const ul = $("alerts");
  ul.replaceChildren(...snap.alerts.map((a) => li(
    `${a.level}: ${a.intruder} / ${a.ownship}: ${fmt(a.distance_m)} m now, ${fmt(a.cpa_m)} m in ${fmt(a.cpa_t_s, 1)} s`,
    `level-${a.level}`)));
  if (!snap.alerts.length) ul.replaceChildren(li("none"));
  const c = snap.counters;
  const z = Object.entries(c.zenoh_rejected).map(([k, n]) => `${k} ${n}`).join(", ") || "none";
  const a = Object.entries(c.adsb_rejected).map(([k, n]) => `${k} ${n}`).join(", ") || "none";
  const r = Object.entries(c.remote_id_rejected || {}).map(([k, n]) => `${k} ${n}`).join(", ") || "none";
  $("counters").textContent = `MAVLink bad data ${c.mavlink.bad_data || 0}, bad fields ${c.mavlink.bad_field || 0}; ` +
    `Zenoh rejected: ${z}; ADS-B refused: ${a}; Remote ID refused: ${r}; HTTP bad requests ${c.http ? c.http.bad_requests : 0}; page errors ${stats.badMessages}`;
}

function li(text, cls) { const e = document.createElement("li"); e.textContent = text; if (cls) e.className = cls; return e; }

function row(cells, attrs = {}) {
  const tr = document.createElement("tr");
  for (const [k, v] of Object.entries(attrs)) tr.setAttribute(k, v);
  for (const [cls, text] of cells) {
    const td = document.createElement("td"); td.className = cls; td.textContent = text; tr.appendChild(td);
  }
  return tr;
}

function renderVehicles(snap) {
  $("veh-table").tBodies[0].replaceChildren(...snap.vehicles.map((v) => row([
    ["sys", v.system_id], ["mode", v.mode + (v.failsafe ? " (FAILSAFE)" : "")], ["armed", v.armed ? "armed" : "disarmed"],
    ["battery", v.battery_pct === null ? "-" : `${v.battery_pct}%`], ["age", `${fmt(v.link_age_s, 1)} s`],
    ["pos", v.pos_ned_m ? v.pos_ned_m.map((x) => fmt(x)).join(", ") : "-"], ["speed", `${fmt(v.speed_m_s)} m/s`],
  ], { "data-sysid": v.system_id, class: v.failsafe ? "level-warning" : v.link_age_s > snap.config.stale_s ? "stale" : "" })));
  const sel = $("veh-select");
  const ids = snap.vehicles.map((v) => String(v.system_id));
  if ([...sel.options].map((o) => o.value).join() !== ids.join()) {
    const keep = sel.value;
    sel.replaceChildren(...ids.map((id) => { const o = document.createElement("option"); o.value = id; o.textContent = id; return o; }));
    if (ids.includes(keep)) sel.value = keep;
  }
}

function renderTraffic(snap) {
  $("traffic-table").tBodies[0].replaceChildren(...snap.traffic.map((t) => row([
    ["id", t.own ? `${t.id} (own)` : t.id], ["source", { adsb: "ADS-B", "remote-id": "Remote ID" }[t.source] || "Zenoh"],
    ["age", `${fmt(t.age_s, 1)} s`],
    ["distance", t.distance_m === null ? "-" : `${fmt(t.distance_m)} m`],
    ["closing", t.closing_m_s === null ? "-" : `${fmt(t.closing_m_s)} m/s`],
    ["cpa-t", t.cpa_t_s === null ? "-" : `${fmt(t.cpa_t_s, 1)} s`], ["cpa", t.cpa_m === null ? "-" : `${fmt(t.cpa_m)} m`],
    ["level", t.stale ? "stale" : t.own ? "" : t.level],
  ], { "data-id": t.id, class: t.stale ? "stale" : `level-${t.level}` })));
}

function renderPlans(snap) {
  $("plan-table").tBodies[0].replaceChildren(...snap.plans.map((p) => row([
    ["id", p.id], ["status", p.status], ["fallback", p.fallback || ""], ["solve", `${fmt(p.solve_ms, 1)} ms`],
    ["solver", p.solver || ""], ["gap", p.gap === null || p.gap === undefined ? "-" : p.gap.toExponential(1)],
    ["nodes", p.nodes === null || p.nodes === undefined ? "-" : String(p.nodes)],
    ["goal", p.goal_ned_m.map((x) => fmt(x, 1)).join(", ")], ["age", `${fmt(p.age_s, 1)} s`],
  ], { "data-id": p.id })));
}

function renderMessages(snap) {
  const msgs = [];
  for (const v of snap.vehicles) for (const m of v.statustexts) msgs.push({ ...m, sys: v.system_id });
  msgs.sort((a, b) => b.t - a.t);
  const ul = $("statustext");
  ul.replaceChildren(...msgs.slice(0, 30).map((m) => li(
    `${new Date(m.t * 1000).toLocaleTimeString()} [${m.sys}] ${m.severity}: ${m.text}`,
    ["emergency", "alert", "critical", "error"].includes(m.severity) ? "level-warning" : m.severity === "warning" ? "level-caution" : "")));
}

// --- drawing -----------------------------------------------------------------------------------

const COLORS = { own: "#4fc3f7", clear: "#ff8a65", caution: "#ffd866", warning: "#ff4d5e", stale: "#6d7885",
  goal: "#9ccc65", nominal: "#e0e0e0", contingency: "#ce93d8" };

// a view maps two coordinates of NED onto a canvas at one scale, fitted around what is drawn
function fit(canvas, points, pad = 1.0, minSpan = 6.0) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const [x, y] of points) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  if (!isFinite(x0)) { x0 = -5; x1 = 5; y0 = -5; y1 = 5; }
  x0 -= pad; x1 += pad; y0 -= pad; y1 += pad;
  const grow = (a, b) => { const extra = Math.max(0, minSpan - (b - a)) / 2; return [a - extra, b + extra]; };
  [x0, x1] = grow(x0, x1); [y0, y1] = grow(y0, y1);
  const s = Math.min(canvas.width / (x1 - x0), canvas.height / (y1 - y0));
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  return { s, px: (x) => canvas.width / 2 + (x - cx) * s, py: (y) => canvas.height / 2 - (y - cy) * s };
}

function scene(snap) {
  // everything drawn, as [label, colour, [[n, e, d], ...], kind]
  const items = [];
  const own = new Set(snap.vehicles.map((v) => v.id));
  for (const [id, tr] of trails) {
    const t = snap.traffic.find((x) => x.id === id);
    const colour = own.has(id) ? COLORS.own : t ? COLORS[t.stale ? "stale" : t.level] : COLORS.stale;
    items.push({ kind: "trail", colour, pts: tr.map((x) => x.p) });
  }
  for (const p of snap.plans) {
    p.horizons.forEach((h, i) => items.push({ kind: i === 0 ? "nominal" : "contingency", colour: COLORS[i === 0 ? "nominal" : "contingency"], pts: h.pos_ned_m }));
    items.push({ kind: "goal", colour: COLORS.goal, pts: [p.goal_ned_m] });
  }
  for (const v of snap.vehicles) if (v.pos_ned_m) items.push({ kind: "own", colour: COLORS.own, pts: [v.pos_ned_m], r: 0.3, label: v.id });
  for (const t of snap.traffic) if (!t.own) items.push({ kind: "intruder", colour: COLORS[t.stale ? "stale" : t.level], pts: [t.pos_ned_m], r: t.radius_m, label: t.id });
  return items;
}

// a canvas draws at the size it is shown (the layout scales it), so text and lines keep their size
function fitCanvas(canvas) {
  if (!canvas.dataset.aspect) canvas.dataset.aspect = String(canvas.height / canvas.width);
  const w = Math.max(100, Math.round(canvas.clientWidth || canvas.width));
  const h = Math.round(w * Number(canvas.dataset.aspect));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

function drawView(canvas, snap, project) {
  fitCanvas(canvas);
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const items = scene(snap);
  const all = items.flatMap((it) => it.pts.map(project));
  const v = fit(canvas, all);
  // grid, 1 m or coarser
  let step = 1; while (step * v.s < 25) step *= 2;
  ctx.strokeStyle = "#1c232b"; ctx.lineWidth = 1;
  for (let i = -200; i <= 200; i++) {
    const x = v.px(i * step), y = v.py(i * step);
    if (x >= 0 && x <= canvas.width) { ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, canvas.height); ctx.stroke(); }
    if (y >= 0 && y <= canvas.height) { ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(canvas.width, y); ctx.stroke(); }
  }
  ctx.fillStyle = "#6d7885"; ctx.font = "11px system-ui"; ctx.fillText(`grid ${step} m`, 6, canvas.height - 6);
  const labels = [];
  for (const it of items) {
    const pts = it.pts.map(project);
    ctx.strokeStyle = it.colour; ctx.fillStyle = it.colour;
    if (it.kind === "trail" || it.kind === "nominal" || it.kind === "contingency") {
      ctx.setLineDash(it.kind === "contingency" ? [5, 4] : []);
      ctx.lineWidth = it.kind === "trail" ? 1.5 : 2;
      ctx.globalAlpha = it.kind === "trail" ? 0.6 : 0.9;
      ctx.beginPath();
      pts.forEach(([x, y], i) => (i ? ctx.lineTo(v.px(x), v.py(y)) : ctx.moveTo(v.px(x), v.py(y))));
      ctx.stroke(); ctx.setLineDash([]); ctx.globalAlpha = 1;
    } else if (it.kind === "goal") {
      const [x, y] = pts[0]; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(v.px(x) - 6, v.py(y) - 6); ctx.lineTo(v.px(x) + 6, v.py(y) + 6);
      ctx.moveTo(v.px(x) - 6, v.py(y) + 6); ctx.lineTo(v.px(x) + 6, v.py(y) - 6); ctx.stroke();
    } else {
      const [x, y] = pts[0];  // the body to scale, see-through so that the plans stay visible
      ctx.globalAlpha = 0.35;
      ctx.beginPath(); ctx.arc(v.px(x), v.py(y), Math.max(3, it.r * v.s), 0, 2 * Math.PI); ctx.fill();
      ctx.globalAlpha = 1; ctx.lineWidth = 1.5; ctx.stroke();
      if (it.kind === "own") {  // the alert thresholds around the ownship
        ctx.lineWidth = 1; ctx.setLineDash([3, 3]);
        for (const [r, c] of [[snap.config.caution_m, COLORS.caution], [snap.config.warning_m, COLORS.warning]]) {
          ctx.strokeStyle = c; ctx.beginPath(); ctx.arc(v.px(x), v.py(y), r * v.s, 0, 2 * Math.PI); ctx.stroke();
        }
        ctx.setLineDash([]);
      }
      labels.push({ text: it.label, x: v.px(x) + 6, y: v.py(y) - 6 });
    }
  }
  // the labels last, each moved down clear of those placed before it (aircraft at one altitude
  // stand in a row in the altitude view)
  ctx.fillStyle = "#dde3ea";
  const placed = [];
  for (const l of labels) {
    const w = ctx.measureText(l.text).width, h = 12;
    let y = l.y;
    for (let tries = 0; tries < 20 && placed.some((b) => l.x < b.x + b.w && b.x < l.x + w && y - h < b.y && b.y - h < y); tries++) y += h;
    placed.push({ x: l.x, y, w });
    ctx.fillText(l.text, l.x, y);
  }
  canvas.dataset.labels = JSON.stringify(placed.map((b) => [b.x, b.y - 12, b.w, 12]));  // for the page's test
  if (snap.level !== "clear") {  // the whole view takes the alert's colour
    ctx.strokeStyle = COLORS[snap.level]; ctx.lineWidth = 6; ctx.strokeRect(3, 3, canvas.width - 6, canvas.height - 6);
  }
}

const drawMap = (snap) => drawView($("map"), snap, (p) => [p[1], p[0]]);       // x = east, y = north
const drawAltitude = (snap) => drawView($("alt"), snap, (p) => [p[1], -p[2]]);  // x = east, y = up

function drawStrip() {
  const c = $("strip");
  fitCanvas(c);
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  if (!strip.length) return;
  const t1 = strip[strip.length - 1].t, t0 = t1 - STRIP_S;
  const series = [["solve", "#64b5f6", "ms"], ["sep", "#ffb74d", "m"]];
  series.forEach(([key, colour, unit], k) => {
    const vals = strip.map((s) => s[key]).filter((x) => x !== null);
    const top = Math.max(1e-3, ...vals) * 1.1;
    ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.beginPath();
    let started = false;
    for (const s of strip) {
      if (s[key] === null) { started = false; continue; }
      const x = ((s.t - t0) / STRIP_S) * c.width, y = c.height - (s[key] / top) * (c.height - 10);
      if (started) ctx.lineTo(x, y); else { ctx.moveTo(x, y); started = true; }
    }
    ctx.stroke();
    ctx.fillStyle = colour; ctx.font = "11px system-ui";
    ctx.fillText(`${key === "solve" ? "solve" : "separation"} max ${fmt(top / 1.1, 1)} ${unit}`, 6 + k * 170, 12);
  });
}

// --- operator actions, each confirmed ----------------------------------------------------------

function ask(text, body) {
  pending = body;
  $("confirm-text").textContent = text;
  $("confirm").hidden = false;
}

const ACTION_BUTTONS = ["btn-hold", "btn-land", "btn-goal", "confirm-yes"];

// the operator token, when the server needs one: from the address the monitor printed (#token=...),
// kept for this tab only
const TOKEN = (() => {
  const m = /(?:^#|&)token=([^&]+)/.exec(location.hash);
  if (m) { sessionStorage.setItem("cmpc-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
  return sessionStorage.getItem("cmpc-token");
})();

async function send(body) {
  $("action-result").textContent = `${body.action}: sending…`;
  ACTION_BUTTONS.forEach((id) => ($(id).disabled = true));  // one action at a time
  try {
    const headers = { "Content-Type": "application/json" };
    if (TOKEN) headers.Authorization = `Bearer ${TOKEN}`;
    const r = await fetch("/api/action", { method: "POST", headers, body: JSON.stringify(body) });
    const j = await r.json();
    $("action-result").textContent = j.ok ? `${j.action} ${j.target}: ${j.result}` : `${body.action} failed: ${j.error || j.result}`;
  } catch (e) {
    $("action-result").textContent = `${body.action} failed: ${e}`;
  } finally {
    ACTION_BUTTONS.forEach((id) => ($(id).disabled = false));
  }
}

function selectedVehicle() {
  const v = Number($("veh-select").value);
  if (!v) { $("action-result").textContent = "no vehicle"; return null; }
  return v;
}

function selectedAircraftId(sysid) {
  const v = stats.snapshot && stats.snapshot.vehicles.find((x) => x.system_id === sysid);
  return v ? v.id : null;
}

$("btn-hold").onclick = () => { const v = selectedVehicle(); if (v) ask(`Put vehicle ${v} in Hold?`, { action: "hold", system_id: v }); };
$("btn-land").onclick = () => { const v = selectedVehicle(); if (v) ask(`Land vehicle ${v} now?`, { action: "land", system_id: v }); };
$("btn-goal").onclick = () => {
  const v = selectedVehicle(); if (!v) return;
  const g = ["goal-n", "goal-e", "goal-d"].map((id) => Number($(id).value));
  if (!g.every(Number.isFinite)) { $("action-result").textContent = "goal: N, E, D must be numbers"; return; }
  const id = selectedAircraftId(v);
  ask(`Send ${id} to N ${g[0]}, E ${g[1]}, D ${g[2]}?`, { action: "goal", id, goal_ned_m: g });
};
$("confirm-yes").onclick = () => { $("confirm").hidden = true; if (pending) send(pending); pending = null; };
$("confirm-no").onclick = () => { $("confirm").hidden = true; pending = null; $("action-result").textContent = "cancelled"; };

// one status: live with its rate, late, or how long nothing has come (whether or not the socket noticed)
function showLink() {
  if (!socketOpen) return;  // the socket's own state says it
  const now = Date.now() / 1000, age = lastUpdate ? now - lastUpdate : Infinity;
  const rate = updateTimes.filter((t) => t >= now - 2).length / 2;
  const el = $("link-state");
  if (age > 3) { el.textContent = lastUpdate ? `no updates for ${age.toFixed(0)} s` : "no updates yet"; el.className = "bad"; }
  else if (age > 1) { el.textContent = `late: last update ${age.toFixed(1)} s ago`; el.className = "warn"; }
  else { el.textContent = `live, ${rate.toFixed(0)} update${rate >= 0.5 && rate < 1.5 ? "" : "s"}/s`; el.className = "good"; }
}
setInterval(showLink, 250);

connect();
