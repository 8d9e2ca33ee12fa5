// The facestream demo: microphone (or a file) in over the public WebSocket API
// (/v1/animate, PROTOCOL.md), a procedural 3D head out, driven by ARKit blendshapes.
import * as THREE from "/demo/vendor/three.min.js";

const FPS = 30;
const CHUNK_MS = 20;
// What to tell a person, by the `reason` of the server's error message (PROTOCOL.md,
// "Reasons"); a close without one falls back on its code.
const REASONS = {
  SERVER_FULL: "The server is full: every session is in use. Try again in a moment.",
  TENANT_FULL: "This API key holds all the sessions its tenant may have: end one, or try again in a moment.",
  OVERLOADED: "The server is overloaded. Try again in a moment.",
  DRAINING: "The server is shutting down (a restart or a deploy). Try again in a moment.",
  UNAUTHENTICATED: "The server wants an API key: open this page as /?access_token=YOUR_KEY.",
};
const CLOSE_REASONS = {
  4429: REASONS.SERVER_FULL,
  4503: REASONS.DRAINING,
  4401: REASONS.UNAUTHENTICATED,
};

const $ = (id) => document.getElementById(id);
// A server with API keys: open the page as /?access_token=KEY and it passes the key on.
const TOKEN = new URLSearchParams(location.search).get("access_token");
const withToken = (path) => (TOKEN ? `${path}?access_token=${encodeURIComponent(TOKEN)}` : path);
// What a test (or a curious person in the console) can read.
const demo = (window.facestreamDemo = { state: "idle", frames: 0, sessions: 0, errors: [], weights: {} });

// ---------------------------------------------------------------- the head
function smoothstep(a, b, x) {
  const t = Math.min(1, Math.max(0, (x - a) / (b - a)));
  return t * t * (3 - 2 * t);
}

// Adds a morph target to `geometry`: `move(x, y, z)` gives each vertex's displacement.
function morph(geometry, name, move) {
  const pos = geometry.attributes.position;
  const out = new Float32Array(pos.count * 3);
  for (let i = 0; i < pos.count; i++) {
    const d = move(pos.getX(i), pos.getY(i), pos.getZ(i));
    out.set(d, i * 3);
  }
  geometry.morphAttributes.position ??= [];
  geometry.morphAttributes.position.push(new THREE.Float32BufferAttribute(out, 3));
  geometry.userData.morphs = [...(geometry.userData.morphs || []), name];
}

function meshWithMorphs(geometry, material) {
  geometry.morphTargetsRelative = true;
  const mesh = new THREE.Mesh(geometry, material);
  mesh.updateMorphTargets();
  mesh.morphTargetDictionary = Object.fromEntries((geometry.userData.morphs || []).map((n, i) => [n, i]));
  mesh.morphTargetInfluences = new Array(geometry.userData.morphs?.length || 0).fill(0);
  return mesh;
}

// The head is an ellipsoid of these half-axes; features sit on its surface.
const HEAD = { x: 0.82, y: 1.08, z: 0.92 };
function surfaceZ(x, y) {
  return HEAD.z * Math.sqrt(Math.max(0, 1 - (x / HEAD.x) ** 2 - (y / HEAD.y) ** 2));
}

function buildHead() {
  const group = new THREE.Group();
  const skin = new THREE.MeshStandardMaterial({ color: 0xe0ac8a, roughness: 0.65 });
  const dark = new THREE.MeshStandardMaterial({ color: 0x3a1414, roughness: 0.9 });
  const lipMat = new THREE.MeshStandardMaterial({ color: 0xb8575a, roughness: 0.5 });
  const white = new THREE.MeshStandardMaterial({ color: 0xf7f7f2, roughness: 0.3 });
  const iris = new THREE.MeshStandardMaterial({ color: 0x3a5f8a, roughness: 0.3 });
  const hairMat = new THREE.MeshStandardMaterial({ color: 0x3b2a20, roughness: 0.8 });
  const parts = [];

  // Skull and face, with the jaw as a morph of the lower front.
  const headGeo = new THREE.SphereGeometry(1, 96, 72);
  headGeo.scale(HEAD.x, HEAD.y, HEAD.z);
  const jawWeight = (y, z) => smoothstep(-0.18, -0.75, y) * smoothstep(-0.2, 0.5, z);
  morph(headGeo, "jawOpen", (x, y, z) => [0, -0.32 * jawWeight(y, z), -0.06 * jawWeight(y, z)]);
  morph(headGeo, "jawLeft", (x, y, z) => [0.1 * jawWeight(y, z), 0, 0]);
  morph(headGeo, "jawRight", (x, y, z) => [-0.1 * jawWeight(y, z), 0, 0]);
  morph(headGeo, "jawForward", (x, y, z) => [0, 0, 0.08 * jawWeight(y, z)]);
  const cheek = (x, y, z, side) => smoothstep(0.25, 0.55, side * x) * smoothstep(-0.6, -0.1, y) * smoothstep(0.35, -0.15, y) * smoothstep(0.2, 0.6, z);
  morph(headGeo, "mouthSmileLeft", (x, y, z) => [0, 0.05 * cheek(x, y, z, 1), 0.04 * cheek(x, y, z, 1)]);
  morph(headGeo, "mouthSmileRight", (x, y, z) => [0, 0.05 * cheek(x, y, z, -1), 0.04 * cheek(x, y, z, -1)]);
  const head = meshWithMorphs(headGeo, skin);
  group.add(head);
  parts.push(head);

  // Mouth cavity behind the lips, opened with the jaw.
  const cavity = new THREE.Mesh(new THREE.CircleGeometry(0.2, 48), dark);
  // Just in front of the skin and behind the lips: dark where the lips part.
  cavity.position.set(0, -0.48, surfaceZ(0, -0.48) + 0.002);
  cavity.scale.set(1, 0.25, 1);
  group.add(cavity);

  // Lips: a flattened ring; every mouth channel is a morph of it.
  const lipsGeo = new THREE.TorusGeometry(0.2, 0.045, 16, 96);
  lipsGeo.scale(1, 0.3, 0.6);
  // Bend the ring along the face, so its corners sit on the cheeks too.
  {
    const pos = lipsGeo.attributes.position;
    for (let i = 0; i < pos.count; i++) {
      const x = pos.getX(i), y = pos.getY(i);
      pos.setZ(i, pos.getZ(i) + surfaceZ(x, y - 0.48) - surfaceZ(0, -0.48));
    }
  }
  const side = (x, s) => smoothstep(0.05, 0.2, s * x);
  const lower = (y) => (y < 0 ? 1 : 0);
  const upper = (y) => (y > 0 ? 1 : 0);
  morph(lipsGeo, "jawOpen", (x, y) => [0, lower(y) * -0.26 + upper(y) * 0.02, 0]);
  morph(lipsGeo, "mouthClose", (x, y) => [0, lower(y) * 0.2 - upper(y) * 0.02, 0]);
  morph(lipsGeo, "mouthFunnel", (x, y, z) => [-0.35 * x, 0.25 * y + (y > 0 ? 0.05 : -0.05), 0.08]);
  morph(lipsGeo, "mouthPucker", (x, y, z) => [-0.55 * x, -0.3 * y, 0.12]);
  for (const [name, s] of [["Left", 1], ["Right", -1]]) {
    morph(lipsGeo, "mouthSmile" + name, (x, y) => [0.05 * s * side(x, s), 0.07 * side(x, s), 0]);
    morph(lipsGeo, "mouthFrown" + name, (x, y) => [0, -0.06 * side(x, s), 0]);
    morph(lipsGeo, "mouthStretch" + name, (x) => [0.06 * s * side(x, s), 0, 0]);
    morph(lipsGeo, "mouthLowerDown" + name, (x, y) => [0, -0.05 * lower(y) * side(x, s), 0]);
    morph(lipsGeo, "mouthUpperUp" + name, (x, y) => [0, 0.04 * upper(y) * side(x, s), 0]);
  }
  morph(lipsGeo, "mouthLeft", () => [0.06, 0, 0]);
  morph(lipsGeo, "mouthRight", () => [-0.06, 0, 0]);
  const lips = meshWithMorphs(lipsGeo, lipMat);
  lips.position.set(0, -0.48, surfaceZ(0, -0.48) + 0.005);
  group.add(lips);
  parts.push(lips);

  // Eyes (looking follows the eyeLook channels) under lids that blink by morph.
  const eyes = [];
  for (const [name, s] of [["Left", 1], ["Right", -1]]) {
    const eye = new THREE.Group();
    eye.position.set(0.3 * s, 0.16, surfaceZ(0.3, 0.16) - 0.06);
    const ball = new THREE.Mesh(new THREE.SphereGeometry(0.12, 32, 24), white);
    const irisMesh = new THREE.Mesh(new THREE.SphereGeometry(0.055, 24, 16), iris);
    irisMesh.position.set(0, 0, 0.085);
    const pupil = new THREE.Mesh(new THREE.SphereGeometry(0.027, 16, 12), dark);
    pupil.position.set(0, 0, 0.125);
    eye.add(ball, irisMesh, pupil);
    group.add(eye);
    eyes.push({ eye, name });
    // The upper lid: a cap over the eyeball that swings down to close it.
    const lidGeo = new THREE.SphereGeometry(0.13, 32, 16, 0, Math.PI * 2, 0, Math.PI * 0.42);
    lidGeo.rotateX(-0.35);
    const swing = (x, y, z, a) => {
      const c = Math.cos(a), sn = Math.sin(a);
      return [0, y * c - z * sn - y, y * sn + z * c - z];
    };
    morph(lidGeo, "eyeBlink" + name, (x, y, z) => swing(x, y, z, 1.25));
    morph(lidGeo, "eyeSquint" + name, (x, y, z) => swing(x, y, z, 0.45));
    morph(lidGeo, "eyeWide" + name, (x, y, z) => swing(x, y, z, -0.3));
    const lid = meshWithMorphs(lidGeo, skin);
    lid.position.copy(eye.position);
    group.add(lid);
    parts.push(lid);
    // Brows: a bar whose inner and outer ends move apart.
    const browGeo = new THREE.BoxGeometry(0.3, 0.045, 0.05, 24, 1, 1);
    const inner = (x) => smoothstep(0.15, -0.15, s * x);
    const outer = (x) => smoothstep(-0.15, 0.15, s * x);
    morph(browGeo, "browInnerUp", (x) => [0, 0.09 * inner(x), 0]);
    morph(browGeo, "browOuterUp" + name, (x) => [0, 0.09 * outer(x), 0]);
    morph(browGeo, "browDown" + name, (x) => [0, -0.06 - 0.03 * inner(x), 0]);
    const brow = meshWithMorphs(browGeo, hairMat);
    brow.position.set(0.3 * s, 0.38, surfaceZ(0.3, 0.38) + 0.005);
    brow.rotation.y = 0.35 * s;
    group.add(brow);
    parts.push(brow);
    // Ears.
    const ear = new THREE.Mesh(new THREE.SphereGeometry(0.13, 16, 12), skin);
    ear.scale.set(0.35, 1, 0.7);
    ear.position.set(0.82 * s, 0.05, -0.05);
    group.add(ear);
  }
  const nose = new THREE.Mesh(new THREE.ConeGeometry(0.1, 0.34, 24), skin);
  nose.rotation.x = Math.PI / 2 - 0.35;
  nose.position.set(0, -0.1, surfaceZ(0, -0.1) + 0.08);
  group.add(nose);
  const hair = new THREE.Mesh(new THREE.SphereGeometry(1.02, 48, 24, 0, Math.PI * 2, 0, Math.PI * 0.38), hairMat);
  hair.scale.set(0.84, 1.1, 0.95);
  hair.rotation.x = -0.25;
  group.add(hair);
  const neck = new THREE.Mesh(new THREE.CylinderGeometry(0.38, 0.45, 0.9, 32), skin);
  neck.position.set(0, -1.25, -0.15);

  return {
    group, neck, parts, eyes, cavity,
    // Shows one frame's ARKit weights and head rotation.
    pose(weights, rotation) {
      for (const mesh of parts) {
        for (const [name, i] of Object.entries(mesh.morphTargetDictionary)) {
          mesh.morphTargetInfluences[i] = weights[name] || 0;
        }
      }
      const open = Math.max(0, (weights.jawOpen || 0) - 0.8 * (weights.mouthClose || 0));
      cavity.scale.y = 0.2 + 0.6 * open + 0.4 * (weights.mouthFunnel || 0);
      cavity.position.y = -0.48 - 0.12 * open;
      for (const { eye, name } of eyes) {
        const s = name === "Left" ? 1 : -1;
        const w = (k) => weights[k + name] || 0;
        eye.rotation.x = 0.45 * (w("eyeLookDown") - w("eyeLookUp"));
        eye.rotation.y = 0.5 * s * (w("eyeLookOut") - w("eyeLookIn"));
      }
      if (rotation) group.quaternion.set(rotation.x, rotation.y, rotation.z, rotation.w);
    },
  };
}

const canvas = $("face");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, alpha: true, preserveDrawingBuffer: true });
renderer.setClearColor(0x000000, 0);
renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(30, 1, 0.1, 50);
camera.position.set(0, 0, 5.2);
scene.add(new THREE.HemisphereLight(0xffffff, 0x8090a0, 1.6));
const key = new THREE.DirectionalLight(0xffffff, 1.8);
key.position.set(2, 2, 4);
scene.add(key);
const face = buildHead();
scene.add(face.group, face.neck);
face.pose({}, null);

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== w || canvas.height !== h) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
  }
}

// ---------------------------------------------------------------- plots and figures
const history = []; // { t, jawOpen, mouthClose, mouthPucker }
const serverLat = [], e2eLat = [];
function recent(list, now) {
  while (list.length && now - list[0].at > 2000) list.shift();
  const v = list.map((x) => x.v).sort((a, b) => a - b);
  return v.length ? v[Math.floor(v.length / 2)] : null;
}
function drawPlots() {
  const c = $("plots"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const now = performance.now(), span = 5000;
  g.strokeStyle = "#e6e9ee";
  for (let i = 1; i < 4; i++) { g.beginPath(); g.moveTo(0, (c.height * i) / 4); g.lineTo(c.width, (c.height * i) / 4); g.stroke(); }
  for (const [key, color] of [["jawOpen", "#d9482b"], ["mouthClose", "#2b5fd9"], ["mouthPucker", "#2f9e44"]]) {
    g.strokeStyle = color; g.lineWidth = 3; g.beginPath();
    let first = true;
    for (const h of history) {
      const x = c.width * (1 - (now - h.at) / span), y = c.height * (1 - h[key]);
      if (first) { g.moveTo(x, y); first = false; } else g.lineTo(x, y);
    }
    g.stroke();
  }
  while (history.length && now - history[0].at > span) history.shift();
}

function render() {
  resize();
  renderer.render(scene, camera);
  drawPlots();
  const now = performance.now();
  const s = recent(serverLat, now), e = recent(e2eLat, now);
  $("server-latency").textContent = s == null ? "–" : `${(s * 1000).toFixed(2)} ms`;
  $("e2e-latency").textContent = e == null ? "–" : `${e.toFixed(1)} ms`;
  $("frames").textContent = String(demo.frames);
  requestAnimationFrame(render);
}
requestAnimationFrame(render);

// ---------------------------------------------------------------- models
let models = [];
async function loadModels() {
  try {
    const r = await fetch(withToken("/v1/models"));
    if (!r.ok) throw new Error(`/v1/models answered ${r.status}`);
    const body = await r.json();
    models = body.models;
    const sel = $("model");
    sel.innerHTML = "";
    for (const m of models) {
      const o = document.createElement("option");
      o.value = m.name;
      o.textContent = `${m.name} (${m.architecture}, look-ahead ${m.look_ahead_ms.toFixed(0)} ms)`;
      if (m.name === body.default_model) o.selected = true;
      sel.appendChild(o);
    }
  } catch (e) {
    showError(`Cannot list the server's models: ${e.message}`);
  }
}
loadModels();

// ---------------------------------------------------------------- a session
function status(text) {
  const s = $("status");
  s.textContent = text;
  s.className = "";
  $("retry").hidden = true;
}
function showError(text) {
  const s = $("status");
  s.textContent = text;
  s.className = "error";
  $("retry").hidden = false;
  demo.errors.push(text);
  demo.state = "error";
}

let session = null;
let lastStart = null;

async function start(fromFile) {
  stop();
  lastStart = fromFile || null;
  demo.state = "starting";
  status(fromFile ? `Playing ${fromFile.name}…` : "Asking for the microphone…");
  let ctx;
  try {
    ctx = new AudioContext();
    await ctx.audioWorklet.addModule("/demo/capture-worklet.js");
  } catch (e) {
    showError(`This browser cannot capture audio here: ${e.message}`);
    return;
  }
  let source;
  if (fromFile) {
    try {
      const buffer = await ctx.decodeAudioData(await fromFile.arrayBuffer());
      source = new AudioBufferSourceNode(ctx, { buffer });
      source.connect(ctx.destination);
    } catch (e) {
      ctx.close();
      showError(`Cannot decode ${fromFile.name}: ${e.message || e}`);
      return;
    }
  } else {
    try {
      const stream = await navigator.mediaDevices.getUserMedia({ audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: true } });
      source = new MediaStreamAudioSourceNode(ctx, { mediaStream: stream });
      source.stream = stream;
    } catch (e) {
      ctx.close();
      showError(e.name === "NotAllowedError"
        ? "Microphone access was refused. Allow it for this page (the icon in the address bar), or play a file instead."
        : `No microphone: ${e.message}. Plug one in, or play a file instead.`);
      return;
    }
  }
  const model = models.find((m) => m.name === $("model").value);
  const arkit = !model || (model.rigs || []).some((r) => r.rig === "arkit_52");
  const rate = ctx.sampleRate;
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${withToken("/v1/animate")}`;
  const ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  const s = (session = { ws, ctx, source, rate, sent: [], sentSamples: 0, pending: [], pendingLen: 0, channels: null, lookAhead: 0, delay: 0, ended: false });
  const capture = new AudioWorkletNode(ctx, "facestream-capture");
  source.connect(capture);
  s.capture = capture;
  const chunkSamples = Math.round((rate * CHUNK_MS) / 1000);
  capture.port.onmessage = (ev) => {
    if (ws.readyState !== WebSocket.OPEN || s.ended) return;
    s.pending.push(ev.data);
    s.pendingLen += ev.data.length;
    if (s.pendingLen < chunkSamples) return;
    const chunk = new Float32Array(s.pendingLen);
    let at = 0;
    for (const p of s.pending) { chunk.set(p, at); at += p.length; }
    s.pending = []; s.pendingLen = 0;
    ws.send(chunk.buffer);
    s.sentSamples += chunk.length;
    s.sent.push({ end: s.sentSamples, at: performance.now() });
    if (s.sent.length > 2000) s.sent.splice(0, 1000);
  };
  ws.onopen = () => {
    ws.send(JSON.stringify({
      type: "config", sample_rate: rate, encoding: "pcm_f32le", model: $("model").value,
      rig: arkit ? "arkit_52" : "facewarehouse_46", fps: FPS, smoothing: Number($("smoothing").value),
      client_label: "demo page",
    }));
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") return;
    const m = JSON.parse(ev.data);
    if (m.type === "started") {
      // The server's ARKit map (server/rigs/arkit52.map) makes the ARKit channels; a
      // model without one is shown by its own channel names, as far as the head knows them.
      s.channels = m.channels;
      s.lookAhead = m.look_ahead_ms / 1000;
      s.delay = m.resampler_delay_ms / 1000;
      $("look-ahead").textContent = `${m.look_ahead_ms.toFixed(1)} ms`;
      demo.state = "streaming";
      demo.sessions += 1;
      status(fromFile ? `Playing ${fromFile.name}: ${m.model} animates it.` : `Listening: talk, and ${m.model} moves the face.`);
      $("stop").disabled = false;
      if (fromFile) { source.start(); source.onended = () => end(s); }
    } else if (m.type === "frame") {
      const weights = {};
      s.channels.forEach((c, i) => { weights[c] = m.weights[i]; });
      face.pose(weights, m.rotation);
      demo.frames += 1;
      demo.weights = weights;
      const now = performance.now();
      history.push({ at: now, jawOpen: weights.jawOpen || 0, mouthClose: weights.mouthClose || 0, mouthPucker: weights.mouthPucker || 0 });
      serverLat.push({ at: now, v: m.latency });
      const sentAt = sendTimeOf(s, m.index);
      if (sentAt != null) e2eLat.push({ at: now, v: now - sentAt });
    } else if (m.type === "ended") {
      const early = m.reason && m.reason !== "completed" ? ` (ended by the server: ${m.reason})` : "";
      status(`Done${early}: ${m.frames} frames for ${m.audio_seconds.toFixed(1)} s of audio. Start again, or play a file.`);
      demo.state = "ended";
    } else if (m.type === "error") {
      s.error = `${m.code}: ${m.message}`;
      s.reason = m.reason;
    }
  };
  ws.onclose = (ev) => {
    const wasCurrent = session === s;
    teardown(s);
    if (!wasCurrent) return;
    session = null;
    $("stop").disabled = true;
    if (ev.code === 1000 || s.stopped) {
      if (demo.state !== "error" && demo.state !== "ended") { status("Stopped."); demo.state = "idle"; }
      return;
    }
    showError(REASONS[s.reason] || CLOSE_REASONS[ev.code] || (s.error ? `The server ended the session: ${s.error}` : `The connection to the server was lost (code ${ev.code}).`));
  };
  ws.onerror = () => {};
}

// When the chunk that completed frame t's window was sent (the server's rule: the
// frame's time has passed and its window, look-ahead and resampler delay included, is in).
function sendTimeOf(s, t) {
  const owed = Math.floor((t * s.rate) / FPS) + 1;
  const end44 = 128 * Math.floor(Math.round((t * 44100) / FPS) / 128) + Math.round(s.lookAhead * 44100);
  const need = Math.max(owed, Math.ceil((end44 / 44100 + s.delay) * s.rate));
  const hit = s.sent.find((c) => c.end >= need);
  return hit ? hit.at : null;
}

function end(s) {
  if (s.ended || s.ws.readyState !== WebSocket.OPEN) return;
  s.ended = true;
  s.ws.send(JSON.stringify({ type: "end" }));
}

function teardown(s) {
  try { s.source.disconnect(); } catch (_) {}
  if (s.source.stream) s.source.stream.getTracks().forEach((t) => t.stop());
  try { s.source.stop && s.source.stop(); } catch (_) {}
  s.ctx.close().catch(() => {});
}

function stop() {
  if (!session) return;
  const s = session;
  s.stopped = true;
  end(s);
}

$("start").onclick = () => start(null);
$("stop").onclick = () => stop();
$("retry").onclick = () => start(lastStart);
$("file").onchange = (ev) => { const f = ev.target.files[0]; if (f) start(f); };
$("smoothing").oninput = (ev) => {
  const v = Number(ev.target.value);
  $("smoothing-value").textContent = v.toFixed(2);
  if (session && session.ws.readyState === WebSocket.OPEN && session.channels) {
    session.ws.send(JSON.stringify({ type: "update", smoothing: v }));
  }
};
