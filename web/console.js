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
// A table with no rows yet says so in one row across its columns.
function emptyRow(body, text) {
  const td = cell(body.insertRow(), text, "empty");
  td.colSpan = body.parentElement.tHead.rows[0].cells.length;
}
const fixed = (x, digits) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));

// Whether `body` already shows `data`; otherwise remembers it. Tables are redrawn only on change, so
// a button is not replaced under the pointer by the next poll.
function unchanged(body, data) {
  const key = JSON.stringify(data);
  if (body.dataset.shown === key) return true;
  body.dataset.shown = key;
  return false;
}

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

// ---- calibration runs ------------------------------------------------------------------------
// Bodies: api.rest.CalibrationRunState / CameraCalibrationState / CalibrationVersionInfo. The page
// polls GET /calibration/runs/{id} with the other requests (one authenticated path, nothing to
// reconnect) and keeps one point per optimisation cycle for the plots.
let currentRun = null;      // run_id shown in "run-current"
let cycleHistory = [];      // [{cycle, reprojection_px, sigma_mm: {sensor_id: mm}}]

const PLOT_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

// One polyline per series (name → values, NaN for gaps), all on one y scale from 0 to the max.
function plotSeries(svg, series) {
  svg.replaceChildren();
  const all = Object.values(series).flat().filter(Number.isFinite);
  svg.dataset.points = String(Math.max(0, ...Object.values(series).map((v) => v.filter(Number.isFinite).length)));
  if (!all.length) return;
  const max = Math.max(...all) || 1;
  Object.entries(series).forEach(([name, values], k) => {
    const points = values.map((v, i) => [i, v]).filter(([, v]) => Number.isFinite(v))
      .map(([i, v]) => `${(i / Math.max(1, values.length - 1)) * 396 + 2},${118 - (v / max) * 104}`);
    const line = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
    line.setAttribute("points", points.join(" "));
    line.setAttribute("fill", "none");
    line.setAttribute("stroke", PLOT_COLOURS[k % PLOT_COLOURS.length]);
    line.setAttribute("stroke-width", "2");
    const title = document.createElementNS("http://www.w3.org/2000/svg", "title");
    title.textContent = name;
    line.append(title);
    svg.append(line);
  });
  const label = document.createElementNS("http://www.w3.org/2000/svg", "text");
  label.setAttribute("x", "4"); label.setAttribute("y", "12"); label.setAttribute("font-size", "10");
  label.textContent = `max ${max.toFixed(1)}`;
  svg.append(label);
}

function recordCycle(run) {
  const last = cycleHistory[cycleHistory.length - 1];
  if (run.cycles === 0 || (last && last.cycle === run.cycles)) return;
  const sigma = Object.fromEntries(run.cameras.filter((c) => c.constrained).map((c) => [c.sensor_id, c.sigma_position_m * 1e3]));
  cycleHistory.push({ cycle: run.cycles, reprojection_px: run.reprojection_px ?? NaN, sigma_mm: sigma });
}

function showRun(run) {
  $("run-current").hidden = false;
  $("run-id").textContent = run.run_id;
  const solving = run.solving_s == null ? "" : ` · bundle adjustment ${fixed(run.solving_s, 0)} s`;
  $("run-state").textContent = run.status + solving + (run.error ? ` (${run.error})` : "");
  $("run-cycles").textContent = run.cycles;
  $("run-framesets").textContent = `${run.framesets_used} / ${run.framesets_seen}`;
  $("run-hypotheses").textContent = run.hypotheses_used;
  $("run-elapsed").textContent = fixed(run.elapsed_s, 0);
  $("run-residual").textContent = fixed(run.reprojection_px, 2);
  $("run-stop").disabled = run.status !== "running";
  $("run-apply").disabled = run.status === "applied" || run.status === "failed" || run.cycles === 0;
  recordCycle(run);
  plotSeries($("run-plot"), { reprojection: cycleHistory.map((p) => p.reprojection_px) });
  const cameraIds = run.cameras.map((c) => c.sensor_id);
  plotSeries($("sigma-plot"), Object.fromEntries(cameraIds.map((id) => [id, cycleHistory.map((p) => p.sigma_mm[id] ?? NaN)])));
  const body = $("run-cameras").tBodies[0];
  if (unchanged(body, run.cameras)) return;
  body.replaceChildren();
  for (const c of run.cameras) {
    const row = body.insertRow();
    row.dataset.sensorId = c.sensor_id;
    row.style.color = PLOT_COLOURS[cameraIds.indexOf(c.sensor_id) % PLOT_COLOURS.length];
    cell(row, c.sensor_id);
    cell(row, c.constrained ? "yes" : "no");
    cell(row, fixed(c.sigma_position_m * 1e3, 1), "num");
    cell(row, fixed(c.sigma_rotation_deg, 2), "num");
    cell(row, String(c.observations), "num");
    cell(row, c.solve_observations == null ? "–" : String(c.solve_observations), "num");
    cell(row, c.image_coverage == null ? "–" : `${Math.round(c.image_coverage * 100)} %`, "num");
    // A camera whose guess was too far off for association was placed by resection: say so.
    const placed = c.resections ? `placed by resection ${c.resections}×` : "";
    cell(row, [c.reason, placed, c.advice].filter(Boolean).join("; "));
  }
}

function selectRun(id) { currentRun = id; cycleHistory = []; }

function renderRuns(runs) {
  const body = $("runs-table").tBodies[0];
  if (unchanged(body, runs.map((r) => [r.run_id, r.status, r.cycles, r.reprojection_px, r.applied_version]))) return;
  body.replaceChildren();
  if (!runs.length) emptyRow(body, "no runs yet");
  for (const run of runs) {
    const row = body.insertRow();
    row.dataset.runId = run.run_id;
    cell(row, run.run_id, "num"); cell(row, run.status); cell(row, run.cycles, "num");
    cell(row, fixed(run.reprojection_px, 2), "num"); cell(row, run.applied_version ?? "", "num");
    row.insertCell().append(button("show", () => { selectRun(run.run_id); showRun(run); }));
  }
}

async function refreshCalibration() {
  try {
    const runs = await api(`${API}/calibration/runs`);
    $("calibration-unavailable").hidden = true;
    renderRuns(runs);
    if (currentRun === null && runs.length) selectRun(runs[runs.length - 1].run_id);
    if (currentRun !== null) showRun(await api(`${API}/calibration/runs/${currentRun}`));
  } catch (e) {
    const note = $("calibration-unavailable");
    note.hidden = false;
    note.textContent = e.status === 404 ? "calibration runs are not available on this backend" : e.message;
  }
  await refreshVersions();
}

// Rolling back is activating an earlier version: the history is every version ever stored.
async function refreshVersions() {
  let versions;
  try { versions = await api(`${API}/calibrations`); } catch { return; }
  const body = $("versions-table").tBodies[0];
  if (unchanged(body, versions.map((v) => [v.version, v.active]))) return;
  body.replaceChildren();
  if (!versions.length) emptyRow(body, "none stored yet: the cameras use their registered poses");
  for (const v of [...versions].reverse()) {
    const row = body.insertRow();
    row.dataset.version = v.version;
    row.className = v.active ? "active" : "";
    cell(row, v.version, "num"); cell(row, v.source); cell(row, new Date(v.created_at).toLocaleString());
    cell(row, fixed(v.residual_px, 2), "num"); cell(row, v.active ? "active" : ""); cell(row, v.note || "");
    const td = row.insertCell();
    if (!v.active) {
      td.append(button("roll back to this", async () => {
        const info = await runAction(`${API}/calibrations/${v.version}/activate`);
        if (info) { $("run-message").textContent = `version ${info.version} is active`; refreshVersions(); }
      }));
    }
  }
}

async function runAction(path, body) {
  $("run-message").textContent = "";
  try {
    return await api(path, { method: "POST", body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) {
    $("run-message").textContent = e.message;
    return null;
  }
}

// api.rest.CalibrationRunCreate; empty fields are left to the backend's defaults.
// The form shows those defaults as the backend's OpenAPI schema states them (the contract, not a copy
// here); if the schema cannot be read the fields stay empty and the backend still applies them.
async function showRunDefaults(form) {
  let properties;
  try {
    const r = await fetch("/openapi.json");
    if (!r.ok) return;
    properties = (await r.json()).components?.schemas?.CalibrationRunCreate?.properties ?? {};
  } catch { return; }
  for (const input of form.querySelectorAll("input[type=number]")) {
    const value = properties[input.name]?.default;
    if (typeof value === "number" && input.value === "") input.value = String(value);
  }
}

function runSettings(form) {
  const data = new FormData(form);
  const settings = { auto_stop: data.get("auto_stop") === "on" };
  for (const key of ["height_min_m", "height_max_m", "duration_s"]) {
    const value = data.get(key);
    if (value !== null && value !== "") settings[key] = Number(value);
  }
  const reference = String(data.get("reference_camera") || "").trim();
  if (reference) settings.reference_camera = reference;
  return settings;
}

// ---- map ------------------------------------------------------------------------------------
// api.rest.MapInfo and MapSnapshotInfo. "download" on the page exports the live map as PLY; each
// snapshot row downloads that stored snapshot as PLY.
async function refreshMap() {
  let info, snapshots;
  try {
    [info, snapshots] = await Promise.all([api(`${API}/map`), api(`${API}/map/snapshots`)]);
    $("map-unavailable").hidden = true;
  } catch (e) {
    $("map-unavailable").hidden = false;
    $("map-unavailable").textContent = e.status === 404 ? "the map is not available on this backend" : e.message;
    return;
  }
  $("map-summary").textContent = `live map: ${info.occupied} occupied of ${info.voxels} voxels` +
    ` (${(info.voxel_m * 100).toFixed(0)} cm) · ${info.clouds_integrated} clouds integrated, ${info.clouds_dropped} dropped`;
  const body = $("snapshots-table").tBodies[0];
  if (unchanged(body, snapshots)) return;
  body.replaceChildren();
  for (const s of snapshots) {
    const row = body.insertRow();
    row.dataset.snapshotId = s.id;
    cell(row, s.id, "num"); cell(row, s.name); cell(row, new Date(s.created_at).toLocaleString());
    cell(row, s.meta.voxels ?? "–", "num"); cell(row, s.meta.occupied ?? "–", "num");
    cell(row, typeof s.meta.bytes === "number" ? fixed(s.meta.bytes / 1e3, 1) : "–", "num");
    row.insertCell().append(button("download", () =>
      download(`${API}/map/snapshots/${s.id}/voxels.ply`, `smartedge-map-snapshot-${s.id}.ply`)),
    button("restore into the live map", async () => {
      try {
        const restored = await api(`${API}/map/snapshots/${s.id}/restore`, { method: "POST" });
        $("map-message").textContent = `restored snapshot ${s.id}: ${restored.occupied} occupied voxels`;
      } catch (e) { $("map-message").textContent = e.message; }
    }));
  }
}

async function download(path, filename) {
  const token = sessionStorage.getItem(TOKEN_KEY) || "";
  const r = await fetch(path, { headers: { Authorization: `Bearer ${token}` } });
  if (!r.ok) { $("map-message").textContent = `download failed: HTTP ${r.status}`; return; }
  const url = URL.createObjectURL(await r.blob());
  const a = Object.assign(document.createElement("a"), { href: url, download: filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);  // after the browser has taken the blob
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
  showRunDefaults($("run-form"));
  $("run-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const run = await runAction(`${API}/calibration/runs`, runSettings(event.target));
    if (run) { selectRun(run.run_id); showRun(run); }
  });
  $("run-stop").addEventListener("click", () => currentRun !== null && runAction(`${API}/calibration/runs/${currentRun}/stop`));
  $("run-apply").addEventListener("click", async () => {
    if (currentRun === null) return;
    const info = await runAction(`${API}/calibration/runs/${currentRun}/apply`);
    if (info) { $("run-message").textContent = `applied as calibration version ${info.version}`; refreshVersions(); }
  });
  $("snapshot-save").addEventListener("click", async () => {
    try {
      const name = $("snapshot-name").value.trim() || "console";
      const s = await api(`${API}/map/snapshots`, { method: "POST", body: JSON.stringify({ name }) });
      $("map-message").textContent = `saved snapshot ${s.id}`;
      refreshMap();
    } catch (e) { $("map-message").textContent = e.message; }
  });
  $("map-download").addEventListener("click", () =>
    download(`${API}/map/voxels?format=ply`, `smartedge-map-${new Date().toISOString().replace(/[:.]/g, "")}.ply`));
  window.addEventListener("hashchange", route);
  if (sessionStorage.getItem(TOKEN_KEY)) checkSession().catch((e) => logout(e.message));
});
