// The CloSET viewer (GET /viewer): live posing over WS /v1/outfits/{name}/stream, Poisson meshes, animation
// jobs, downloads. No build step: this file and vendor/three.min.js (three.js r187, MIT) are served as they are.
import * as THREE from "./vendor/three.min.js";

const $ = (id) => document.getElementById(id);
const JOINTS = ["left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle", "right_ankle",
  "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head", "left_shoulder",
  "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist"];
const FRAME_MAGIC = 0x31534c43; // "CLS1" little-endian
const HEADER_BYTES = 36;

// ---- state, exposed for tests and benches as window.viewer ---------------------------------------------------
// stats.timing holds running totals (ms) over the live frames and the renders, so a reader averages any span
// from two reads: latency (pose sent to frame received), server and compute (the frame header's server_ms and
// compute_ms), frameJs (the page's own work on a frame: parse and copy into the point buffers) and render
// (renderer.render, which also uploads the changed buffers; with options.finish, until the drawing is done).
const stats = { framesReceived: 0, streamFps: 0, renderFps: 0, latencyMs: 0, serverMs: 0, computeMs: 0, dropped: 0,
  lastSeq: 0, sent: 0, errors: 0, drawn: 0, playedFrames: 0, playFrame: -1, mode: "live", connected: false,
  lastError: "",
  timing: { frames: 0, latencyMs: 0, serverMs: 0, computeMs: 0, frameJsMs: 0, renders: 0, renderMs: 0 } };
const st = {
  key: sessionStorage.getItem("closet-api-key") || "",
  outfit: null, outfits: [], pose: zeroPose(), seq: 0, inFlight: 0, dirty: false, ws: null, wsOutfit: null,
  anim: null, playing: false, playT0: 0, playStart: 0, frameTimes: [], sentAt: new Map(), labelsFor: 0,
};
// options.inFlight: live poses sent ahead of their frames (a second one lets the server clothe while a frame
// travels and is drawn; where the server and the browser share the cores it adds latency and no frames).
// options.draw: false keeps receiving frames without drawing them, and options.finish waits for every render to
// complete, so a bench can split the frame's cost between the socket, the page and the drawing.
const options = { inFlight: 1, draw: true, finish: false };
window.viewer = { stats, state: st, options };

function zeroPose() {
  return { global_orient: [0, 0, 0], body_pose: new Array(63).fill(0), transl: [0, 0, 0] };
}

// ---- messages in plain words --------------------------------------------------------------------------------
function say(text, isError = false) {
  const el = $("status");
  el.textContent = text;
  el.className = isError ? "error" : "";
  if (isError) { stats.errors++; stats.lastError = text; }
}

async function explain(resp) {
  // the server's JSON error ({"error": {"code", "message", "field"}}) as a sentence
  let msg = `${resp.status} ${resp.statusText}`;
  try {
    const j = await resp.json();
    const e = j.error && typeof j.error === "object" ? j.error : j;
    if (e && e.message) msg = e.message + (e.field ? ` (field: ${e.field})` : "");
    else if (typeof j.error === "string") msg = j.error;
  } catch (_) { /* not JSON */ }
  return `The server said: ${msg} [HTTP ${resp.status}]`;
}

function headers(extra = {}) {
  const h = { ...extra };
  if (st.key) h.Authorization = `Bearer ${st.key}`;
  return h;
}

async function api(path, opts = {}) {
  const resp = await fetch(path, { ...opts, headers: headers(opts.headers || {}) });
  if (resp.status === 401 || resp.status === 403) {
    $("keybox").style.display = "block";
    throw new Error(await explain(resp));
  }
  if (!resp.ok) throw new Error(await explain(resp));
  return resp;
}

// ---- three.js scene -------------------------------------------------------------------------------------------
// the drawing buffer's settings are fixed when the context is made, so the page's address picks them:
// ?antialias=1 (multisampled: smoother point edges, a dearer render with software WebGL) and ?preserve=0 (the drawn
// frame not kept for readPixels and toDataURL; screenshots of the page work either way)
const canvas = $("canvas");
const query = new URLSearchParams(location.search);
const flag = (name, dflt) => (query.has(name) ? query.get(name) !== "0" : dflt);
const renderer = new THREE.WebGLRenderer({ canvas, antialias: flag("antialias", false),
  preserveDrawingBuffer: flag("preserve", true) });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
const gl = renderer.getContext();
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x15171c);
const camera = new THREE.PerspectiveCamera(35, 1, 0.01, 100);
const grid = new THREE.GridHelper(4, 20, 0x3a404c, 0x262a33);
grid.position.y = -0.82; // the default body's soles (docs: units, axes and the floor)
scene.add(grid);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 1.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(1, 2, 3);
scene.add(sun);

const pointMaterial = new THREE.ShaderMaterial({
  uniforms: { size: { value: 0.006 }, scale: { value: 600 } },
  vertexShader: `
    attribute float label;
    uniform float size; uniform float scale;
    varying vec3 vColor;
    void main() {
      vec3 n = normalize(normalMatrix * normal);
      vec3 tint = label > 0.5 ? vec3(0.32, 0.52, 0.92) : vec3(0.88, 0.70, 0.58);
      float key = max(dot(n, normalize(vec3(0.4, 0.6, 0.7))), 0.0);
      float fill = max(dot(n, normalize(vec3(-0.6, -0.2, 0.4))), 0.0);
      vColor = tint * (0.25 + 0.75 * key + 0.25 * fill);
      vec4 mv = modelViewMatrix * vec4(position, 1.0);
      gl_PointSize = max(1.5, size * scale / -mv.z);
      gl_Position = projectionMatrix * mv;
    }`,
  fragmentShader: `
    varying vec3 vColor;
    void main() {
      vec2 d = gl_PointCoord - 0.5;
      if (dot(d, d) > 0.25) discard;
      gl_FragColor = vec4(vColor, 1.0);
    }`,
});
const pointGeom = new THREE.BufferGeometry();
const cloud = new THREE.Points(pointGeom, pointMaterial);
cloud.frustumCulled = false;
scene.add(cloud);
let meshObj = null;

function setPoints(points, normals, labels) {
  const n = points.length / 3;
  const pos = pointGeom.getAttribute("position");
  if (!pos || pos.count !== n) {
    pointGeom.dispose(); // the old count's GPU buffers
    st.labelsFor = 0; // fresh buffers: the live stream asks for the labels again
    pointGeom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(points), 3));
    pointGeom.setAttribute("normal", new THREE.BufferAttribute(new Float32Array(normals), 3));
    pointGeom.setAttribute("label", new THREE.BufferAttribute(new Float32Array(n).fill(1), 1));
  } else {
    pos.array.set(points); pos.needsUpdate = true;
    const nr = pointGeom.getAttribute("normal"); nr.array.set(normals); nr.needsUpdate = true;
  }
  if (labels) {
    const la = pointGeom.getAttribute("label");
    for (let i = 0; i < n; i++) la.array[i] = labels[i];
    la.needsUpdate = true;
  }
  pointGeom.setDrawRange(0, n);
  redraw();
  cloud.visible = $("mode-points").checked || st.anim !== null;
  if (meshObj) meshObj.visible = !cloud.visible;
  stats.drawn++;
}

// ---- orbit (drag, shift/right-drag pan, wheel) --------------------------------------------------------------
const orbit = { theta: 0.5, phi: 1.35, radius: 3.2, target: new THREE.Vector3(0, -0.1, 0) };
window.viewer.orbit = orbit; // the camera as the drag and the wheel leave it (read every frame)
function placeCamera() {
  const { theta, phi, radius, target } = orbit;
  camera.position.set(target.x + radius * Math.sin(phi) * Math.sin(theta), target.y + radius * Math.cos(phi),
    target.z + radius * Math.sin(phi) * Math.cos(theta));
  camera.lookAt(target);
}
let drag = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  wake();
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const s = orbit.radius * 0.0015;
    const right = new THREE.Vector3().setFromMatrixColumn(camera.matrix, 0);
    const up = new THREE.Vector3().setFromMatrixColumn(camera.matrix, 1);
    orbit.target.addScaledVector(right, -dx * s).addScaledVector(up, dy * s);
  } else {
    orbit.theta -= dx * 0.008;
    orbit.phi = Math.min(Math.PI - 0.05, Math.max(0.05, orbit.phi - dy * 0.008));
  }
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  orbit.radius = Math.min(20, Math.max(0.3, orbit.radius * Math.exp(e.deltaY * 0.001)));
  wake();
}, { passive: false });

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
    pointMaterial.uniforms.scale.value = h / (2 * Math.tan((camera.fov * Math.PI) / 360));
  }
}

// Frames on demand: a frame is asked for only when something may have changed (a stream frame, a drag, the wheel,
// a resize, a playing animation), so a still page costs the cores nothing while the server shares them.
let renderCount = 0, renderT0 = performance.now(), needsRender = true, frameAsked = false;
let lastCam = "";
function wake() {
  if (!frameAsked) { frameAsked = true; requestAnimationFrame(tick); }
}
function redraw() { needsRender = true; wake(); }
window.viewer.redraw = redraw; // for a caller that changes viewer.orbit itself (a bench): draws it next frame
new ResizeObserver(wake).observe(canvas);

function tick(now) {
  frameAsked = false;
  resize();
  placeCamera();
  const cam = camera.position.toArray().join() + camera.aspect;
  if (cam !== lastCam) { lastCam = cam; needsRender = true; }
  if (st.playing && st.anim) {
    const fps = Math.max(1, Number($("fps").value) || 30);
    const f = Math.floor(st.playStart + ((now - st.playT0) / 1000) * fps) % st.anim.frames;
    if (f !== stats.playFrame) showAnimFrame(f);
  }
  if (needsRender) {
    const t0 = performance.now();
    renderer.render(scene, camera);
    if (options.finish) gl.finish();
    stats.timing.renderMs += performance.now() - t0;
    stats.timing.renders++;
    renderCount++;
    needsRender = false;
  }
  if (st.playing || drag) wake();
}

setInterval(() => {
  const now = performance.now();
  stats.renderFps = (renderCount * 1000) / (now - renderT0);
  renderCount = 0; renderT0 = now;
  hud();
}, 1000);

function hud() {
  const t = st.frameTimes, now = performance.now();
  while (t.length && now - t[0] > 2000) t.shift();
  stats.streamFps = t.length > 1 ? ((t.length - 1) * 1000) / (t[t.length - 1] - t[0]) : 0;
  stats.lastStreamFps = stats.streamFps || stats.lastStreamFps || 0;
  const live = stats.mode === "live";
  $("hud").textContent = (live
    ? `live: ${stats.streamFps ? stats.streamFps.toFixed(1) : `idle (last ${stats.lastStreamFps.toFixed(1)})`} frames/s · latency ${stats.latencyMs.toFixed(0)} ms · dropped ${stats.dropped}`
    : `animation: frame ${stats.playFrame + 1}/${st.anim ? st.anim.frames : 0} · ${$("fps").value} fps`)
    + ` · render ${stats.renderFps.toFixed(0)} fps`;
}

// ---- the stream -----------------------------------------------------------------------------------------------
function connect() {
  if (!st.outfit) return;
  if (st.ws) { st.ws.onclose = null; st.ws.close(); }
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/v1/outfits/${encodeURIComponent(st.outfit)}/stream`;
  const ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  st.ws = ws; st.wsOutfit = st.outfit; st.inFlight = 0; st.labelsFor = 0; stats.connected = false;
  ws.onopen = () => { if (st.key) ws.send(JSON.stringify({ api_key: st.key })); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") {
      const m = JSON.parse(ev.data);
      if (m.type === "hello") {
        stats.connected = true;
        say(`Connected: ${m.outfit} (${m.body}, up to ${m.max_points.toLocaleString()} points).`);
        sendPose();
      } else if (m.type === "error") {
        st.inFlight = Math.max(0, st.inFlight - (m.seq !== null && m.seq !== undefined ? 1 : 0));
        if (m.status === 401 || m.status === 403) $("keybox").style.display = "block";
        say(`The server said: ${m.error.message}${m.error.field ? ` (field: ${m.error.field})` : ""}`, true);
      }
      return;
    }
    onFrame(ev.data);
  };
  ws.onclose = (ev) => {
    stats.connected = false;
    if (ev.code >= 4000 || ev.code === 1008) say(`The stream closed: ${ev.reason || ev.code}`, true);
    else if (st.ws === ws) setTimeout(() => { if (st.ws === ws) connect(); }, 1000);
  };
}

function onFrame(buf) {
  const t0 = performance.now();
  const dv = new DataView(buf);
  if (dv.getUint32(0, true) !== FRAME_MAGIC) return;
  const seq = dv.getUint32(4, true), n = dv.getUint32(8, true), flags = dv.getUint32(12, true);
  stats.dropped = dv.getUint32(16, true);
  stats.computeMs = dv.getFloat32(24, true); stats.serverMs = dv.getFloat32(28, true);
  const pts = new Float32Array(buf, HEADER_BYTES, n * 3);
  const nrm = new Float32Array(buf, HEADER_BYTES + 12 * n, n * 3);
  const labels = flags & 1 ? new Uint8Array(buf, HEADER_BYTES + 24 * n, n) : null;
  const tm = stats.timing;
  const sentAt = st.sentAt.get(seq);
  if (sentAt !== undefined) {
    stats.latencyMs = t0 - sentAt;
    for (const k of st.sentAt.keys()) if (k <= seq) st.sentAt.delete(k);
    tm.frames++; tm.latencyMs += stats.latencyMs; tm.serverMs += stats.serverMs; tm.computeMs += stats.computeMs;
  }
  st.inFlight = Math.max(0, st.inFlight - 1);
  stats.framesReceived++; stats.lastSeq = seq;
  st.frameTimes.push(t0);
  if (stats.mode === "live" && options.draw) {
    setPoints(pts, nrm, labels);
    if (labels) st.labelsFor = n;
  }
  if (st.dirty) sendPose();
  tm.frameJsMs += performance.now() - t0;
}

function sendPose() {
  const ws = st.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN || !stats.connected) { st.dirty = true; return; }
  // newest pose wins, here too
  if (st.inFlight >= options.inFlight || ws.bufferedAmount > 65536) { st.dirty = true; return; }
  st.dirty = false;
  st.seq = (st.seq + 1) >>> 0;
  st.sentAt.set(st.seq, performance.now());
  st.inFlight++; stats.sent++;
  const n = Number($("points").value);
  // the labels depend on the point count alone: asked for again only when the count changes
  ws.send(JSON.stringify({ seq: st.seq, num_points: n, labels: st.labelsFor !== n, pose: st.pose }));
}

function poseChanged() {
  if (stats.mode !== "live") goLive();
  if ($("mode-mesh").checked) refreshMesh();
  sendPose();
}

// ---- pose controls ------------------------------------------------------------------------------------------
function syncSliders() {
  const j = Number($("joint").value);
  const r = j < 0 ? st.pose.global_orient : st.pose.body_pose.slice(3 * j, 3 * j + 3);
  ["rx", "ry", "rz"].forEach((id, k) => { $(id).value = r[k]; $(`${id}-v`).textContent = Number(r[k]).toFixed(2); });
}

function onSlider() {
  const j = Number($("joint").value);
  const r = ["rx", "ry", "rz"].map((id) => Number($(id).value));
  ["rx", "ry", "rz"].forEach((id, k) => { $(`${id}-v`).textContent = r[k].toFixed(2); });
  if (j < 0) st.pose.global_orient = r;
  else for (let k = 0; k < 3; k++) st.pose.body_pose[3 * j + k] = r[k];
  poseChanged();
}

function setPose(p) {
  const z = zeroPose();
  const flat = (a) => (Array.isArray(a) ? a.flat(2).map(Number) : []);
  const bp = flat(p.body_pose);
  st.pose = { global_orient: flat(p.global_orient).length === 3 ? flat(p.global_orient) : z.global_orient,
    body_pose: bp.length === 63 ? bp : z.body_pose, transl: flat(p.transl).length === 3 ? flat(p.transl) : z.transl };
  syncSliders();
  poseChanged();
}

async function loadPresets() {
  const presets = await (await api("/viewer/presets.json")).json();
  const box = $("presets");
  for (const [name, p] of Object.entries(presets)) {
    const b = document.createElement("button");
    b.textContent = name.replace("_", " ");
    b.dataset.preset = name;
    b.onclick = () => setPose(p);
    box.appendChild(b);
  }
  window.viewer.presets = presets;
}

// ---- mesh ---------------------------------------------------------------------------------------------------
function parsePly(buf) {
  // binary little-endian PLY (the service's mesh output): vertex x y z nx ny nz ..., faces as lists
  const bytes = new Uint8Array(buf);
  const text = new TextDecoder().decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
  const end = text.indexOf("end_header\n") + "end_header\n".length;
  const sizes = { float: 4, float32: 4, double: 8, float64: 8, uchar: 1, uint8: 1, char: 1, int8: 1, short: 2,
    int16: 2, ushort: 2, uint16: 2, int: 4, int32: 4, uint: 4, uint32: 4 };
  const elems = [];
  for (const line of text.slice(0, end).split("\n")) {
    const w = line.trim().split(/\s+/);
    if (w[0] === "element") elems.push({ name: w[1], count: Number(w[2]), props: [] });
    else if (w[0] === "property" && w[1] === "list") elems[elems.length - 1].props.push({ list: true, ct: w[2], it: w[3], name: w[4] });
    else if (w[0] === "property") elems[elems.length - 1].props.push({ t: w[1], name: w[2] });
  }
  const dv = new DataView(buf);
  let o = end;
  const read = (t) => {
    let v;
    switch (t) {
      case "float": case "float32": v = dv.getFloat32(o, true); break;
      case "double": case "float64": v = dv.getFloat64(o, true); break;
      case "uchar": case "uint8": v = dv.getUint8(o); break;
      case "char": case "int8": v = dv.getInt8(o); break;
      case "short": case "int16": v = dv.getInt16(o, true); break;
      case "ushort": case "uint16": v = dv.getUint16(o, true); break;
      case "uint": case "uint32": v = dv.getUint32(o, true); break;
      default: v = dv.getInt32(o, true);
    }
    o += sizes[t];
    return v;
  };
  const slot = { x: [0, 0], y: [0, 1], z: [0, 2], nx: [1, 0], ny: [1, 1], nz: [1, 2] };
  let pos = new Float32Array(0), nrm = new Float32Array(0);
  const idx = [];
  for (const e of elems) {
    if (e.name === "vertex") {
      pos = new Float32Array(e.count * 3); nrm = new Float32Array(e.count * 3);
      const outs = [pos, nrm];
      for (let i = 0; i < e.count; i++) {
        for (const p of e.props) {
          const v = read(p.t);
          const s = slot[p.name];
          if (s) outs[s[0]][3 * i + s[1]] = v;
        }
      }
    } else {
      for (let i = 0; i < e.count; i++) {
        for (const p of e.props) {
          if (!p.list) { read(p.t); continue; }
          const c = read(p.ct);
          const f = [];
          for (let k = 0; k < c; k++) f.push(read(p.it));
          if (e.name === "face") for (let k = 1; k + 1 < c; k++) idx.push(f[0], f[k], f[k + 1]);
        }
      }
    }
  }
  return { pos, nrm, idx };
}

let meshBusy = false, meshAgain = false;
async function refreshMesh() {
  if (meshBusy) { meshAgain = true; return; }
  meshBusy = true;
  try {
    say("Reconstructing the Poisson mesh…");
    const n = Math.max(10000, Number($("points").value));
    const resp = await api(`/v1/outfits/${encodeURIComponent(st.outfit)}/clothe?output=mesh&format=ply&num_points=${n}`, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ pose: st.pose }) });
    const { pos, nrm, idx } = parsePly(await resp.arrayBuffer());
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    g.setAttribute("normal", new THREE.BufferAttribute(nrm, 3));
    g.setIndex(idx);
    if (meshObj) { scene.remove(meshObj); meshObj.geometry.dispose(); }
    meshObj = new THREE.Mesh(g, new THREE.MeshLambertMaterial({ color: 0x7f9fe0, side: THREE.DoubleSide }));
    scene.add(meshObj);
    cloud.visible = !$("mode-mesh").checked;
    meshObj.visible = $("mode-mesh").checked;
    redraw();
    say(`Poisson mesh: ${(pos.length / 3).toLocaleString()} vertices, ${(idx.length / 3).toLocaleString()} faces.`);
  } catch (e) {
    say(e.message, true);
  } finally {
    meshBusy = false;
    if (meshAgain) { meshAgain = false; refreshMesh(); }
  }
}

// ---- npz / npy (job results) --------------------------------------------------------------------------------
async function readZip(buf) {
  const dv = new DataView(buf);
  let eocd = buf.byteLength - 22;
  while (eocd >= 0 && dv.getUint32(eocd, true) !== 0x06054b50) eocd--;
  if (eocd < 0) throw new Error("not a zip archive");
  let count = dv.getUint16(eocd + 10, true), cd = dv.getUint32(eocd + 16, true);
  if (cd === 0xffffffff || count === 0xffff) { // zip64
    const loc = dv.getUint32(eocd - 20 + 8, true);
    count = Number(dv.getBigUint64(loc + 32, true)); cd = Number(dv.getBigUint64(loc + 48, true));
  }
  const out = {};
  for (let i = 0; i < count; i++) {
    const method = dv.getUint16(cd + 10, true);
    let csize = dv.getUint32(cd + 20, true);
    const nlen = dv.getUint16(cd + 28, true), xlen = dv.getUint16(cd + 30, true), clen = dv.getUint16(cd + 32, true);
    let local = dv.getUint32(cd + 42, true);
    const name = new TextDecoder().decode(new Uint8Array(buf, cd + 46, nlen));
    if (csize === 0xffffffff || local === 0xffffffff) { // zip64 extra field
      let x = cd + 46 + nlen;
      const xe = x + xlen;
      while (x < xe) {
        const id = dv.getUint16(x, true), sz = dv.getUint16(x + 2, true);
        if (id === 1) {
          let p = x + 4;
          if (dv.getUint32(cd + 24, true) === 0xffffffff) p += 8;
          if (csize === 0xffffffff) { csize = Number(dv.getBigUint64(p, true)); p += 8; }
          if (local === 0xffffffff) local = Number(dv.getBigUint64(p, true));
        }
        x += 4 + sz;
      }
    }
    const start = local + 30 + dv.getUint16(local + 26, true) + dv.getUint16(local + 28, true);
    let data = buf.slice(start, start + csize);
    if (method === 8) data = await new Response(new Blob([data]).stream().pipeThrough(new DecompressionStream("deflate-raw"))).arrayBuffer();
    out[name.replace(/\.npy$/, "")] = data;
    cd += 46 + nlen + xlen + clen;
  }
  return out;
}

function readNpy(buf) {
  const dv = new DataView(buf);
  const major = dv.getUint8(6);
  const hlen = major === 1 ? dv.getUint16(8, true) : dv.getUint32(8, true);
  const off = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(new Uint8Array(buf, off, hlen));
  const descr = /'descr':\s*'([^']+)'/.exec(header)[1];
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header)[1].split(",").filter((s) => s.trim()).map(Number);
  const data = buf.slice(off + hlen);
  const T = { "<f4": Float32Array, "<f8": Float64Array, "|u1": Uint8Array, "<i4": Int32Array, "<i8": BigInt64Array, "|b1": Uint8Array };
  const C = T[descr];
  if (!C) throw new Error(`unsupported array type ${descr}`);
  return { shape, data: new C(data) };
}

async function loadJob(id) {
  say("Downloading the animation…");
  const resp = await api(`/v1/jobs/${id}/result?format=npz`);
  const files = await readZip(await resp.arrayBuffer());
  const P = readNpy(files.points), N = readNpy(files.normals);
  const fps = files.fps ? Number(readNpy(files.fps).data[0]) : 30;
  const labels = files.labels ? readNpy(files.labels).data : null;
  const [T, M] = P.shape;
  st.anim = { frames: T, points: M, P: P.data, N: N.data, labels };
  $("scrub").max = String(T - 1);
  $("fps").value = String(Math.round(fps));
  stats.mode = "anim"; stats.playFrame = -1;
  showAnimFrame(0);
  say(`Animation loaded: ${T} frames of ${M.toLocaleString()} points at ${fps} fps.`);
}

function showAnimFrame(f) {
  const a = st.anim;
  const n3 = a.points * 3;
  setPoints(a.P.subarray(f * n3, (f + 1) * n3), a.N.subarray(f * n3, (f + 1) * n3), a.labels);
  if (f !== stats.playFrame) stats.playedFrames++;
  stats.playFrame = f;
  $("scrub").value = String(f);
  $("frame-label").textContent = `frame ${f + 1} / ${a.frames}`;
}

function goLive() {
  st.playing = false;
  $("play").textContent = "Play";
  st.anim = null;
  stats.mode = "live";
  $("frame-label").textContent = "no animation loaded";
}

async function refreshJobs() {
  try {
    const j = await (await api("/v1/jobs?limit=100")).json();
    const sel = $("jobs");
    sel.innerHTML = "";
    for (const job of (j.jobs || []).slice().reverse()) {
      const o = document.createElement("option");
      o.value = job.id;
      o.disabled = job.state !== "done";
      o.textContent = `${job.outfit} · ${job.frames_total} frames · ${job.state}${job.state === "running" ? ` ${job.frames_done}/${job.frames_total}` : ""}`;
      sel.appendChild(o);
    }
    const done = [...sel.options].find((o) => !o.disabled);
    if (done) sel.value = done.value;
  } catch (e) {
    if (!/404/.test(e.message)) say(e.message, true);
  }
}

async function uploadMotion(file) {
  const type = file.name.endsWith(".npy") ? "application/x-npy" : "application/x-npz";
  say(`Uploading ${file.name} as an animation job…`);
  const n = Number($("points").value);
  const resp = await api(`/v1/jobs?outfit=${encodeURIComponent(st.outfit)}&num_points=${n}&format=npz&labels=true`, {
    method: "POST", headers: { "Content-Type": type }, body: file });
  let job = await resp.json();
  while (!["done", "failed", "cancelled"].includes(job.state)) {
    say(`Job ${job.state}: ${job.frames_done || 0} / ${job.frames_total} frames${job.eta_s ? `, about ${Math.ceil(job.eta_s)} s left` : ""}…`);
    await new Promise((r) => setTimeout(r, 500));
    job = await (await api(`/v1/jobs/${job.id}`)).json();
  }
  await refreshJobs();
  if (job.state !== "done") throw new Error(`The job ${job.state}: ${job.error || "no output"}`);
  $("jobs").value = job.id;
  await loadJob(job.id);
  play(true);
}

function play(on) {
  if (!st.anim) { say("Load a finished job first (Animation jobs).", true); return; }
  st.playing = on;
  st.playT0 = performance.now();
  st.playStart = Math.max(0, stats.playFrame);
  $("play").textContent = on ? "Pause" : "Play";
  wake();
}

async function download(fmt) {
  try {
    const resp = await api(`/v1/outfits/${encodeURIComponent(st.outfit)}/clothe?num_points=${$("points").value}&format=${fmt}`, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ pose: st.pose }) });
    const url = URL.createObjectURL(await resp.blob());
    const a = document.createElement("a");
    a.href = url; a.download = `${st.outfit}.${fmt}`;
    document.body.appendChild(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 5000);
  } catch (e) { say(e.message, true); }
}

// ---- start ------------------------------------------------------------------------------------------------
async function start() {
  const jsel = $("joint");
  const g = document.createElement("option"); g.value = "-1"; g.textContent = "global orient (root)"; jsel.appendChild(g);
  JOINTS.forEach((name, i) => { const o = document.createElement("option"); o.value = String(i); o.textContent = name.replace(/_/g, " "); jsel.appendChild(o); });
  jsel.value = "15";
  jsel.onchange = syncSliders;
  ["rx", "ry", "rz"].forEach((id) => $(id).addEventListener("input", onSlider));
  $("points").onchange = () => sendPose();
  $("outfit").onchange = () => { st.outfit = $("outfit").value; connect(); };
  $("mode-points").onchange = () => { cloud.visible = true; if (meshObj) meshObj.visible = false; redraw(); };
  $("mode-mesh").onchange = () => { if (stats.mode !== "live") goLive(); refreshMesh(); };
  $("dl-ply").onclick = () => download("ply");
  $("dl-glb").onclick = () => download("glb");
  $("jobs-refresh").onclick = refreshJobs;
  $("job-load").onclick = () => { if ($("jobs").value) loadJob($("jobs").value).catch((e) => say(e.message, true)); };
  $("play").onclick = () => play(!st.playing);
  $("live").onclick = () => { goLive(); sendPose(); };
  $("scrub").oninput = () => { if (st.anim) { st.playing = false; $("play").textContent = "Play"; showAnimFrame(Number($("scrub").value)); } };
  $("fps").onchange = () => { if (st.playing) play(true); };
  $("apikey-save").onclick = () => {
    st.key = $("apikey").value.trim();
    sessionStorage.setItem("closet-api-key", st.key);
    $("keybox").style.display = "none";
    boot();
  };
  $("file").onchange = async () => {
    const f = $("file").files[0];
    if (!f) return;
    try {
      if (f.name.endsWith(".json")) {
        const obj = JSON.parse(await f.text());
        setPose(obj.pose || obj);
        say(`Pose from ${f.name}.`);
      } else {
        await uploadMotion(f);
      }
    } catch (e) { say(e.message, true); }
    $("file").value = "";
  };
  syncSliders();
  wake();
  await boot();
}

async function boot() {
  try {
    const { outfits } = await (await api("/v1/outfits")).json();
    st.outfits = outfits;
    const sel = $("outfit");
    sel.innerHTML = "";
    for (const o of outfits) {
      const opt = document.createElement("option");
      opt.value = o.name; opt.textContent = `${o.name} (${o.max_points.toLocaleString()} points)`;
      sel.appendChild(opt);
    }
    const want = new URLSearchParams(location.search).get("outfit");
    st.outfit = outfits.some((o) => o.name === want) ? want : (outfits.find((o) => o.name === "skirt") || outfits[0]).name;
    sel.value = st.outfit;
    if (!$("presets").children.length) await loadPresets();
    connect();
    refreshJobs();
  } catch (e) {
    say(e.message, true);
  }
}

start();
