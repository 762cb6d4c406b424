// The smartedge console: one page, plain DOM, the admin token kept in sessionStorage.
// Every data request carries `Authorization: Bearer <token>`; until /console/session accepts the
// token only the login form is shown. Pages poll the REST API once a second while they are open.
"use strict";

const API = "/api/v1";
const POLL_MS = 1000;
const TOKEN_KEY = "smartedge.admin_token";
const $ = (id) => document.getElementById(id);

class HttpError extends Error {
  constructor(status, detail) { super(`HTTP ${status}: ${detail}`); this.status = status; }
}

async function api(path, options = {}) {
  const token = sessionStorage.getItem(TOKEN_KEY) || "";
  const headers = { Authorization: `Bearer ${token}`, ...(options.body ? { "Content-Type": "application/json" } : {}) };
  const r = await fetch(path, { ...options, headers });
  if (r.status === 401 || r.status === 403) { logout("token rejected"); throw new HttpError(r.status, "not authorised"); }
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail ?? detail; } catch { /* not JSON */ }
    throw new HttpError(r.status, typeof detail === "string" ? detail : JSON.stringify(detail));
  }
  return r.status === 204 ? null : r.json();
}

function cell(row, text, className) {
  const td = row.insertCell();
  td.textContent = text;
  if (className) td.className = className;
  return td;
}
const fixed = (x, digits) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));
const pick = (obj, ...keys) => { for (const k of keys) if (obj?.[k] !== undefined && obj[k] !== null) return obj[k]; return null; };

function button(label, onClick) {
  const b = document.createElement("button");
  b.type = "button"; b.textContent = label; b.addEventListener("click", onClick);
  return b;
}

// ---- login ----------------------------------------------------------------------------------
async function checkSession() {
  const session = await api("/console/session");
  $("login").hidden = true;
  $("nav").hidden = false;
  if (session.viewer_url) {
    const link = $("viewer-link");
    link.href = session.viewer_url.replace("://127.0.0.1", `://${location.hostname}`);
    link.hidden = false;
  }
  route();
}

function logout(reason) {
  sessionStorage.removeItem(TOKEN_KEY);
  stopPolling();
  for (const page of document.querySelectorAll(".page")) page.hidden = true;
  $("nav").hidden = true;
  $("login").hidden = false;
  $("login-error").textContent = reason || "";
}

// ---- pages ----------------------------------------------------------------------------------
let timer = null;
function stopPolling() { if (timer !== null) clearInterval(timer); timer = null; }
function poll(fn) { stopPolling(); fn(); timer = setInterval(fn, POLL_MS); }

const PAGES = { sensors: refreshSensors, calibration: refreshCalibration, map: refreshMap };

function route() {
  if (!sessionStorage.getItem(TOKEN_KEY)) return;
  const name = PAGES[location.hash.slice(1)] ? location.hash.slice(1) : "sensors";
  for (const page of document.querySelectorAll(".page")) page.hidden = page.id !== name;
  poll(PAGES[name]);
}

async function refreshSensors() {
  let sensors;
  try { sensors = await api(`${API}/sensors`); } catch (e) { $("sensors-status").textContent = e.message; return; }
  const body = $("sensors-table").tBodies[0];
  body.replaceChildren();
  for (const s of sensors) {
    const row = body.insertRow();
    row.dataset.sensorId = s.sensor_id;
    row.className = s.connected ? "live" : "offline";
    cell(row, s.sensor_id);
    cell(row, s.kind);
    cell(row, s.connected ? "yes" : "no");
    cell(row, `${fixed(s.percepts_per_s, 1)} / ${fixed(s.fps_reported, 1)}`, "num fps");
    cell(row, fixed(s.latency_ms, 0), "num");
    cell(row, fixed(s.bytes_up_per_s / 1e3, 1), "num");
    cell(row, fixed(s.bytes_down_per_s / 1e3, 1), "num");
    cell(row, String(s.dropped_total), "num");
    cell(row, s.last_error || "");
  }
  $("sensors-status").textContent = `${sensors.length} sensors · updated ${new Date().toLocaleTimeString()}`;
}

// Calibration runs: the current run is polled and its residual per poll plotted.
let currentRun = null;
let residualHistory = [];

function runId(run) { return pick(run, "id", "run_id"); }

function plotResiduals() {
  const svg = $("run-plot");
  svg.replaceChildren();
  const values = residualHistory.filter((v) => Number.isFinite(v));
  if (values.length < 1) return;
  const max = Math.max(...values) || 1;
  const points = values.map((v, i) => `${(i / Math.max(1, values.length - 1)) * 396 + 2},${118 - (v / max) * 110}`);
  const line = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
  line.setAttribute("points", points.join(" "));
  line.setAttribute("fill", "none");
  line.setAttribute("stroke", "#1f77b4");
  line.setAttribute("stroke-width", "2");
  svg.append(line);
  svg.dataset.points = String(values.length);
}

function showRun(run) {
  $("run-current").hidden = false;
  $("run-id").textContent = runId(run);
  $("run-state").textContent = pick(run, "state", "status") ?? "?";
  $("run-cycles").textContent = pick(run, "cycles") ?? 0;
  $("run-hypotheses").textContent = pick(run, "hypotheses_used", "hypotheses") ?? 0;
  const residual = pick(run, "residual_px", "reprojection_error_px");
  $("run-residual").textContent = fixed(residual, 2);
  residualHistory.push(residual === null ? NaN : Number(residual));
  plotResiduals();
  const body = $("run-cameras").tBodies[0];
  body.replaceChildren();
  const cameras = pick(run, "cameras") ?? {};
  const entries = Array.isArray(cameras) ? cameras.map((c) => [c.sensor_id, c]) : Object.entries(cameras);
  for (const [sensorId, c] of entries) {
    const row = body.insertRow();
    cell(row, sensorId);
    const sigmaM = pick(c, "sigma_position_m", "position_sigma_m");
    cell(row, sigmaM === null ? "–" : fixed(sigmaM * 1e3, 1), "num");
    cell(row, fixed(pick(c, "sigma_rotation_deg", "rotation_sigma_deg"), 2), "num");
  }
}

async function refreshCalibration() {
  try {
    const runs = await api(`${API}/calibration/runs`);
    $("calibration-unavailable").hidden = true;
    const body = $("runs-table").tBodies[0];
    body.replaceChildren();
    for (const run of runs) {
      const row = body.insertRow();
      cell(row, runId(run)); cell(row, pick(run, "state", "status") ?? "?");
      cell(row, pick(run, "cycles") ?? 0, "num"); cell(row, fixed(pick(run, "residual_px", "reprojection_error_px"), 2), "num");
      row.insertCell().append(button("show", () => { currentRun = runId(run); residualHistory = []; }));
    }
    if (currentRun !== null) showRun(await api(`${API}/calibration/runs/${currentRun}`));
  } catch (e) {
    const note = $("calibration-unavailable");
    note.hidden = false;
    note.textContent = e.status === 404 ? "calibration runs are not available on this backend" : e.message;
  }
  await refreshVersions();
}

async function refreshVersions() {
  let versions;
  try { versions = await api(`${API}/calibrations`); } catch { return; }
  const body = $("versions-table").tBodies[0];
  body.replaceChildren();
  for (const v of versions) {
    const row = body.insertRow();
    cell(row, v.version, "num"); cell(row, v.source); cell(row, v.created_at);
    cell(row, fixed(v.residual_px, 2), "num"); cell(row, v.active ? "active" : "");
    const td = row.insertCell();
    if (!v.active) td.append(button("activate", () => runAction(`${API}/calibrations/${v.version}/activate`)));
  }
}

async function runAction(path, body) {
  $("run-message").textContent = "";
  try {
    const result = await api(path, { method: "POST", body: body === undefined ? undefined : JSON.stringify(body) });
    return result;
  } catch (e) {
    $("run-message").textContent = e.message;
    return null;
  }
}

function runSettings(form) {
  const data = new FormData(form);
  const settings = { auto_stop: data.get("auto_stop") === "on" };
  for (const key of ["height_min_m", "height_max_m", "duration_s"]) {
    const value = data.get(key);
    if (value !== null && value !== "") settings[key] = Number(value);
  }
  return settings;
}

// ---- map snapshots ----------------------------------------------------------------------------
async function refreshMap() {
  let snapshots;
  try {
    snapshots = await api(`${API}/map/snapshots`);
    $("map-unavailable").hidden = true;
  } catch (e) {
    $("map-unavailable").hidden = false;
    $("map-unavailable").textContent = e.status === 404 ? "map snapshots are not available on this backend" : e.message;
    return;
  }
  const body = $("snapshots-table").tBodies[0];
  body.replaceChildren();
  for (const s of snapshots) {
    const row = body.insertRow();
    const id = pick(s, "id", "snapshot_id");
    cell(row, id); cell(row, pick(s, "created_at") ?? ""); cell(row, pick(s, "voxels", "n_voxels") ?? "–", "num");
    const bytes = pick(s, "size_bytes", "bytes");
    cell(row, bytes === null ? "–" : fixed(bytes / 1e3, 1), "num");
    row.insertCell().append(button("download", () => download(`${API}/map/snapshots/${id}`, `map-snapshot-${id}`)));
  }
}

async function download(path, filename) {
  const token = sessionStorage.getItem(TOKEN_KEY) || "";
  const r = await fetch(path, { headers: { Authorization: `Bearer ${token}` } });
  if (!r.ok) { $("map-message").textContent = `download failed: HTTP ${r.status}`; return; }
  const url = URL.createObjectURL(await r.blob());
  const a = Object.assign(document.createElement("a"), { href: url, download: filename });
  a.click();
  URL.revokeObjectURL(url);
}

// ---- wiring ---------------------------------------------------------------------------------
document.addEventListener("DOMContentLoaded", () => {
  $("login-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    $("token").value = "";
    try { await checkSession(); } catch (e) { if (!(e instanceof HttpError && e.status < 500)) logout(e.message); }
  });
  $("logout").addEventListener("click", () => logout(""));
  $("run-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const run = await runAction(`${API}/calibration/runs`, runSettings(event.target));
    if (run) { currentRun = runId(run); residualHistory = []; showRun(run); }
  });
  $("run-stop").addEventListener("click", () => currentRun !== null && runAction(`${API}/calibration/runs/${currentRun}/stop`));
  $("run-apply").addEventListener("click", async () => {
    if (currentRun === null) return;
    const result = await runAction(`${API}/calibration/runs/${currentRun}/apply`);
    if (result) $("run-message").textContent = `applied as calibration version ${pick(result, "version") ?? "?"}`;
  });
  $("snapshot-save").addEventListener("click", async () => {
    try {
      const s = await api(`${API}/map/snapshots`, { method: "POST" });
      $("map-message").textContent = `saved snapshot ${pick(s, "id", "snapshot_id") ?? ""}`;
      refreshMap();
    } catch (e) { $("map-message").textContent = e.message; }
  });
  window.addEventListener("hashchange", route);
  if (sessionStorage.getItem(TOKEN_KEY)) checkSession().catch((e) => logout(e.message));
});
