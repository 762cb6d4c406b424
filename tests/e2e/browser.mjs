// Drives Debian's /usr/bin/chromium with playwright-core for the e2e tests; prints one JSON line.
//   node browser.mjs console-sensors     '{"url": "...", "token": "...", "sensors": ["cam_0", ...], "shot": "..."}'
//   node browser.mjs console-calibration '{"url": "...", "token": "...", "shot": "..."}'
//   node browser.mjs console-map         '{"url": "...", "token": "...", "name": "...", "shot": "..."}'
//   node browser.mjs viewer              '{"url": "...", "shot": "...", "settle_ms": 8000, "scene_url": "...", "token": "..."}'
//   node browser.mjs hold                '{"url": "...", "hold_ms": 20000}'   (keeps a viewer tab open)
// Exit code 0 with {"ok": true, ...} or 1 with {"ok": false, "error": "..."}; the Python tests assert.
import { chromium } from "playwright-core";

const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
  "--disable-component-update", "--disable-sync", "--no-first-run", "--use-gl=swiftshader",
  "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"];
const VIEWPORT = { width: 1280, height: 800 };

async function login(page, url, token) {
  await page.goto(url);
  // Before logging in, only the login form may be visible.
  const before = { loginVisible: await page.isVisible("#login"), sensorsVisible: await page.isVisible("#sensors"),
    rowsBefore: await page.locator("#sensors-table tbody tr").count() };
  await page.fill("#token", token);
  await page.click("#login-form button[type=submit]");
  await page.waitForSelector("#sensors", { state: "visible", timeout: 10000 });
  return before;
}

async function consoleSensors(page, { url, token, sensors, shot }) {
  const wrong = await (async () => {
    await page.goto(url);
    await page.fill("#token", "not-the-admin-token-0000");
    await page.click("#login-form button[type=submit]");
    await page.waitForFunction(() => document.querySelector("#login-error").textContent !== "", null, { timeout: 10000 });
    return { error: await page.textContent("#login-error"), sensorsVisible: await page.isVisible("#sensors") };
  })();
  const before = await login(page, url, token);
  // Wait until every expected sensor has a row with a live (non-zero) received fps.
  await page.waitForFunction((ids) => ids.every((id) => {
    const row = document.querySelector(`#sensors-table tr[data-sensor-id="${id}"]`);
    return row && parseFloat(row.querySelector("td.fps").textContent) > 0;
  }), sensors, { timeout: 30000, polling: 250 });
  const rows = await page.$$eval("#sensors-table tbody tr", (trs) => trs.map((tr) => ({
    id: tr.dataset.sensorId, cells: [...tr.cells].map((td) => td.textContent) })));
  const viewerHref = await page.getAttribute("#viewer-link", "href");
  await page.screenshot({ path: shot, fullPage: true });
  return { wrong, before, rows, viewerHref };
}

// Start a run, watch its cycles move, apply it, find the new version in the history, roll back.
async function consoleCalibration(page, { url, token, shot }) {
  await login(page, url, token);
  await page.click('a[href="#calibration"]');
  await page.waitForSelector("#run-form", { state: "visible" });
  // The form shows the backend's defaults (read from its OpenAPI schema) before anything is typed.
  await page.waitForFunction(() => document.querySelector("#run-form [name=height_min_m]").value !== "", null, { timeout: 10000 });
  const formDefaults = await page.$$eval("#run-form input[type=number]", (inputs) =>
    Object.fromEntries(inputs.map((i) => [i.name, i.value])));
  // The demo's cameras hold a calibration version already (their poses, stored at start).
  await page.waitForSelector("#versions-table tr.active", { timeout: 10000 });
  const versionsBefore = await page.$$eval("#versions-table tbody tr", (trs) => trs.map((tr) => Number(tr.dataset.version)));
  const activeBefore = await page.getAttribute("#versions-table tr.active", "data-version");
  await page.click("#run-start");
  await page.waitForSelector("#run-current", { state: "visible", timeout: 15000 });
  const first = { formDefaults, runId: await page.textContent("#run-id"), cycles: await page.textContent("#run-cycles"),
    state: await page.textContent("#run-state") };
  // Progress: the page polls once a second and plots one point per cycle it saw, so two cycles can
  // land in one poll; wait until it has seen two (at least two cycles, two points in both plots).
  await page.waitForFunction(() => Number(document.querySelector("#run-cycles").textContent) >= 2
      && Number(document.querySelector("#run-plot").dataset.points) >= 2
      && Number(document.querySelector("#sigma-plot").dataset.points) >= 2,
    null, { timeout: 120000, polling: 500 });
  const later = { cycles: await page.textContent("#run-cycles"), state: await page.textContent("#run-state"),
    residual: await page.textContent("#run-residual"),
    plotPoints: Number(await page.getAttribute("#run-plot", "data-points")),
    sigmaPoints: Number(await page.getAttribute("#sigma-plot", "data-points")),
    cameras: await page.$$eval("#run-cameras tbody tr", (trs) => trs.map((tr) => [...tr.cells].map((td) => td.textContent))) };
  await page.click("#run-apply");
  await page.waitForFunction(() => /^applied as calibration version \d+$/.test(document.querySelector("#run-message").textContent),
    null, { timeout: 20000 });
  const applied = Number((await page.textContent("#run-message")).split(" ").pop());
  await page.waitForSelector(`#versions-table tr.active[data-version="${applied}"]`, { timeout: 10000 });
  await page.waitForFunction(() => document.querySelector("#run-state").textContent === "applied", null, { timeout: 10000 });
  await page.screenshot({ path: shot, fullPage: true });
  // Roll back to the version that was active before the run.
  await page.click(`#versions-table tr[data-version="${activeBefore}"] button`);
  await page.waitForSelector(`#versions-table tr.active[data-version="${activeBefore}"]`, { timeout: 10000 });
  const versionsAfter = await page.$$eval("#versions-table tbody tr", (trs) => trs.map((tr) => Number(tr.dataset.version)));
  return { first, later, versionsBefore, activeBefore: Number(activeBefore), applied, versionsAfter,
    runsRow: await page.$$eval(`#runs-table tr[data-run-id="${first.runId}"] td`, (tds) => tds.map((td) => td.textContent)) };
}

// List snapshots, save one, download the live map as PLY.
async function consoleMap(page, { url, token, name, shot }) {
  await login(page, url, token);
  await page.click('a[href="#map"]');
  await page.waitForFunction(() => document.querySelector("#map-summary").textContent !== "", null, { timeout: 10000 });
  const rowsBefore = await page.locator("#snapshots-table tbody tr").count();
  await page.fill("#snapshot-name", name);
  await page.click("#snapshot-save");
  await page.waitForFunction((n) => document.querySelectorAll("#snapshots-table tbody tr").length === n + 1,
    rowsBefore, { timeout: 15000 });
  const message = await page.textContent("#map-message");
  const rows = await page.$$eval("#snapshots-table tbody tr", (trs) => trs.map((tr) => ({
    id: Number(tr.dataset.snapshotId), cells: [...tr.cells].map((td) => td.textContent) })));
  const [download] = await Promise.all([page.waitForEvent("download", { timeout: 15000 }), page.click("#map-download")]);
  const stream = await download.createReadStream();
  const chunks = [];
  for await (const chunk of stream) chunks.push(chunk);
  const ply = Buffer.concat(chunks);
  await page.screenshot({ path: shot, fullPage: true });
  return { summary: await page.textContent("#map-summary"), rowsBefore, message, rows,
    download: { filename: download.suggestedFilename(), bytes: ply.length, header: ply.subarray(0, 400).toString("latin1") } };
}

async function viewer(page, { url, shot, settle_ms, scene_url, token }) {
  await page.goto(url);
  await page.waitForSelector("canvas", { timeout: 20000 });
  await page.waitForTimeout(settle_ms ?? 8000);  // software WebGL: let the scene load and fade in
  await page.screenshot({ path: shot });
  // The fused scene the moment the screenshot is taken (not after the browser has closed: a person whose
  // track began in between would be looked for in a picture drawn before it existed).
  if (!scene_url) return {};
  const answer = await fetch(scene_url, { headers: token ? { Authorization: `Bearer ${token}` } : {} });
  return { scene: await answer.json() };
}

async function hold(page, { url, hold_ms }) {
  await page.goto(url);
  await page.waitForSelector("canvas", { timeout: 20000 });
  await page.waitForTimeout(hold_ms);
  return {};
}

const SCENARIOS = { "console-sensors": consoleSensors, "console-calibration": consoleCalibration, "console-map": consoleMap,
  viewer, hold };

const [name, json] = process.argv.slice(2);
const browser = await chromium.launch({ executablePath: CHROMIUM, args: ARGS });
let code = 0;
try {
  const page = await browser.newPage({ viewport: VIEWPORT });
  const consoleErrors = [];
  page.on("pageerror", (e) => consoleErrors.push(String(e)));
  const result = await SCENARIOS[name](page, JSON.parse(json));
  console.log(JSON.stringify({ ok: true, ...result, pageErrors: consoleErrors }));
} catch (e) {
  console.log(JSON.stringify({ ok: false, error: String(e) }));
  code = 1;
} finally {
  await browser.close();
}
process.exit(code);
