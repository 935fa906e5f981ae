// The /viewer page of embodiedsplat-server: the session list, one session's map as Gaussian splats
// (Spark on three.js), live while frames stream in, recoloured by a text query's per-Gaussian scores.
//
// Server routes used (docs/service.md): GET /v1/sessions, GET /v1/sessions/{id}/splat (.splat records,
// X-Map-Revision), POST /v1/sessions/{id}/scores (uint8 per Gaussian in the records' order, same
// X-Map-Revision), POST /v1/sessions/{id}/query (top Gaussians and region boxes).

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { PackedSplats, SparkRenderer, SplatFileType, SplatMesh } from "@sparkjsdev/spark";

const KEY_STORE = "embodiedsplat.apiKey";
const POLL_MS = 1000;
const RECORD = 32; // bytes per .splat record
const BOX_COLOURS = [0xff4d4d, 0xffc24d, 0x4dff88, 0x4dc3ff, 0xc44dff];

const $ = (id) => document.getElementById(id);
const state = {
  sessions: [],
  sid: null,
  loaded: null, // {sid, revision, frames, count, mesh, packed, bytes (the .splat records), bounds}
  loading: false,
  query: null, // {body, scores: {revision, q, lo, hi}, answer}
  timings: {}, // of the last map load (ms), read by tests and bench/viewer_load.py
  loads: 0,
  errors: [],
  frames: 0, // rendered frames (tests wait on it)
};
window.viewerState = state;

// ---------------------------------------------------------------- API
class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

function apiKey() {
  return sessionStorage.getItem(KEY_STORE) || "";
}

async function api(path, { method = "GET", json, raw = false } = {}) {
  const headers = {};
  const key = apiKey();
  if (key) headers.Authorization = `Bearer ${key}`;
  if (json !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: json === undefined ? undefined : JSON.stringify(json) });
  if (r.status === 401) {
    showAuth(key ? "The server refused this API key (401 Unauthorized): enter a valid key above."
      : "This server needs an API key (401 Unauthorized): enter it above.");
    throw new ApiError(401, "unauthenticated");
  }
  if (!r.ok) {
    let detail = `${r.status} ${r.statusText}`;
    try {
      const p = await r.json();
      detail = p.detail || p.title || detail;
    } catch { /* not a problem document */ }
    throw new ApiError(r.status, detail);
  }
  showAuth(null);
  return raw ? r : r.json();
}

function showAuth(text) {
  const el = $("auth-msg");
  el.hidden = !text;
  el.textContent = text || "";
  state.authError = text || null;
}

function showMsg(id, text, info = false) {
  const el = $(id);
  el.hidden = !text;
  el.textContent = text || "";
  el.classList.toggle("info", info);
}

// ---------------------------------------------------------------- scene
const canvas = $("canvas");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
renderer.setClearColor(0x15171a, 1);
const scene = new THREE.Scene();
// onDirty: Spark asks for a frame when a sort (or a regenerated splat pipeline) finished in its worker
const spark = new SparkRenderer({ renderer, onDirty: () => invalidate() });
scene.add(spark);
const camera = new THREE.PerspectiveCamera(60, 1, 0.01, 1000);
camera.up.set(0, -1, 0); // maps are in OpenCV world axes (camera y down): keep the first frames upright
const controls = new OrbitControls(camera, canvas);
controls.enableDamping = true;
controls.listenToKeyEvents(window); // arrow keys pan
const boxes = new THREE.Group();
scene.add(boxes);

function resize() {
  const w = canvas.clientWidth || 1;
  const h = canvas.clientHeight || 1;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }
}

// Render on demand: for a while after anything changed and while Spark has a sort in flight or asks for a
// frame (it sorts in a worker and draws the sorted order frames later), then 2 frames/s, so a page left
// open costs little GPU (or CPU under SwiftShader).
const SETTLE_MS = 1500;
const IDLE_MS = 500;
let renderUntil = 0;
let lastRender = 0;
function invalidate() {
  renderUntil = performance.now() + SETTLE_MS;
}
controls.addEventListener("change", invalidate);
window.addEventListener("resize", invalidate);
renderer.setAnimationLoop(() => {
  resize();
  controls.update(); // damping: emits "change" while the view still moves
  const now = performance.now();
  // idle: a frame every IDLE_MS all the same, so Spark's own pipeline (generate, sort, swap) always settles
  if (now > renderUntil && !spark.dirty && !spark.sorting && !spark.sortDirty && now - lastRender < IDLE_MS) return;
  lastRender = now;
  renderer.render(scene, camera);
  state.frames += 1;
});

// ---------------------------------------------------------------- map
function bounds(f32, count) {
  // robust bounds: 2nd..98th percentile per axis of up to 20k sampled centres
  const step = Math.max(1, Math.floor(count / 20000));
  const axes = [[], [], []];
  for (let i = 0; i < count; i += step) {
    for (let a = 0; a < 3; a++) axes[a].push(f32[i * 8 + a]);
  }
  const lo = [], hi = [];
  for (const v of axes) {
    v.sort((x, y) => x - y);
    lo.push(v[Math.floor(0.02 * (v.length - 1))]);
    hi.push(v[Math.ceil(0.98 * (v.length - 1))]);
  }
  return { lo, hi };
}

function fitView() {
  const b = state.loaded && state.loaded.bounds;
  if (!b) return;
  const c = new THREE.Vector3((b.lo[0] + b.hi[0]) / 2, (b.lo[1] + b.hi[1]) / 2, (b.lo[2] + b.hi[2]) / 2);
  const r = Math.max(0.1, Math.hypot(b.hi[0] - b.lo[0], b.hi[1] - b.lo[1], b.hi[2] - b.lo[2]) / 2);
  controls.target.copy(c);
  camera.position.set(c.x, c.y - 0.35 * r, c.z - 1.6 * r); // behind the scene along -z, a little above
  camera.near = r / 500;
  camera.far = r * 50;
  camera.updateProjectionMatrix();
  controls.update();
}

async function loadMap(sid) {
  if (state.loading) return;
  state.loading = true;
  try {
    const t0 = performance.now();
    const r = await api(`/v1/sessions/${encodeURIComponent(sid)}/splat`, { raw: true });
    const revision = r.headers.get("X-Map-Revision");
    const bytes = new Uint8Array(await r.arrayBuffer());
    const t1 = performance.now();
    if (sid !== state.sid) return;
    const count = Math.floor(bytes.length / RECORD);
    let mesh = null, packed = null, b = state.loaded && state.loaded.bounds;
    if (count > 0) {
      packed = new PackedSplats({ fileBytes: bytes, fileType: SplatFileType.SPLAT });
      await packed.initialized;
      mesh = new SplatMesh({ packedSplats: packed });
      await mesh.initialized;
      if (!b) b = bounds(new Float32Array(bytes.buffer, 0, count * 8), count);
    }
    const t2 = performance.now();
    if (sid !== state.sid) { if (mesh) mesh.dispose(); return; }
    const old = state.loaded;
    state.loaded = { sid, revision, count, mesh, packed, bytes, bounds: b, shown: null };
    if (mesh) showMesh(state.loaded, mesh);
    dropMap(old);
    invalidate();
    if (b && !state.fitted) { fitView(); state.fitted = true; } // the first non-empty map of the session
    state.loads += 1;
    state.timings = { fetch_ms: t1 - t0, build_ms: t2 - t1, total_ms: t2 - t0, count, bytes: bytes.length };
    $("view-hint").hidden = count > 0;
    $("view-hint").textContent = count > 0 ? "" : "the map is empty: stream frames into this session";
    if (state.query) await refreshScores();
    setStatus();
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) {
      state.errors.push(String(e));
      $("status").textContent = `map: ${e.message || e}`;
    }
  } finally {
    state.loading = false;
  }
}

function setStatus() {
  const l = state.loaded;
  if (!l) return;
  const t = state.timings;
  $("status").textContent = `${l.count.toLocaleString()} Gaussians · revision ${l.revision} · ` +
    `loaded in ${t.total_ms.toFixed(0)} ms (fetch ${t.fetch_ms.toFixed(0)}, build ${t.build_ms.toFixed(0)})`;
}

// ---------------------------------------------------------------- colours
function turbo(x) {
  // Turbo colour map (polynomial fit by its author), x in [0, 1] -> [r, g, b] in 0..255
  const c = [
    [0.13572138, 4.6153926, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
    [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
    [0.1066733, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
  ];
  return c.map((k) => {
    let v = 0, p = 1;
    for (const a of k) { v += a * p; p *= x; }
    return Math.round(255 * Math.min(1, Math.max(0, v)));
  });
}
// 0.05..0.9 of Turbo: both ends of the full map are near black, which hides low and top scores alike
const TURBO = Array.from({ length: 256 }, (_, i) => turbo(0.05 + 0.85 * (i / 255)));

async function applyColours() {
  // Recolour = a new mesh built like a map load, from a copy of the map's .splat records with their
  // r, g, b bytes replaced (alpha kept); the map's own mesh stays in l.mesh for "Clear".
  const l = state.loaded;
  if (!l || !l.mesh) return;
  const s = state.query && state.query.scores;
  if (s && s.revision === l.revision && s.q.length === l.count) {
    const bytes = l.bytes.slice();
    for (let i = 0; i < l.count; i++) {
      const c = TURBO[s.q[i]];
      const o = i * RECORD + 24;
      bytes[o] = c[0];
      bytes[o + 1] = c[1];
      bytes[o + 2] = c[2];
    }
    const packed = new PackedSplats({ fileBytes: bytes, fileType: SplatFileType.SPLAT });
    await packed.initialized;
    const mesh = new SplatMesh({ packedSplats: packed });
    await mesh.initialized;
    if (state.loaded !== l || state.query === null || state.query.scores !== s) { mesh.dispose(); return; } // superseded
    showMesh(l, mesh);
    state.coloured = l.revision;
  } else {
    showMesh(l, l.mesh);
    state.coloured = null;
  }
}

function showMesh(l, mesh) {
  // l.mesh: the map's own colours; l.shown: the mesh in the scene (l.mesh or a recoloured copy)
  if (l.shown === mesh) return;
  scene.add(mesh);
  if (l.shown) {
    scene.remove(l.shown);
    if (l.shown !== l.mesh) { l.shown.packedSplats.dispose(); l.shown.dispose(); }
  }
  l.shown = mesh;
  invalidate();
}

function dropMap(l) {
  if (!l) return;
  if (l.shown) scene.remove(l.shown);
  if (l.shown && l.shown !== l.mesh) { l.shown.packedSplats.dispose(); l.shown.dispose(); }
  if (l.mesh) l.mesh.dispose();
}

async function refreshScores() {
  const q = state.query;
  const l = state.loaded;
  if (!q || !l || !l.count) return;
  const r = await api(`/v1/sessions/${encodeURIComponent(l.sid)}/scores`, { method: "POST", json: q.body, raw: true });
  const revision = r.headers.get("X-Map-Revision");
  q.scores = { revision, q: new Uint8Array(await r.arrayBuffer()),
    lo: Number(r.headers.get("X-Score-Min")), hi: Number(r.headers.get("X-Score-Max")) };
  if (revision !== l.revision) {
    // the map changed between the two requests: the next poll reloads it, then scores again
    state.stale = true;
    return;
  }
  state.stale = false;
  await applyColours();
}

function drawBoxes(answer) {
  for (const c of [...boxes.children]) { boxes.remove(c); c.geometry && c.geometry.dispose(); }
  const list = $("regions");
  list.textContent = "";
  (answer ? answer.boxes : []).forEach((b, i) => {
    const colour = BOX_COLOURS[i % BOX_COLOURS.length];
    const box = new THREE.Box3(new THREE.Vector3(...b.min), new THREE.Vector3(...b.max));
    const helper = new THREE.Box3Helper(box, colour);
    helper.material.depthTest = false;
    helper.renderOrder = 10;
    boxes.add(helper);
    boxes.add(label(`${i + 1}: ${b.score.toFixed(3)}`, colour, b.max));
    const li = document.createElement("li");
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = `#${colour.toString(16).padStart(6, "0")}`;
    li.append(sw, `score ${b.score.toFixed(3)} · ${b.count} Gaussians · centre ${b.center.map((v) => v.toFixed(2)).join(", ")}`);
    list.append(li);
  });
  invalidate();
}

function label(text, colour, at) {
  const c = document.createElement("canvas");
  c.width = 256; c.height = 48;
  const g = c.getContext("2d");
  g.font = "bold 28px system-ui, sans-serif";
  g.fillStyle = "rgba(0,0,0,0.6)";
  g.fillRect(0, 0, 8 + g.measureText(text).width + 8, 40);
  g.fillStyle = `#${colour.toString(16).padStart(6, "0")}`;
  g.fillText(text, 8, 30);
  const s = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(c), depthTest: false }));
  s.renderOrder = 11;
  s.position.set(...at);
  const r = state.loaded && state.loaded.bounds ? Math.hypot(...state.loaded.bounds.hi.map((v, i) => v - state.loaded.bounds.lo[i])) : 1;
  s.scale.set(0.08 * r, 0.015 * r, 1);
  return s;
}

async function runQuery(text) {
  if (!state.sid) { showMsg("query-msg", "select a session first"); return; }
  let body;
  const t = text.trim();
  if (!t) return;
  if (t.startsWith("[")) {
    try {
      const v = JSON.parse(t);
      if (!Array.isArray(v) || !v.every((x) => typeof x === "number")) throw new Error("not a list of numbers");
      body = { embedding: v };
    } catch (e) {
      showMsg("query-msg", `a vector must be a JSON list of numbers: ${e.message}`);
      return;
    }
  } else {
    body = { text: t };
  }
  try {
    const answer = await api(`/v1/sessions/${encodeURIComponent(state.sid)}/query`, { method: "POST", json: { ...body, top_k: 5, boxes: 5 } });
    state.query = { body, answer: answer.queries[0], scores: null };
    drawBoxes(state.query.answer);
    await refreshScores();
    const s = state.query.scores;
    showMsg("query-msg", `max score ${state.query.answer.max_score.toFixed(3)}; colours: Turbo over ${s.lo.toFixed(3)}..${s.hi.toFixed(3)}`, true);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) showMsg("query-msg", `query failed: ${e.message}`);
  }
}

function clearQuery() {
  state.query = null;
  drawBoxes(null);
  showMsg("query-msg", null);
  applyColours();
}

// ---------------------------------------------------------------- sessions
function mib(bytes) {
  return `${(bytes / 2 ** 20).toFixed(1)} MiB`;
}

function renderSessions() {
  const body = $("sessions").querySelector("tbody");
  body.textContent = "";
  for (const s of state.sessions) {
    const tr = document.createElement("tr");
    tr.dataset.sid = s.session_id;
    tr.classList.toggle("selected", s.session_id === state.sid);
    tr.title = s.session_id;
    for (const v of [s.name || s.session_id, s.frames_processed, s.num_gaussians.toLocaleString(), mib(s.memory_bytes),
      s.frames_per_s.toFixed(1)]) {
      const td = document.createElement("td");
      td.textContent = v;
      tr.append(td);
    }
    tr.addEventListener("click", () => select(s.session_id));
    body.append(tr);
  }
  $("sessions-empty").hidden = state.sessions.length > 0;
  $("sessions-empty").textContent = state.authError ? "sessions hidden until the server accepts the key" : "no session yet";
}

function select(sid) {
  if (state.sid === sid) return;
  state.sid = sid;
  dropMap(state.loaded);
  state.loaded = null;
  invalidate();
  state.fitted = false;
  clearQuery();
  renderSessions();
  history.replaceState(null, "", `#${encodeURIComponent(sid)}`);
  loadMap(sid);
}

async function poll() {
  try {
    const out = await api("/v1/sessions");
    state.sessions = out.sessions;
    renderSessions();
    if (!state.sid) {
      const want = decodeURIComponent(location.hash.slice(1));
      const pick = state.sessions.find((s) => s.session_id === want) || (state.sessions.length === 1 ? state.sessions[0] : null);
      if (pick) select(pick.session_id);
    } else if ($("live").checked && !state.loading) {
      const s = state.sessions.find((x) => x.session_id === state.sid);
      const l = state.loaded;
      if (s && (!l || state.stale || s.frames_processed !== l.frames || s.num_gaussians !== l.count)) {
        await loadMap(state.sid);
        if (state.loaded) state.loaded.frames = s.frames_processed;
      }
    }
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) {
      state.sessions = [];
      renderSessions();
    } else {
      $("status").textContent = `sessions: ${e.message || e}`;
    }
  } finally {
    setTimeout(poll, POLL_MS);
  }
}

// ---------------------------------------------------------------- controls
$("api-key").value = apiKey();
$("save-key").addEventListener("click", () => {
  const v = $("api-key").value.trim();
  if (v) sessionStorage.setItem(KEY_STORE, v);
  else sessionStorage.removeItem(KEY_STORE);
  showAuth(null);
  if (state.sid) { dropMap(state.loaded); state.loaded = null; loadMap(state.sid); }
});
$("api-key").addEventListener("keydown", (e) => { if (e.key === "Enter") $("save-key").click(); });
$("query-form").addEventListener("submit", (e) => { e.preventDefault(); runQuery($("query-text").value); });
$("query-clear").addEventListener("click", clearQuery);
$("reset-view").addEventListener("click", fitView);
$("screenshot").addEventListener("click", () => {
  renderer.render(scene, camera);
  const a = document.createElement("a");
  a.href = canvas.toDataURL("image/png");
  a.download = `embodiedsplat-${state.sid || "view"}.png`;
  a.click();
});

poll();
