// Valun GCS map: plain JS + SVG. Map coordinates are the mission's ENU metres; SVG user
// units are metres with y flipped (svg y = -north) so north is up.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const UAV_COLORS = ["#c0392b", "#2471a3", "#7d3c98", "#117a65", "#b9770e", "#2e4053"];
const VEC_SCALE_S = 2500;   // a velocity vector of v m/s is drawn v * VEC_SCALE_S metres long

const S = {
  scenario: null, sections: {}, alerts: [], captures: [], skew: 0, view: null,
  selectedDet: null, ws: null, connected: false, fieldVersion: -1, autoFit: true, lastFit: 0,
};

const $ = (id) => document.getElementById(id);
const P = (x, y) => `${x.toFixed(1)},${(-y).toFixed(1)}`;
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function esc(s) { return String(s ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c])); }
function fmt(v, nd = 1, unit = "") { return (v === null || v === undefined || !isFinite(v)) ? "–" : `${Number(v).toFixed(nd)}${unit}`; }
function uavColor(id) { return UAV_COLORS[(id - 1 + UAV_COLORS.length) % UAV_COLORS.length]; }
function clockText(t_s) {
  if (!isFinite(t_s) || !S.scenario) return "--:--:--";
  const d = new Date((t_s + S.scenario.utc_offset_h * 3600) * 1000);
  return d.toISOString().substr(11, 8);
}
function dur(s) {
  if (s === null || s === undefined || !isFinite(s)) return "–";
  s = Math.max(0, Math.round(s));
  return `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
}
function serverWall() { return Date.now() / 1000 + S.skew; }
function missionNow() {
  const c = S.sections.clock;
  if (!c) return NaN;
  if (c.paused || c.scale === 0) return c.t0_mission_s;
  return c.t0_mission_s + c.scale * (serverWall() - c.t0_wall_s);
}

// --- view: pan and zoom -----------------------------------------------------------
function mpp() {   // metres per screen pixel
  const svg = $("map");
  return S.view.w / Math.max(1, svg.clientWidth);
}
function applyView() {
  const v = S.view, svg = $("map");
  const aspect = svg.clientHeight / Math.max(1, svg.clientWidth);
  v.h = v.w * aspect;
  svg.setAttribute("viewBox", `${v.cx - v.w / 2} ${-v.cy - v.h / 2} ${v.w} ${v.h}`);
  renderScalebar();
  renderDynamic();
}
function fitView() {
  const [x0, x1, y0, y1] = S.scenario.box, svg = $("map");
  const aspect = svg.clientHeight / Math.max(1, svg.clientWidth);
  const w = Math.max(x1 - x0, (y1 - y0) / aspect) * 1.04;
  S.view = {cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, w: w, h: w * aspect};
  applyView();
}
// Until the operator pans or zooms, keep the action in view: the mission's deployment
// circle, the land unit, the UAVs and the drifters (never zooming in on its own after the
// first fit, so the picture does not jump).
function missionBounds() {
  const sc = S.scenario, pts = [sc.land_unit];
  for (const d of sc.deployments) if (d.active) {
    pts.push([d.center[0] - d.radius_m, d.center[1] - d.radius_m], [d.center[0] + d.radius_m, d.center[1] + d.radius_m]);
  }
  for (const u of S.sections.uavs || []) if (u.x !== undefined && u.x !== null) pts.push([u.x, u.y]);
  for (const d of S.sections.drifters || []) if (d.x !== null) pts.push([d.x, d.y]);
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  return [Math.min(...xs) - 500, Math.max(...xs) + 500, Math.min(...ys) - 500, Math.max(...ys) + 500];
}
function autoFit(force) {
  if (!S.autoFit || !S.view) return;
  const now = Date.now();
  if (!force && now - S.lastFit < 2000) return;
  S.lastFit = now;
  const [x0, x1, y0, y1] = missionBounds(), v = S.view, svg = $("map");
  const inside = x0 >= v.cx - v.w / 2 && x1 <= v.cx + v.w / 2 && y0 >= v.cy - v.h / 2 && y1 <= v.cy + v.h / 2;
  if (inside && !force) return;
  const aspect = svg.clientHeight / Math.max(1, svg.clientWidth);
  const w = Math.max(x1 - x0, (y1 - y0) / aspect, 3000);
  S.view = {cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, w: force ? w : Math.max(w, v.w), h: 0};
  applyView();
}
function setupPanZoom() {
  const svg = $("map");
  let drag = null;
  svg.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    S.autoFit = false;
    const r = svg.getBoundingClientRect();
    const fx = (ev.clientX - r.left) / r.width - 0.5, fy = (ev.clientY - r.top) / r.height - 0.5;
    const k = ev.deltaY > 0 ? 1.2 : 1 / 1.2;
    const v = S.view;
    const px = v.cx + fx * v.w, py = v.cy - fy * v.h;
    v.w = Math.min(Math.max(v.w * k, 150), 60000);
    v.h = v.w * r.height / r.width;
    v.cx = px - fx * v.w; v.cy = py + fy * v.h;
    applyView();
  }, {passive: false});
  svg.addEventListener("mousedown", (ev) => { S.autoFit = false; drag = {x: ev.clientX, y: ev.clientY, cx: S.view.cx, cy: S.view.cy}; svg.classList.add("dragging"); });
  window.addEventListener("mousemove", (ev) => {
    if (!drag) return;
    const m = mpp();
    S.view.cx = drag.cx - (ev.clientX - drag.x) * m;
    S.view.cy = drag.cy + (ev.clientY - drag.y) * m;
    applyView();
  });
  window.addEventListener("mouseup", () => { drag = null; svg.classList.remove("dragging"); });
  svg.addEventListener("dblclick", () => { S.autoFit = false; fitView(); });
  window.addEventListener("resize", applyView);
}
function renderScalebar() {
  const m = mpp(), target = 120 * m;
  const p = Math.pow(10, Math.floor(Math.log10(target)));
  const len = [1, 2, 5, 10].map((k) => k * p).filter((v) => v <= target).pop() || p;
  $("scalebar-bar").style.width = `${len / m}px`;
  $("scalebar-text").textContent = len >= 1000 ? `${len / 1000} km` : `${len} m`;
}

// --- static layers ----------------------------------------------------------------
function renderStatic() {
  const sc = S.scenario, [x0, x1, y0, y1] = sc.box;
  const sea = $("sea");
  sea.setAttribute("x", x0); sea.setAttribute("y", -y1);
  sea.setAttribute("width", x1 - x0); sea.setAttribute("height", y1 - y0);
  const land = $("layer-land");
  land.innerHTML = "";
  for (const poly of sc.land) {
    const d = poly.map((ring) => "M" + ring.map((p) => P(p[0], p[1])).join("L") + "Z").join("");
    el("path", {d: d, class: "land"}, land);
  }
  $("mission-name").textContent = sc.mission ? `· ${sc.name} mission ${sc.mission.id} (${sc.mission.start_clock}–${sc.mission.end_clock})` : `· ${sc.name}`;
  const stops = sc.colormap.map((c, i) => `${c} ${(100 * i / (sc.colormap.length - 1)).toFixed(0)}%`).join(",");
  $("colorbar").style.background = `linear-gradient(to right, ${stops})`;
  $("legend-vectors").textContent = `arrows: 0.1 m/s = ${0.1 * VEC_SCALE_S} m on the map; dashed circles: target deployments`;
}

// --- dynamic layers (re-rendered on updates and zoom) ---------------------------------
function renderDeployments() {
  const g = $("layer-deploy"), m = mpp();
  g.innerHTML = "";
  for (const d of S.scenario.deployments) {
    el("circle", {cx: d.center[0], cy: -d.center[1], r: d.radius_m, class: "deploy" + (d.active ? "" : " inactive")}, g);
    const t = el("text", {x: d.center[0], y: -d.center[1] - d.radius_m - 5 * m, class: "map-label", "text-anchor": "middle",
                          "font-size": 12 * m, style: `stroke-width:${3 * m}px`}, g);
    t.textContent = `deployment ${d.name} (${d.n_targets} targets)`;
  }
  const lu = S.scenario.land_unit, gl = $("layer-landunit");
  gl.innerHTML = "";
  el("rect", {x: lu[0] - 5 * m, y: -lu[1] - 5 * m, width: 10 * m, height: 10 * m, class: "landunit"}, gl);
  const t = el("text", {x: lu[0] + 8 * m, y: -lu[1] + 4 * m, class: "map-label", "font-size": 11 * m, style: `stroke-width:${3 * m}px`}, gl);
  t.textContent = "land unit";
}
function arrow(g, x, y, u, v, cls, headCls, m) {
  const L = Math.hypot(u, v) * VEC_SCALE_S;
  if (L < 1) return;
  const x2 = x + u * VEC_SCALE_S, y2 = y + v * VEC_SCALE_S;
  el("line", {x1: x, y1: -y, x2: x2, y2: -y2, class: cls}, g);
  const a = Math.atan2(v, u), h = Math.min(L * 0.4, 7 * m);
  const p1 = [x2 - h * Math.cos(a - 0.45), y2 - h * Math.sin(a - 0.45)];
  const p2 = [x2 - h * Math.cos(a + 0.45), y2 - h * Math.sin(a + 0.45)];
  el("polygon", {points: `${P(x2, y2)} ${P(p1[0], p1[1])} ${P(p2[0], p2[1])}`, class: headCls}, g);
}
function renderFlow() {
  const g = $("layer-flow"), m = mpp(), f = S.sections.flow;
  g.innerHTML = "";
  if (!f || !f.arrows) return;
  for (const a of f.arrows) arrow(g, a[0], a[1], a[2], a[3], "flow-arrow", "flow-head", m);
}
function renderDrifters() {
  const g = $("layer-drifters"), m = mpp();
  g.innerHTML = "";
  for (const d of S.sections.drifters || []) {
    if (d.track.length > 1) el("polyline", {points: d.track.map((p) => P(p[0], p[1])).join(" "), class: "drifter-track"}, g);
    if (d.x === null) continue;
    if (d.ve_mps !== null && d.vn_mps !== null) arrow(g, d.x, d.y, d.ve_mps, d.vn_mps, "drifter-vec", "flow-head", m);
    el("circle", {cx: d.x, cy: -d.y, r: 4.5 * m, class: "drifter" + (d.role === "validation" ? " validation" : ""), id: `drifter-${d.id}`}, g);
    const t = el("text", {x: d.x + 6 * m, y: -d.y - 5 * m, class: "map-label", "font-size": 10 * m, style: `stroke-width:${2.5 * m}px`}, g);
    t.textContent = `D${d.id}`;
  }
}
function renderUavs() {
  const gt = $("layer-uav-tracks"), gf = $("layer-footprints"), gu = $("layer-uavs"), m = mpp();
  gt.innerHTML = ""; gf.innerHTML = ""; gu.innerHTML = "";
  for (const u of S.sections.uavs || []) {
    if (u.x === undefined || u.x === null) continue;
    const c = uavColor(u.id);
    if (u.track && u.track.length > 1) el("polyline", {points: u.track.map((p) => P(p[0], p[1])).join(" "), class: "uav-track", stroke: c}, gt);
    if (u.footprint) el("polygon", {points: u.footprint.map((p) => P(p[0], p[1])).join(" "), class: "footprint", stroke: c}, gf);
    const g = el("g", {id: `uav-marker-${u.id}`, class: "uav" + (u.link_ok ? "" : " lost"), "data-x": u.x, "data-y": u.y,
                       transform: `translate(${u.x.toFixed(1)},${(-u.y).toFixed(1)})`}, gu);
    const k = 9 * m;
    el("path", {d: `M0,${-1.6 * k} L${k},${k} L0,${0.45 * k} L${-k},${k} Z`, class: "uav-body", fill: c,
                transform: `rotate(${u.heading_deg || 0})`}, g);
    const t = el("text", {x: 12 * m, y: -8 * m, class: "uav-label map-label", "font-size": 12 * m, fill: c, style: `stroke-width:${3 * m}px`}, g);
    t.textContent = `UAV ${u.id} ${u.mode || ""}`;
  }
}
function renderDetectionsMap() {
  // one mark per fused object (services/detector/objects.py), at its fused position
  const g = $("layer-detections"), m = mpp();
  g.innerHTML = "";
  for (const d of S.sections.objects || []) {
    if (d.x === null || d.y === null) continue;
    const cls = (d.decision || "pending") + " " + d.state;
    const r = (d.state === "suspicious" ? 4 : 6) * m;
    const e = el("path", {d: `M${d.x},${-d.y - r} L${d.x + r},${-d.y} L${d.x},${-d.y + r} L${d.x - r},${-d.y} Z`,
                          class: `detection-mark ${cls}` + (S.selectedDet === d.id ? " selected" : ""), id: `det-mark-${d.id}`}, g);
    e.addEventListener("click", () => selectDetection(d.id, false));
    const tt = el("title", {}, e);
    tt.textContent = `${d.cls} ${d.state}: seen in ${d.seen} of ${d.covering} images, P(real) ${fmt(100 * d.p_real, 0)}%`;
  }
}
function renderCapturesAppend(items) {
  const g = $("layer-captures");
  for (const c of items) {
    if (!c.fp) continue;
    el("polygon", {points: c.fp.map((p) => P(p[0], p[1])).join(" "), class: "capture" + (c.ok ? "" : " failed"),
                   "data-id": c.id}, g);
  }
  const max = 5000;
  while (g.childNodes.length > max) g.removeChild(g.firstChild);
}
function renderField() {
  const f = S.sections.field, img = $("field-img");
  if (!f) { img.setAttribute("href", ""); $("legend-max").textContent = "–"; return; }
  const [x0, x1, y0, y1] = f.extent;
  img.setAttribute("x", x0); img.setAttribute("y", -y1);
  img.setAttribute("width", x1 - x0); img.setAttribute("height", y1 - y0);
  const v = `${f.t_s}`;
  if (img.dataset.v !== v) { img.setAttribute("href", `/api/field.png?t=${encodeURIComponent(v)}`); img.dataset.v = v; }
  $("legend-max").textContent = `${fmt(f.max_density_per_km2, f.max_density_per_km2 < 10 ? 2 : 0)} max`;
}
function renderDynamic() {
  if (!S.scenario || !S.view) return;
  renderDeployments(); renderFlow(); renderDrifters(); renderUavs(); renderDetectionsMap();
}

// --- panel ----------------------------------------------------------------------------
function renderSearch() {
  const f = S.sections.field;
  const n = S.scenario && S.scenario.mission ? (S.scenario.deployments.find((d) => d.name === S.scenario.mission.deployment) || {}).n_targets : null;
  $("eta").textContent = f ? fmt(f.eta, 3) : "–";
  $("eta").dataset.value = f && f.eta !== null ? f.eta : "";
  $("expected-found").textContent = f ? `${fmt(f.expected_found, 2)}${n ? " / " + n : ""}` : "–";
  $("field-info").textContent = f ? `m field at ${clockText(f.t_s)} · D ${fmt(f.D_m2s, 2)} m²/s · ${f.captures_applied} images applied · mass out ${fmt(f.mass_out, 3)}` : "no probability field yet (GCS not running?)";
  const paused = S.sections.mission && S.sections.mission.paused;
  const st = $("search-state");
  st.textContent = paused ? "PAUSED" : "searching";
  st.className = "pill " + (paused ? "warn" : "ok");
}
function renderAlerts() {
  const ul = $("alerts");
  ul.innerHTML = S.alerts.length ? "" : '<li class="none">none</li>';
  for (const a of S.alerts) {
    const li = document.createElement("li");
    li.className = `alert ${a.level}`;
    li.dataset.kind = a.kind;
    li.textContent = a.text;
    ul.appendChild(li);
  }
}
function renderUavCards() {
  const box = $("uav-cards");
  const uavs = (S.sections.uavs || []).filter((u) => u.x !== undefined && u.x !== null);
  if (!uavs.length) { box.innerHTML = '<div class="small none">no UAV telemetry yet</div>'; return; }
  // keep the buttons' DOM stable so a click is never lost to a re-render
  for (const u of uavs) {
    let card = $(`uav-card-${u.id}`);
    if (!card) {
      card = document.createElement("div");
      card.id = `uav-card-${u.id}`;
      card.className = "uav-card";
      card.style.borderLeftColor = uavColor(u.id);
      card.innerHTML = `<div class="row"><span class="name">UAV ${u.id}</span><span class="link"></span></div>
        <div class="battery"><div></div></div><div class="info small"></div>
        <div class="buttons"><button id="send-home-${u.id}" class="danger" type="button">Send home</button></div>`;
      card.querySelector("button").addEventListener("click", () => sendAction("send_home", String(u.id)));
      const none = box.querySelector(".none");
      if (none) none.remove();
      box.appendChild(card);
    }
    const bat = u.battery_frac ?? NaN;
    card.querySelector(".battery > div").style.width = `${Math.max(0, Math.min(1, bat || 0)) * 100}%`;
    card.querySelector(".battery").classList.toggle("low", bat < 0.25);
    const link = card.querySelector(".link");
    link.className = "link pill " + (u.link_ok ? (u.link_quality < 0.5 ? "warn" : "ok") : "bad");
    link.textContent = u.link_ok ? `link ${fmt(100 * u.link_quality, 0)}%` : `LINK LOST ${fmt(u.telemetry_age_s, 0)} s`;
    card.querySelector(".info").innerHTML =
      `mode <b id="uav-mode-${u.id}">${esc(u.mode)}</b>${u.state ? " · " + esc(u.state) : ""} · cmd ${esc(u.command || "–")}<br>` +
      `battery ${fmt(100 * bat, 0)}% (${dur(u.battery_remaining_s)} left) · alt ${fmt(u.alt_m, 0)} m · ${fmt(u.speed_mps, 1)} m/s · hdg ${fmt(u.heading_deg, 0)}°<br>` +
      `search ${dur(u.search_s)} · transit ${dur(u.transit_s)} · images ${u.captures_ok || 0} ok / ${u.captures_failed || 0} failed`;
  }
}
function renderFlowInfo() {
  const f = S.sections.flow, box = $("flow-info");
  if (!f) { box.textContent = "no flow fit yet"; return; }
  const age = missionNow() - f.t_valid_s;
  const stale = age > 1.5 * S.scenario.T_u_s;
  box.innerHTML = `<span class="pill ${f.status === "ok" && !stale ? "ok" : "bad"}">${esc(f.status)}${stale ? " · stale" : ""}</span> ` +
    `valid from ${clockText(f.t_valid_s)} · age <b id="flow-age">${dur(age)}</b><br>` +
    `E<sub>d</sub> ${fmt(f.E_d_mps, 3)} m/s · validation ${fmt(f.validation_error_mps, 3)} m/s<br>` +
    `S ${fmt(f.S_m, 0)} m · D ${fmt(f.D_m2s, 2)} m²/s · ${f.n_fit} fit + ${f.n_validation} validation drifters · max ${fmt(f.max_speed_mps, 2)} m/s` +
    (f.detail ? `<br><i>${esc(f.detail)}</i>` : "");
}
function renderDetectionList() {
  // the operator decides once per object: its best view's crop, how many covering images saw it
  const ul = $("detections"), dets = S.sections.objects || [];
  $("det-count").textContent = dets.length ? `(${dets.length})` : "";
  if (!dets.length) { ul.innerHTML = '<li class="none">none yet</li>'; return; }
  const none = ul.querySelector(".none");
  if (none) none.remove();
  const want = new Set(dets.map((d) => d.id));
  for (const li of Array.from(ul.children)) if (!want.has(li.dataset.id)) li.remove();
  dets.forEach((d, i) => {
    let li = ul.querySelector(`li[data-id="${CSS.escape(d.id)}"]`);
    if (!li) {
      li = document.createElement("li");
      li.className = "detection";
      li.dataset.id = d.id;
      li.innerHTML = `<img alt="crop" loading="lazy">
        <div class="meta"><div class="what"></div><div class="small evidence"></div><div class="small where"></div><div class="decision"></div>
        <div class="buttons"><button class="confirm" type="button">Confirm</button><button class="reject" type="button">Reject</button></div></div>`;
      li.querySelector("img").addEventListener("error", (ev) => { ev.target.alt = "no image"; });
      li.querySelector(".confirm").addEventListener("click", (ev) => { ev.stopPropagation(); sendAction("confirm_detection", d.id); });
      li.querySelector(".reject").addEventListener("click", (ev) => { ev.stopPropagation(); sendAction("reject_detection", d.id); });
      li.addEventListener("click", () => selectDetection(d.id, true));
    }
    if (ul.children[i] !== li) ul.insertBefore(li, ul.children[i] || null);
    const img = li.querySelector("img"), src = `/api/thumb/${encodeURIComponent(d.best)}.jpg`;
    if (img.getAttribute("src") !== src) img.setAttribute("src", src);
    li.classList.toggle("selected", S.selectedDet === d.id);
    li.classList.toggle("suspicious", d.state === "suspicious");
    li.querySelector(".what").innerHTML = `<b>${esc(d.cls)}</b> ${esc(d.state)} · ${d.n_views} view${d.n_views === 1 ? "" : "s"} · UAV ${d.uavs.join(", ")} · ${clockText(d.t_s)}`;
    li.querySelector(".evidence").textContent = `seen in ${d.seen} of ${d.covering} covering images · P(real) ${fmt(100 * d.p_real, 0)}% · best ${fmt(100 * d.best_score, 0)}%`;
    li.querySelector(".where").textContent = d.lat !== null ? `${fmt(d.lat, 5)}° N ${fmt(d.lon, 5)}° E` : "";
    const dec = li.querySelector(".decision");
    dec.className = "decision " + (d.decision || "");
    dec.textContent = d.decision ? d.decision.toUpperCase() : "awaiting operator";
  });
}
function selectDetection(id, center) {
  S.selectedDet = id;
  const d = (S.sections.objects || []).find((x) => x.id === id);
  if (center && d && d.x !== null) { S.view.cx = d.x; S.view.cy = d.y; S.view.w = Math.min(S.view.w, 1500); applyView(); }
  renderDetectionsMap(); renderDetectionList();
}
function renderActions() {
  const ul = $("actions"), acts = S.sections.actions || [];
  ul.innerHTML = acts.length ? "" : '<li class="none">none</li>';
  for (const a of acts.slice(0, 12)) {
    const li = document.createElement("li");
    li.className = "action";
    li.dataset.id = a.action_id;
    li.dataset.state = a.state;
    const label = {ok: "acknowledged", pending: "waiting for ack", refused: "refused", no_ack: "no ack"}[a.state] || a.state;
    const tgt = a.action.includes("detection") ? a.target.split("_").slice(0, 2).join(" ") : a.target;
    li.innerHTML = `${esc(a.action.replace("_", " "))} ${esc(tgt)} → ${esc(a.owner)}: <span class="st ${a.state}">${label}</span>` +
      `${a.by ? " by " + esc(a.by) : ""}${a.detail ? ` <span class="small">(${esc(a.detail)})</span>` : ""}`;
    ul.appendChild(li);
  }
}
function renderServices() {
  const sv = S.sections.services, ul = $("services"), bus = $("bus-state");
  const ok = S.connected && sv && sv.bus_connected;
  bus.textContent = !S.connected ? "server offline" : (ok ? "bus ok" : "bus down");
  bus.className = "pill " + (ok ? "ok" : "bad");
  ul.innerHTML = "";
  for (const s of (sv && sv.list) || []) {
    const li = document.createElement("li");
    li.className = "svc";
    const st = s.alive === false ? "down" : (s.alive ? "up" : "");
    li.innerHTML = `<span class="dot ${st}"></span>${esc(s.key)} ${s.state ? "· " + esc(s.state) : ""}${s.alive === false ? " · <b>DOWN</b>" : ""}`;
    ul.appendChild(li);
  }
}
function renderClock() {
  const c = S.sections.clock;
  $("clock").textContent = clockText(missionNow());
  $("clock-scale").textContent = c ? (c.paused ? "clock paused" : `×${fmt(c.scale, c.scale < 10 ? 1 : 0)}`) : "";
  const banner = $("map-banner");
  const msg = !S.connected ? "Connection to the web server lost: reconnecting…" :
    (S.sections.services && !S.sections.services.bus_connected ? "Message bus unreachable: picture frozen" : "");
  banner.textContent = msg;
  banner.classList.toggle("hidden", !msg);
}

// --- data -----------------------------------------------------------------------------
function applyMessage(msg) {
  S.skew = 0.8 * S.skew + 0.2 * (msg.wall_s - Date.now() / 1000);
  if (msg.type === "full") {
    S.skew = msg.wall_s - Date.now() / 1000;
    S.sections = {};
    S.captures = [];
    $("layer-captures").innerHTML = "";
  }
  const sec = msg.sections || {};
  Object.assign(S.sections, sec);
  if (msg.captures) { S.captures.push(...msg.captures); renderCapturesAppend(msg.captures); }
  if (msg.alerts) { S.alerts = msg.alerts; renderAlerts(); }
  if ("uavs" in sec) { autoFit(false); renderUavs(); renderUavCards(); }
  if ("drifters" in sec) renderDrifters();
  if ("flow" in sec) { renderFlow(); renderFlowInfo(); }
  if ("field" in sec || "mission" in sec) { renderField(); renderSearch(); }
  if ("objects" in sec) { renderDetectionsMap(); renderDetectionList(); }
  if ("actions" in sec) renderActions();
  if ("services" in sec) renderServices();
  if ("clock" in sec) renderClock();
}
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  S.ws = ws;
  ws.onopen = () => { S.connected = true; renderServices(); renderClock(); };
  ws.onmessage = (ev) => { try { applyMessage(JSON.parse(ev.data)); } catch (e) { console.error("bad update", e); } };
  ws.onclose = () => { S.connected = false; renderServices(); renderClock(); setTimeout(connect, 1000); };
  ws.onerror = () => { try { ws.close(); } catch (e) { /* closing anyway */ } };
}
async function sendAction(action, target) {
  try {
    const r = await fetch("/api/action", {method: "POST", headers: {"Content-Type": "application/json"},
                                          body: JSON.stringify({action: action, target: target})});
    const body = await r.json();
    if (!body.ok) alert(`Action not sent: ${body.error}`);
  } catch (e) {
    alert(`Action not sent: ${e}`);
  }
}
async function start() {
  const r = await fetch("/api/scenario");
  S.scenario = await r.json();
  renderStatic();
  fitView();
  autoFit(true);
  setupPanZoom();
  $("btn-pause").addEventListener("click", () => sendAction("pause", ""));
  $("btn-resume").addEventListener("click", () => sendAction("resume", ""));
  const so = S.scenario.search_object;
  if (so) {
    const sel = $("leeway-category");
    for (const c of so.categories) { const o = document.createElement("option"); o.value = o.textContent = c; sel.appendChild(o); }
    sel.value = so.category;
    $("btn-category").addEventListener("click", () => sendAction("set_leeway_category", sel.value));
  }
  renderSearch();
  connect();
  setInterval(() => { renderClock(); if (S.sections.flow) renderFlowInfo(); }, 250);
}
start();
