// The /viewer page of embodiedsplat-server: the session list, one session's map as Gaussian splats
// (Spark on three.js), live while frames stream in, recoloured by a text query's per-Gaussian scores.
//
// Server routes used (docs/service.md): GET /v1/sessions, GET /v1/sessions/{id}/splat/updates?since=REV
// (16-byte records in Spark's packed layout, centres as float16 offsets from X-Origin, in the map's own
// order: the whole map, or only those new / changed since the page's revision; the page hands them to
// Spark as they are), POST /v1/sessions/{id}/scores?order=store (uint8 per Gaussian, same order and
// X-Map-Revision), POST /v1/sessions/{id}/query (region boxes), POST /v1/sessions/{id}/segment (class list
// mode), POST /v1/sessions/{id}/classes_of (a clicked splat's top classes), GET /v1/sessions/{id}/keyframes
// (camera frustums, "last keyframe" view).

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { PackedSplats, SparkRenderer, SplatFileType, SplatMesh, utils as sparkUtils } from "@sparkjsdev/spark";

const KEY_STORE = "embodiedsplat.apiKey";
const POLL_MS = 1000;
const WORDS = 4; // uint32 per packed record (16 bytes)
const BOX_COLOURS = [0xff4d4d, 0xffc24d, 0x4dff88, 0x4dc3ff, 0xc44dff];
// class list mode: one colour per class (Tableau-like, distinct on the dark background), grey = unlabelled
const CLASS_COLOURS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
  [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207], [255, 187, 120], [152, 223, 138],
  [255, 152, 150], [197, 176, 213], [196, 156, 148], [247, 182, 210], [219, 219, 141], [158, 218, 229]];
const UNLABELLED = [90, 90, 90];
const MAX_CLASSES = 64;

const MODULE_MS = performance.now(); // when this script began to run, since navigation began
const $ = (id) => document.getElementById(id);
const state = {
  sessions: [],
  sid: null,
  loaded: null, // {sid, revision, frames, count, mesh, packed, words (packed records, store order), origin, bounds}
  loading: false,
  query: null, // {body, scores: {revision, q, lo, hi}, answer, threshold} or {classes, labels, revision}
  lastUpdate: null, // {kind: "full" | "delta", bytes (of the response), changed, crc_ok}
  keyframes: [], // cameras from .../keyframes
  current: null, // the stream's current camera (.../keyframes "current")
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

// The session of the URL's #fragment: its map's fetch starts now, before the renderer is set up (the
// server encodes and sends the map while the page builds its WebGL context and Spark)
const WANTED = decodeURIComponent(location.hash.slice(1));
let prefetch = null;
if (WANTED) {
  prefetch = { sid: WANTED, t0: performance.now(),
    response: api(`/v1/sessions/${encodeURIComponent(WANTED)}/splat/updates`, { raw: true }) };
  prefetch.response.catch(() => {}); // loadMap reports its failure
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
// float16 -> float32 of every 16-bit pattern (the records' centres)
let HALF = null;
function halfTable() {
  if (HALF) return HALF;
  HALF = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const e = (h >> 10) & 31, f = h & 1023;
    const v = e === 0 ? f * 2 ** -24 : e === 31 ? (f ? NaN : Infinity) : (1 + f / 1024) * 2 ** (e - 15);
    HALF[h] = h & 0x8000 ? -v : v;
  }
  return HALF;
}

// the world centre of record i (its float16 offset + the map's origin) into out[0..2]
function centre(l, i, out) {
  const H = halfTable(), w = l.words, o = l.origin;
  out[0] = H[w[WORDS * i + 1] & 0xffff] + o[0];
  out[1] = H[w[WORDS * i + 1] >>> 16] + o[1];
  out[2] = H[w[WORDS * i + 2] & 0xffff] + o[2];
  return out;
}

function bounds(l) {
  // robust bounds: 2nd..98th percentile per axis of up to 20k sampled centres
  const count = l.count;
  const step = Math.max(1, Math.floor(count / 20000));
  const axes = [[], [], []];
  const c = [0, 0, 0];
  for (let i = 0; i < count; i += step) {
    centre(l, i, c);
    for (let a = 0; a < 3; a++) axes[a].push(c[a]);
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

// CRC-32 (IEEE, as Python's zlib.crc32): the server's revision ends with the CRC of its records, so after a
// delta the page checks that its patched records are byte for byte the server's map
const CRC_TABLE = (() => {
  const t = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    t[n] = c >>> 0;
  }
  return t;
})();
function crc32(bytes) {
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i++) c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return ((c ^ 0xffffffff) >>> 0).toString(16).padStart(8, "0");
}

function packedCapacity(count) {
  return sparkUtils.computeMaxSplats(Math.max(1, count));
}

// A SplatMesh of `count` packed records (centres relative to `origin`: the mesh sits at the origin)
async function meshOf(packedArray, count, origin) {
  const packed = new PackedSplats({ packedArray, numSplats: count });
  await packed.initialized;
  const mesh = new SplatMesh({ packedSplats: packed });
  await mesh.initialized;
  mesh.position.set(origin[0], origin[1], origin[2]);
  mesh.updateMatrixWorld(true);
  return { packed, mesh };
}

// The whole map: its records copied into an array of Spark's capacity for `count` splats
function wholeMap(body, count) {
  if (body.length !== WORDS * 4 * count) throw new Error(`a map of ${body.length} bytes for ${count} records`);
  const words = new Uint32Array(packedCapacity(count) * WORDS);
  words.set(new Uint32Array(body.buffer, body.byteOffset, WORDS * count));
  return words;
}

// A delta (docs/service.md): uint32 n, n uint32 record indices ascending, n records; the map holds `count`.
function applyDelta(old, body, count) {
  const n = new DataView(body.buffer, body.byteOffset, 4).getUint32(0, true);
  if (body.length !== 4 + 20 * n) throw new Error(`a delta of ${body.length} bytes for ${n} records`);
  const idx = new Uint32Array(body.buffer.slice(body.byteOffset + 4, body.byteOffset + 4 + 4 * n));
  const recs = new Uint32Array(body.buffer.slice(body.byteOffset + 4 + 4 * n));
  const words = new Uint32Array(packedCapacity(count) * WORDS);
  words.set(old.words.subarray(0, WORDS * Math.min(old.count, count)));
  for (let k = 0; k < n; k++) {
    if (idx[k] >= count) throw new Error(`a delta record index ${idx[k]} past the map's ${count}`);
    words.set(recs.subarray(WORDS * k, WORDS * (k + 1)), WORDS * idx[k]);
  }
  return { words, changed: n };
}

async function loadMap(sid) {
  if (state.loading) return;
  state.loading = true;
  try {
    let t0 = performance.now();
    const base = state.loaded && state.loaded.sid === sid && state.loaded.revision ? state.loaded : null;
    const since = base ? `?since=${encodeURIComponent(base.revision)}` : "";
    let r;
    if (!base && prefetch && prefetch.sid === sid) { // the fetch the page started at once
      t0 = prefetch.t0;
      const p = prefetch.response;
      prefetch = null;
      r = await p;
    } else {
      r = await api(`/v1/sessions/${encodeURIComponent(sid)}/splat/updates${since}`, { raw: true });
    }
    const revision = r.headers.get("X-Map-Revision");
    const kind = r.headers.get("X-Update");
    const count = Number(r.headers.get("X-Num-Gaussians"));
    const origin = (r.headers.get("X-Origin") || "0,0,0").split(",").map(Number);
    if (origin.length !== 3 || !origin.every(Number.isFinite)) throw new Error(`X-Origin ${r.headers.get("X-Origin")}`);
    const body = new Uint8Array(await r.arrayBuffer());
    const t1 = performance.now();
    if (sid !== state.sid) return;
    let words, mesh = null, packed = null, changed = count, crcOk = null;
    const delta = kind === "delta" && base && r.headers.get("X-Base-Revision") === base.revision &&
      origin.every((v, a) => v === base.origin[a]);
    if (delta) {
      const d = applyDelta(base, body, count);
      words = d.words;
      changed = d.changed;
      crcOk = crc32(new Uint8Array(words.buffer, 0, 4 * WORDS * count)) === revision.split("-").pop();
      if (!crcOk) { // never expected: fall back to the whole map
        state.errors.push(`delta to ${revision} did not reproduce the map: reloading it whole`);
        state.loaded.revision = null;
        state.stale = true;
        return;
      }
    } else if (kind === "delta") { // a delta the page cannot apply (never expected): ask for the whole map
      if (state.loaded) state.loaded.revision = null;
      state.stale = true;
      return;
    } else {
      words = wholeMap(body, count);
    }
    if (count > 0) ({ packed, mesh } = await meshOf(words, count, origin));
    const old = state.loaded;
    const next = { sid, revision, count, mesh, packed, words, origin, bounds: null, shown: null, frames: old ? old.frames : 0 };
    next.bounds = old && old.sid === sid && old.bounds ? old.bounds : count > 0 ? bounds(next) : null;
    const b = next.bounds;
    const t2 = performance.now();
    if (sid !== state.sid) { if (mesh) mesh.dispose(); return; }
    state.loaded = next;
    if (mesh) showMesh(state.loaded, mesh);
    dropMap(old);
    invalidate();
    if (b && !state.fitted) { fitView(); state.fitted = true; } // the first non-empty map of the session
    state.loads += 1;
    state.lastUpdate = { kind: delta ? "delta" : "full", bytes: body.length, changed, crc_ok: crcOk };
    // start_ms / done_ms: since the page's navigation began (performance.now's origin)
    state.timings = { fetch_ms: t1 - t0, build_ms: t2 - t1, total_ms: t2 - t0, count, bytes: body.length,
      start_ms: t0, done_ms: t2, module_ms: MODULE_MS };
    $("view-hint").hidden = count > 0;
    $("view-hint").textContent = count > 0 ? "" : "the map is empty: stream frames into this session";
    state.stale = false; // this map is the server's; colouring it may find the map changed again
    if (state.query) await refreshColours();
    setStatus();
    loadKeyframes(sid);
  } catch (e) {
    if (e instanceof ApiError && e.status === 404 && sid === state.sid && !state.loaded) {
      // the session of the URL's #fragment is not (or no longer) there: back to the list
      state.sid = null;
      history.replaceState(null, "", location.pathname);
      $("status").textContent = `no session ${sid}: pick one in the list`;
    } else if (!(e instanceof ApiError && e.status === 401)) {
      state.errors.push(String(e));
      $("status").textContent = `map: ${e.message || e}`;
    }
  } finally {
    state.loading = false;
  }
}

// Spark's own reader of a .splat file (32-byte records) at a server path: fetch, parse, mesh; timings (ms)
// and, with `words`, the splats as Spark packed them (then centres are absolute: origin 0)
async function loadSplatFile(path, { words = false } = {}) {
  const t0 = performance.now();
  const r = await api(path, { raw: true });
  const bytes = new Uint8Array(await r.arrayBuffer());
  const t1 = performance.now();
  const packed = new PackedSplats({ fileBytes: bytes, fileType: SplatFileType.SPLAT });
  await packed.initialized;
  const mesh = new SplatMesh({ packedSplats: packed });
  await mesh.initialized;
  const t2 = performance.now();
  const out = { fetch_ms: t1 - t0, build_ms: t2 - t1, total_ms: t2 - t0, count: packed.numSplats, bytes: bytes.length };
  if (words) out.words = Array.from(packed.packedArray.subarray(0, WORDS * packed.numSplats));
  mesh.dispose();
  packed.dispose();
  return out;
}

function setStatus() {
  const l = state.loaded;
  if (!l) return;
  const t = state.timings;
  const u = state.lastUpdate;
  $("status").textContent = `${l.count.toLocaleString()} Gaussians · revision ${l.revision} · ` +
    `${u.kind === "delta" ? `update of ${u.changed.toLocaleString()}` : "map"} (${(u.bytes / 2 ** 20).toFixed(1)} MiB) ` +
    `in ${t.total_ms.toFixed(0)} ms (fetch ${t.fetch_ms.toFixed(0)}, build ${t.build_ms.toFixed(0)})`;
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

// The colour of each splat under the current query (null: the map's own colours). Scores: Turbo over
// [threshold, hi] for the Gaussians scoring at least the threshold (over [lo, hi] when there is none), the
// others grey (their own brightness, dimmed): with a threshold an absent class lights nothing up.
function queryColours(l) {
  const q = state.query;
  if (!q || q.revision !== l.revision) return null;
  const out = new Uint8Array(l.count * 3);
  if (q.labels) {
    for (let i = 0; i < l.count; i++) {
      const c = q.labels[i] < 0 ? UNLABELLED : CLASS_COLOURS[q.labels[i] % CLASS_COLOURS.length];
      out.set(c, 3 * i);
    }
    return out;
  }
  const s = q.scores;
  if (!s || s.q.length !== l.count) return null;
  const t = q.threshold;
  // the threshold as a quantised score: q >= qt <=> score >= threshold (within the 8-bit step)
  const span = s.hi - s.lo;
  const qt = t === null ? 0 : span > 0 ? Math.ceil((255 * (t - s.lo)) / span - 1e-9) : (s.lo >= t ? 0 : 256);
  for (let i = 0; i < l.count; i++) {
    const v = s.q[i];
    if (v >= qt && qt <= 255) {
      const x = qt >= 255 ? 255 : Math.round((255 * (v - qt)) / (255 - qt));
      out.set(TURBO[x], 3 * i);
    } else {
      const c = l.words[WORDS * i]; // r | g << 8 | b << 16 | alpha << 24
      const g = Math.round(0.35 * (0.3 * (c & 255) + 0.59 * ((c >>> 8) & 255) + 0.11 * ((c >>> 16) & 255)));
      out[3 * i] = out[3 * i + 1] = out[3 * i + 2] = g;
    }
  }
  return out;
}

async function applyColours() {
  // Recolour = a new mesh from a copy of the map's packed splats with their r, g, b bytes replaced (alpha,
  // shape kept); the map's own mesh stays in l.mesh for "Clear".
  const l = state.loaded;
  if (!l || !l.mesh) return;
  const q = state.query;
  const colours = queryColours(l);
  if (colours) {
    const words = l.words.slice();
    for (let i = 0; i < l.count; i++) {
      words[4 * i] = (words[4 * i] & 0xff000000) | colours[3 * i] | (colours[3 * i + 1] << 8) | (colours[3 * i + 2] << 16);
    }
    const { mesh } = await meshOf(words, l.count, l.origin);
    if (state.loaded !== l || state.query !== q) { mesh.packedSplats.dispose(); mesh.dispose(); return; } // superseded
    showMesh(l, mesh);
    state.coloured = l.revision;
  } else {
    showMesh(l, l.mesh);
    state.coloured = null;
  }
  state.colouredFor = q; // the query (or null) whose colours the scene shows (tests wait on it)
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

async function refreshColours() {
  const q = state.query;
  const l = state.loaded;
  if (!q || !l || !l.count) return;
  const path = `/v1/sessions/${encodeURIComponent(l.sid)}`;
  let revision;
  if (q.classes) {
    const out = await api(`${path}/segment`, { method: "POST", json: { ...q.classBody, labels: true } });
    if (state.query !== q) return;
    q.labels = Int32Array.from(out.labels);
    q.confidence = Float32Array.from(out.confidence);
    q.counts = out.counts;
    // segment answers in the map's order; its Gaussian count tells whether it is the map the page has
    revision = out.num_gaussians === l.count && q.labels.length === l.count ? l.revision : null;
    drawLegend(q);
  } else {
    const r = await api(`${path}/scores?order=store`, { method: "POST", json: q.body, raw: true });
    if (state.query !== q) return;
    revision = r.headers.get("X-Map-Revision");
    q.scores = { revision, q: new Uint8Array(await r.arrayBuffer()),
      lo: Number(r.headers.get("X-Score-Min")), hi: Number(r.headers.get("X-Score-Max")) };
  }
  if (revision !== l.revision) {
    // the map changed between the two requests: the next poll updates it, then colours again
    state.stale = true;
    return;
  }
  q.revision = revision;
  state.stale = false;
  await applyColours();
}

function drawLegend(q) {
  const list = $("legend");
  list.textContent = "";
  if (!q || !q.classes) return;
  q.classes.forEach((name, i) => {
    const li = document.createElement("li");
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = `rgb(${CLASS_COLOURS[i % CLASS_COLOURS.length].join(",")})`;
    li.append(sw, `${name} · ${(q.counts[name] || 0).toLocaleString()} Gaussians`);
    list.append(li);
  });
}

function drawBoxes(answer) {
  for (const c of [...boxes.children]) { boxes.remove(c); c.geometry && c.geometry.dispose(); }
  const list = $("regions");
  list.textContent = "";
  // with a min score, only the regions that reach it (the others would box what the page shows grey)
  const th = state.query && state.query.threshold !== undefined ? state.query.threshold : null;
  (answer ? answer.boxes.filter((b) => th === null || b.score >= th) : []).forEach((b, i) => {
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

function readThreshold() {
  const v = $("query-threshold").value.trim();
  if (!v) return null;
  const t = Number(v);
  return Number.isFinite(t) ? t : null;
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
    state.query = { body, answer: answer.queries[0], scores: null, threshold: readThreshold() };
    drawLegend(null);
    drawBoxes(state.query.answer);
    await refreshColours();
    const s = state.query.scores;
    const th = state.query.threshold;
    const max = state.query.answer.max_score;
    showMsg("query-msg", th !== null && max < th ? `no Gaussian scores ${th} or more (max score ${max.toFixed(3)}): all grey`
      : `max score ${max.toFixed(3)}; colours: Turbo over ` +
      (th === null ? `${s.lo.toFixed(3)}..${s.hi.toFixed(3)}` : `${th}..${s.hi.toFixed(3)}, grey below ${th}`), true);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) showMsg("query-msg", `query failed: ${e.message}`);
  }
}

// Class list mode: classes as texts ("chair, table") or a JSON list of vectors ([[..], [..]]); each Gaussian
// coloured by its `segment` label, with a legend.
// The class list of the classes field: {classBody (of segment / classes_of), classes (names)}, null when
// empty; throws on a malformed vector list
function parseClasses(text) {
  const t = text.trim();
  if (!t) return null;
  if (t.startsWith("[")) {
    const v = JSON.parse(t);
    if (!Array.isArray(v) || !v.length || !v.every((r) => Array.isArray(r) && r.every((x) => typeof x === "number"))) {
      throw new Error("not a list of lists of numbers");
    }
    const classBody = { embeddings: v.slice(0, MAX_CLASSES) };
    return { classBody, classes: classBody.embeddings.map((_, i) => String(i)) };
  }
  const classes = t.split(",").map((x) => x.trim()).filter((x) => x).slice(0, MAX_CLASSES);
  return classes.length ? { classBody: { classes }, classes } : null;
}

async function runClasses(text) {
  if (!state.sid) { showMsg("query-msg", "select a session first"); return; }
  let parsed;
  try {
    parsed = parseClasses(text);
  } catch (e) {
    showMsg("query-msg", `class vectors must be a JSON list of lists of numbers: ${e.message}`);
    return;
  }
  if (!parsed) return;
  const { classBody, classes } = parsed;
  state.query = { classes, classBody, labels: null, counts: {} };
  drawBoxes(null);
  try {
    await refreshColours();
    showMsg("query-msg", `${classes.length} classes: colours by segment label (grey: unlabelled)`, true);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) showMsg("query-msg", `segment failed: ${e.message}`);
  }
}

function clearQuery() {
  state.query = null;
  drawBoxes(null);
  drawLegend(null);
  showMsg("query-msg", null);
  applyColours();
}

// ---------------------------------------------------------------- cameras
// Poses are camera-to-world in OpenCV axes (x right, y down, z forward); a three.js camera looks along -z
// with y up: its world matrix is the pose times diag(1, -1, -1).
const CV_TO_GL = new THREE.Matrix4().makeScale(1, -1, -1);

function poseMatrix(pose) {
  // pose: [4][4] rows or 16 numbers row-major
  const flat = Array.isArray(pose[0]) ? pose.flat() : pose;
  if (flat.length !== 16 || !flat.every(Number.isFinite)) throw new Error("a pose is 16 finite numbers (4 x 4, row-major)");
  return new THREE.Matrix4().fromArray(flat).transpose(); // fromArray reads column-major
}

// The view from a camera pose: the page's camera at that pose, vertical field of view `fovY` degrees (or
// of the pinhole fy over an image of `height` rows); orbiting continues about a point ahead of it.
function setCamera(pose, { fovY = null, fy = null, height = null, distance = null } = {}) {
  const m = poseMatrix(pose).multiply(CV_TO_GL);
  const pos = new THREE.Vector3(), quat = new THREE.Quaternion(), scl = new THREE.Vector3();
  m.decompose(pos, quat, scl);
  camera.position.copy(pos);
  camera.quaternion.copy(quat);
  camera.up.set(0, 1, 0).applyQuaternion(quat); // the camera's own up: orbit and lookAt keep its roll
  controls._quat.setFromUnitVectors(camera.up, new THREE.Vector3(0, 1, 0)); // OrbitControls caches it
  controls._quatInverse.copy(controls._quat).invert();
  if (fovY === null && fy && height) fovY = (2 * Math.atan(height / 2 / fy) * 180) / Math.PI;
  if (fovY !== null) camera.fov = fovY;
  const b = state.loaded && state.loaded.bounds;
  const r = b ? Math.hypot(b.hi[0] - b.lo[0], b.hi[1] - b.lo[1], b.hi[2] - b.lo[2]) / 2 : 1;
  const ahead = distance || Math.max(0.5, 0.5 * r);
  camera.near = Math.max(0.005, r / 500);
  camera.far = Math.max(50, r * 50);
  camera.updateProjectionMatrix();
  controls.target.copy(new THREE.Vector3(0, 0, -ahead).applyQuaternion(quat).add(pos));
  camera.updateMatrixWorld();
  invalidate();
}

const frustums = new THREE.Group();
scene.add(frustums);

function frustumLines(cam, colour, size) {
  // the image rectangle at depth `size` and the lines to the centre, in the camera's own frame
  const { fx, fy, cx, cy, width, height } = cam;
  const c = [[0, 0], [width, 0], [width, height], [0, height]].map(([u, v]) =>
    new THREE.Vector3(((u - cx) / fx) * size, ((v - cy) / fy) * size, size));
  const o = new THREE.Vector3();
  const pts = [o, c[0], o, c[1], o, c[2], o, c[3], c[0], c[1], c[1], c[2], c[2], c[3], c[3], c[0]];
  const g = new THREE.BufferGeometry().setFromPoints(pts);
  const line = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: colour, depthTest: true }));
  line.matrixAutoUpdate = false;
  line.matrix.copy(poseMatrix(cam.pose));
  return line;
}

function drawFrustums() {
  for (const c of [...frustums.children]) { frustums.remove(c); c.geometry.dispose(); c.material.dispose(); }
  frustums.visible = $("show-cameras").checked;
  const cams = state.keyframes;
  const b = state.loaded && state.loaded.bounds;
  const size = b ? Math.max(0.05, 0.03 * Math.hypot(b.hi[0] - b.lo[0], b.hi[1] - b.lo[1], b.hi[2] - b.lo[2])) : 0.1;
  cams.forEach((cam, i) => {
    const last = i === cams.length - 1; // the stream's current keyframe
    frustums.add(frustumLines(cam, last ? 0xffe14d : 0x6a8cff, last ? 1.6 * size : size));
  });
  // the stream's current camera (the last frame applied, a keyframe or not)
  if (state.current) frustums.add(frustumLines(state.current, 0x4dff88, 2 * size));
  invalidate();
}

async function loadKeyframes(sid) {
  try {
    const out = await api(`/v1/sessions/${encodeURIComponent(sid)}/keyframes`);
    if (sid !== state.sid) return;
    state.keyframes = out.keyframes;
    state.current = out.current;
    drawFrustums();
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) state.errors.push(`keyframes: ${e.message || e}`);
  }
}

function lastKeyframeView() {
  const cam = state.keyframes[state.keyframes.length - 1];
  if (!cam) { $("status").textContent = "no keyframe yet"; return; }
  setCamera(cam.pose, { fy: cam.fy, height: cam.height });
}

// Fly controls beside orbit: W / S forward / back, A / D left / right, Q / E down / up (Shift: faster);
// the orbit target moves with the camera.
const FLY_KEYS = { KeyW: [0, 0, -1], KeyS: [0, 0, 1], KeyA: [-1, 0, 0], KeyD: [1, 0, 0], KeyQ: [0, -1, 0], KeyE: [0, 1, 0] };
window.addEventListener("keydown", (e) => {
  const dir = FLY_KEYS[e.code];
  if (!dir || e.target instanceof HTMLInputElement || e.ctrlKey || e.metaKey || e.altKey) return;
  const b = state.loaded && state.loaded.bounds;
  const r = b ? Math.hypot(b.hi[0] - b.lo[0], b.hi[1] - b.lo[1], b.hi[2] - b.lo[2]) : 2;
  const step = new THREE.Vector3(...dir).multiplyScalar((e.shiftKey ? 0.05 : 0.01) * r).applyQuaternion(camera.quaternion);
  camera.position.add(step);
  controls.target.add(step);
  e.preventDefault();
  invalidate();
});

// Click a splat (a click, not a drag): the nearest splat whose centre projects within PICK_PX of the
// pointer; the panel shows its position and, under a query, its score, in class list mode its class and
// the classifier's confidence.
const PICK_PX = 6;
function pick(px, py) {
  const l = state.loaded;
  if (!l || !l.count) return null;
  camera.updateMatrixWorld();
  const m = new THREE.Matrix4().multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse).elements;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const c = [0, 0, 0];
  let best = -1, bestDepth = Infinity;
  for (let i = 0; i < l.count; i++) {
    centre(l, i, c);
    const x = c[0], y = c[1], z = c[2];
    const cw = m[3] * x + m[7] * y + m[11] * z + m[15];
    if (cw <= camera.near || cw >= bestDepth) continue;
    const sx = ((m[0] * x + m[4] * y + m[8] * z + m[12]) / cw * 0.5 + 0.5) * w;
    const sy = (0.5 - (m[1] * x + m[5] * y + m[9] * z + m[13]) / cw * 0.5) * h;
    if ((sx - px) ** 2 + (sy - py) ** 2 <= PICK_PX * PICK_PX) { best = i; bestDepth = cw; }
  }
  return best < 0 ? null : best;
}

function describe(i) {
  const l = state.loaded;
  const lines = [`Gaussian ${i} at ${centre(l, i, [0, 0, 0]).map((v) => v.toFixed(3)).join(", ")}`];
  const q = state.query;
  if (q && q.revision === l.revision && q.labels) {
    const k = q.labels[i];
    lines.push(k < 0 ? "no semantics (unlabelled)" : `class ${q.classes[k]} (confidence ${q.confidence[i].toFixed(3)})`);
  } else if (q && q.scores && q.revision === l.revision) {
    const s = q.scores;
    lines.push(`score ${(s.lo + (s.q[i] / 255) * (s.hi - s.lo)).toFixed(3)} (8-bit: within ${((s.hi - s.lo) / 510).toFixed(4)})`);
  }
  return lines.join(" · ");
}

let down = null;
canvas.addEventListener("pointerdown", (e) => { down = [e.offsetX, e.offsetY]; });
canvas.addEventListener("pointerup", (e) => {
  if (!down || Math.hypot(e.offsetX - down[0], e.offsetY - down[1]) > 4) return;
  const i = pick(e.offsetX, e.offsetY);
  state.picked = i;
  showMsg("pick", i === null ? "no splat under the pointer" : describe(i), true);
  topClasses(i);
});

// The clicked splat's top classes over the class list (the classes field, or the class list mode's):
// POST .../classes_of, the probabilities segment labels by, ranked
const TOP_CLASSES = 5;
async function topClasses(i) {
  const list = $("pick-classes");
  list.textContent = "";
  state.pickedClasses = null;
  const l = state.loaded;
  if (i === null || !l) return;
  let parsed = null;
  try {
    parsed = state.query && state.query.classes ? state.query : parseClasses($("classes-text").value);
  } catch { /* a malformed list: runClasses says so */ }
  if (!parsed) {
    list.append(Object.assign(document.createElement("li"), { textContent: "enter classes above to rank this splat's classes" }));
    return;
  }
  try {
    const out = await api(`/v1/sessions/${encodeURIComponent(l.sid)}/classes_of`, {
      method: "POST", json: { ...parsed.classBody, indices: [i], top_k: TOP_CLASSES } });
    if (state.picked !== i || state.loaded !== l) return; // another click since
    const g = out.gaussians[0];
    state.pickedClasses = g;
    if (!g.semantic) list.append(Object.assign(document.createElement("li"), { textContent: "no semantics" }));
    for (const t of g.top) {
      const li = document.createElement("li");
      li.textContent = `${parsed.classes[t.class_index]} · ${t.prob >= 1e-3 || t.prob === 0 ? t.prob.toFixed(3) : t.prob.toExponential(1)}`;
      list.append(li);
    }
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) {
      list.append(Object.assign(document.createElement("li"), { textContent: `classes: ${e.message}` }));
    }
  }
}

// For tests and scripts: set a known camera, read what the page draws with.
window.viewer = {
  setCamera,
  lastKeyframeView,
  pick,
  // the splats as Spark holds them, 4 uint32 each (a map patched by deltas vs the same map loaded whole)
  packedWords: () => Array.from(state.loaded.words.subarray(0, WORDS * state.loaded.count)),
  origin: () => state.loaded.origin,
  // Spark's own reading of a .splat file from a server path (GET .../splat): the page's former load path,
  // timed (bench/viewer_load.py's "before"); with `words`, also the splats as Spark packed them
  loadSplatFile,
  reloadWhole: () => { if (state.loaded) { state.loaded.revision = null; state.stale = true; } },
  camera: () => ({ fov: camera.fov, aspect: camera.aspect, width: canvas.width, height: canvas.height,
    position: camera.position.toArray(), quaternion: camera.quaternion.toArray() }),
};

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
  if (prefetch && prefetch.sid !== sid) prefetch = null;
  dropMap(state.loaded);
  state.loaded = null;
  invalidate();
  state.fitted = false;
  state.keyframes = [];
  state.current = null;
  drawFrustums();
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
$("classes-form").addEventListener("submit", (e) => { e.preventDefault(); runClasses($("classes-text").value); });
$("last-keyframe").addEventListener("click", lastKeyframeView);
$("show-cameras").addEventListener("change", drawFrustums);
$("query-clear").addEventListener("click", clearQuery);
$("reset-view").addEventListener("click", fitView);
$("screenshot").addEventListener("click", () => {
  renderer.render(scene, camera);
  const a = document.createElement("a");
  a.href = canvas.toDataURL("image/png");
  a.download = `embodiedsplat-${state.sid || "view"}.png`;
  a.click();
});

// the session of the URL's #fragment, selected at once (its map is on its way: `prefetch`)
if (WANTED) select(WANTED);
poll();
