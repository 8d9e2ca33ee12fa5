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

// The head: a sphere shaped into a face (`shapeHead`), with a mouth opening cut where the
// lips meet. Every channel is a morph target of the mesh it moves, so what the page shows
// is what the ARKit weights say: the jaw, the lips, the skin around them.
const HEAD_Y = 1.08;
const MOUTH_Y = -0.5; // the line where the lips meet
const LIP_W = 0.2; // half the mouth's width
const JAW_DROP = 0.3; // how far jawOpen = 1 lowers the chin and the lower lip

const gauss = (x) => Math.exp(-x * x);
// Half-width and front depth of the head at height sy of the unit sphere: narrower at the
// jaw and the chin, with cheekbones, a chin that comes forward and a flatter back.
const headWidth = (sy) => 0.8 + 0.03 * gauss((sy - 0.05) / 0.2) - 0.14 * smoothstep(-0.3, -1.0, sy);
const headDepth = (sy, front) => (front ? 0.88 + 0.06 * gauss((sy + 0.78) / 0.12) + 0.03 * gauss((sy + 0.42) / 0.1) : 0.96);
// Eye sockets: a shallow dip around each eye.
const socket = (x, y) => 0.045 * (gauss((x - 0.3) / 0.15) + gauss((x + 0.3) / 0.15)) * gauss((y - 0.15) / 0.12);
function shapeHead(sx, sy, sz) {
  const x = sx * headWidth(sy), y = sy * HEAD_Y;
  const z = sz * headDepth(sy, sz > 0) - (sz > 0 ? socket(x, y) * sz : 0);
  return [x, y, z];
}
// Moves a point of the unit sphere along its meridian so the rows of vertices crowd
// around the lip line (the mouth's opening is cut along them) and stay as they were
// elsewhere: a cheap page, a clean cut.
function denserAtMouth(x, y, z) {
  const at = Math.acos(MOUTH_Y / HEAD_Y), w = 0.15, c = 0.7;
  const t0 = Math.tanh(-at / w), t1 = Math.tanh((Math.PI - at) / w);
  const theta = Math.acos(Math.max(-1, Math.min(1, y)));
  const moved = theta - c * w * (Math.tanh((theta - at) / w) - (t0 + ((t1 - t0) * theta) / Math.PI));
  const ring = Math.sin(theta);
  const k = ring > 1e-9 ? Math.sin(moved) / ring : 0;
  return [x * k, Math.cos(moved), z * k];
}
function surfaceZ(x, y) {
  const sy = y / HEAD_Y, sx = x / headWidth(sy);
  const sz = Math.sqrt(Math.max(0, 1 - sx * sx - sy * sy));
  return sz * headDepth(sy, true) - socket(x, y) * sz;
}
const MOUTH_Z = surfaceZ(0, MOUTH_Y);

// How far the jaw lowers each point of the lower lip, as a fraction of the chin's: all of
// it in the middle, nothing at the corners, where the lips stay joined.
const lipDrop = (x) => Math.max(0, 1 - (x / LIP_W) ** 2) ** 0.8;
// How much the jaw carries a point of the face: the lower lip's skin as the lip itself,
// the chin and the lower face below it whole, nothing above the lip line.
function jawWeight(x, y, z) {
  const below = smoothstep(MOUTH_Y + 0.005, MOUTH_Y - 0.04, y);
  const chin = 1 - smoothstep(0.25, 0.62, Math.abs(x));
  const k = smoothstep(0.02, 0.16, MOUTH_Y - y);
  return below * ((1 - k) * lipDrop(x) + k * chin) * smoothstep(-0.3, 0.4, z);
}
// How much the skin around the mouth follows the lips' own movement (1 at the lips).
function nearLips(x, y, z) {
  if (z < 0.2) return 0;
  return gauss(Math.max(0, Math.abs(x) - 0.16) / 0.1) * gauss((y - MOUTH_Y) / 0.1);
}
// The lips' movements, as displacements of a point (x, y) near the mouth, y measured from
// the lip line: positive on the upper lip, negative on the lower. The skin around the mouth
// takes the same field, fading with `nearLips`, so the mouth's corners stay attached.
const side = (x, s) => smoothstep(0.04, 0.19, s * x);
const halfOf = (x, s) => smoothstep(-0.08, 0.08, s * x);
const upperOnly = (y) => (y >= 0 ? 1 : 0);
const lowerOnly = (y) => (y < 0 ? 1 : 0);
const midSide = (x, s) => gauss((s * x - 0.09) / 0.07);
const LIP_FIELDS = {
  mouthFunnel: (x, y) => [-0.22 * x, (y >= 0 ? 1 : -1) * 0.035, 0.05],
  mouthPucker: (x, y) => [-0.45 * x, -0.25 * y, 0.08],
  mouthLeft: () => [0.06, 0, 0],
  mouthRight: () => [-0.06, 0, 0],
};
for (const [name, s] of [["Left", 1], ["Right", -1]]) {
  LIP_FIELDS["mouthSmile" + name] = (x) => [0.04 * s * side(x, s), 0.05 * side(x, s), -0.01 * side(x, s)];
  LIP_FIELDS["mouthFrown" + name] = (x) => [0.01 * s * side(x, s), -0.05 * side(x, s), 0];
  LIP_FIELDS["mouthStretch" + name] = (x) => [0.05 * s * side(x, s), -0.01 * side(x, s), -0.005];
  LIP_FIELDS["mouthDimple" + name] = (x) => [0.025 * s * side(x, s), 0, -0.015 * side(x, s)];
  LIP_FIELDS["mouthUpperUp" + name] = (x, y) => [0, 0.04 * midSide(x, s) * upperOnly(y), 0.005];
  LIP_FIELDS["mouthLowerDown" + name] = (x, y) => [0, -0.045 * midSide(x, s) * lowerOnly(y), 0.005];
}
// Only the lips themselves: pressed, rolled in, shrugged.
const LIPS_ONLY = {
  mouthRollUpper: (x, y) => [0, -0.55 * y * upperOnly(y), -0.03 * upperOnly(y)],
  mouthRollLower: (x, y) => [0, -0.55 * y * lowerOnly(y), -0.03 * lowerOnly(y)],
  mouthShrugUpper: (x, y) => [0, 0.015 * upperOnly(y), 0.012 * upperOnly(y)],
  mouthShrugLower: (x, y) => [0, 0.03 * lowerOnly(y), 0.015 * lowerOnly(y)],
};
for (const [name, s] of [["Left", 1], ["Right", -1]]) {
  LIPS_ONLY["mouthPress" + name] = (x, y) => [0, -0.4 * y * halfOf(x, s), -0.005];
}

// One lip: a tube along the mouth, thick in the middle and thin at the corners, its inner
// edge on the lip line so the two lips meet along it. The upper lip has a cupid's bow.
function lipGeometry(upper) {
  const N = 80, M = 24, sign = upper ? 1 : -1;
  const positions = [], index = [];
  for (let i = 0; i <= N; i++) {
    const u = (i / N) * 2 - 1, x = u * LIP_W;
    const taper = Math.sqrt(Math.max(0, 1 - u * u));
    const half = 0.006 + (upper ? 0.019 : 0.024) * taper; // half the lip's height
    const bow = upper ? 0.007 * gauss((Math.abs(u) - 0.2) / 0.12) - 0.004 * gauss(u / 0.07) : 0;
    const depth = 0.012 + 0.03 * taper;
    const zc = surfaceZ(x, MOUTH_Y) - MOUTH_Z + 0.004 + 0.012 * taper;
    for (let j = 0; j <= M; j++) {
      const a = (j / M) * Math.PI * 2;
      const dy = Math.sin(a), dz = Math.cos(a);
      // The outer half (away from the lip line) carries the bow.
      const outer = dy * sign > 0;
      positions.push(x, sign * half + dy * half + (outer ? bow * Math.abs(dy) : 0), zc + dz * depth);
    }
  }
  for (let i = 0; i < N; i++) {
    for (let j = 0; j < M; j++) {
      const a = i * (M + 1) + j, b = a + M + 1;
      index.push(a, b, a + 1, b, b + 1, a + 1);
    }
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
  g.setIndex(index);
  g.computeVertexNormals();
  return g;
}

// The nose: a sphere drawn out into a bridge that widens into the tip and the nostril wings.
function noseGeometry() {
  const g = new THREE.SphereGeometry(1, 48, 40);
  const pos = g.attributes.position;
  for (let i = 0; i < pos.count; i++) {
    const x = pos.getX(i), y = pos.getY(i), z = pos.getZ(i);
    const t = (y + 1) / 2; // 0 at the nostrils, 1 between the eyes
    const width = 0.035 + 0.075 * (1 - t) ** 2.2 + 0.02 * gauss((t - 0.12) / 0.12);
    const reach = 0.035 + 0.13 * (1 - t) * smoothstep(0.0, 0.25, t) + 0.03 * gauss((t - 0.2) / 0.15);
    pos.setXYZ(i, x * width, y * 0.21, z > 0 ? z * reach : z * 0.04);
  }
  g.computeVertexNormals();
  return g;
}

function buildHead() {
  const group = new THREE.Group();
  const skin = new THREE.MeshStandardMaterial({ color: 0xe0ac8a, roughness: 0.65 });
  const dark = new THREE.MeshStandardMaterial({ color: 0x3a1414, roughness: 0.9 });
  const inside = new THREE.MeshStandardMaterial({ color: 0x2a0c0e, roughness: 1, side: THREE.BackSide });
  const lipMat = new THREE.MeshStandardMaterial({ color: 0xb04e55, roughness: 0.45 });
  const teethMat = new THREE.MeshStandardMaterial({ color: 0xf2eee4, roughness: 0.35, side: THREE.DoubleSide });
  const tongueMat = new THREE.MeshStandardMaterial({ color: 0x9a4a6a, roughness: 0.6 });
  const white = new THREE.MeshStandardMaterial({ color: 0xf7f7f2, roughness: 0.3 });
  const iris = new THREE.MeshStandardMaterial({ color: 0x3a5f8a, roughness: 0.3 });
  const hairMat = new THREE.MeshStandardMaterial({ color: 0x3b2a20, roughness: 0.8 });
  const parts = [];

  // Skull and face, the jaw and the skin around the lips as morphs, the mouth opening a
  // slit cut out of the front (the lips cover it when they meet).
  const headGeo = new THREE.SphereGeometry(1, 128, 72);
  {
    const pos = headGeo.attributes.position;
    for (let i = 0; i < pos.count; i++) {
      const [sx, sy, sz] = denserAtMouth(pos.getX(i), pos.getY(i), pos.getZ(i));
      pos.setXYZ(i, ...shapeHead(sx, sy, sz));
    }
    const keep = [], idx = headGeo.index.array;
    // A triangle goes when it is within the mouth's width and any corner of it is on the
    // lip line, so none bridges the line there; beyond, the corners of the mouth stretch.
    const onLine = (v) => pos.getZ(v) > 0.3 && Math.abs(pos.getY(v) - MOUTH_Y) < 0.02;
    for (let t = 0; t < idx.length; t += 3) {
      const [a, b, c] = [idx[t], idx[t + 1], idx[t + 2]];
      const cx = (pos.getX(a) + pos.getX(b) + pos.getX(c)) / 3;
      const cut = Math.abs(cx) < 0.9 * LIP_W && (onLine(a) || onLine(b) || onLine(c));
      if (!cut) keep.push(a, b, c);
    }
    headGeo.setIndex(keep);
    headGeo.computeVertexNormals();
  }
  morph(headGeo, "jawOpen", (x, y, z) => [0, -JAW_DROP * jawWeight(x, y, z), -0.06 * jawWeight(x, y, z)]);
  // mouthClose: the lower lip's skin back up to the upper lip, the chin left down.
  const lowerLipSkin = (y) => smoothstep(MOUTH_Y - 0.22, MOUTH_Y - 0.04, y);
  morph(headGeo, "mouthClose", (x, y, z) => {
    const w = jawWeight(x, y, z) * lowerLipSkin(y);
    return [0, JAW_DROP * w, 0.06 * w];
  });
  morph(headGeo, "jawLeft", (x, y, z) => [0.1 * jawWeight(x, y, z), 0, 0]);
  morph(headGeo, "jawRight", (x, y, z) => [-0.1 * jawWeight(x, y, z), 0, 0]);
  morph(headGeo, "jawForward", (x, y, z) => [0, 0, 0.08 * jawWeight(x, y, z)]);
  const cheek = (x, y, z, s) => smoothstep(0.25, 0.55, s * x) * smoothstep(-0.62, -0.12, y) * smoothstep(0.35, -0.15, y) * smoothstep(0.2, 0.6, z);
  // A smile also lifts its cheek: one morph per weight, so `pose` sets each by its name.
  const smileSide = { mouthSmileLeft: 1, mouthSmileRight: -1 };
  for (const [name, field] of Object.entries(LIP_FIELDS)) {
    const s = smileSide[name];
    morph(headGeo, name, (x, y, z) => {
      const d = field(x, y - MOUTH_Y).map((v) => v * nearLips(x, y, z));
      const lift = s ? 0.04 * cheek(x, y, z, s) : 0;
      return [d[0], d[1] + lift, d[2] + lift];
    });
  }
  for (const [name, s] of [["Left", 1], ["Right", -1]]) {
    morph(headGeo, "cheekSquint" + name, (x, y, z) => [0, 0.03 * cheek(x, y + 0.25, z, s), 0.02 * cheek(x, y + 0.25, z, s)]);
  }
  morph(headGeo, "cheekPuff", (x, y, z) => [0.06 * Math.sign(x) * (cheek(x, y, z, 1) + cheek(x, y, z, -1)), 0, 0]);
  const head = meshWithMorphs(headGeo, skin);
  group.add(head);
  parts.push(head);

  // Inside the mouth: a dark cavity (seen only through the opening), the teeth and tongue.
  // The cavity is sized to the opening on every frame (`pose`), so it never reaches
  // through the skin of the chin.
  const cavity = new THREE.Mesh(new THREE.SphereGeometry(1, 32, 24), inside);
  group.add(cavity);
  const teethRow = (height) => new THREE.CylinderGeometry(0.19, 0.17, height, 40, 1, true, -0.95, 1.9);
  const upperTeeth = new THREE.Mesh(teethRow(0.05), teethMat);
  upperTeeth.position.set(0, MOUTH_Y + 0.01, MOUTH_Z - 0.03 - 0.19);
  const lowerTeeth = new THREE.Mesh(teethRow(0.045), teethMat);
  const lowerTeethAt = new THREE.Vector3(0, MOUTH_Y - 0.012, MOUTH_Z - 0.04 - 0.19);
  lowerTeeth.position.copy(lowerTeethAt);
  const tongue = new THREE.Mesh(new THREE.SphereGeometry(0.11, 32, 20), tongueMat);
  tongue.scale.set(1, 0.32, 1.05);
  const tongueAt = new THREE.Vector3(0, MOUTH_Y - 0.05, MOUTH_Z - 0.26);
  tongue.position.copy(tongueAt);
  group.add(upperTeeth, lowerTeeth, tongue);

  // The lips: every mouth channel moves them, the jaw carries the lower one.
  for (const upper of [true, false]) {
    const g = lipGeometry(upper);
    if (!upper) {
      morph(g, "jawOpen", (x) => [0, -JAW_DROP * lipDrop(x), -0.06 * lipDrop(x)]);
      morph(g, "mouthClose", (x) => [0, JAW_DROP * lipDrop(x), 0.06 * lipDrop(x)]);
      morph(g, "jawLeft", (x) => [0.1 * lipDrop(x), 0, 0]);
      morph(g, "jawRight", (x) => [-0.1 * lipDrop(x), 0, 0]);
      morph(g, "jawForward", (x) => [0, 0, 0.08 * lipDrop(x)]);
    }
    for (const [name, field] of [...Object.entries(LIP_FIELDS), ...Object.entries(LIPS_ONLY)]) {
      morph(g, name, (x, y) => field(x, y));
    }
    const lip = meshWithMorphs(g, lipMat);
    lip.position.set(0, MOUTH_Y, MOUTH_Z);
    group.add(lip);
    parts.push(lip);
  }

  // Eyes (looking follows the eyeLook channels) under lids that blink by morph.
  const eyes = [];
  for (const [name, s] of [["Left", 1], ["Right", -1]]) {
    const eye = new THREE.Group();
    eye.position.set(0.3 * s, 0.16, surfaceZ(0.3, 0.16) - 0.07);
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
    // Brows: an arched bar whose inner and outer ends move apart.
    const browGeo = new THREE.CapsuleGeometry(0.022, 0.26, 6, 16);
    browGeo.rotateZ(Math.PI / 2);
    {
      const pos = browGeo.attributes.position;
      for (let i = 0; i < pos.count; i++) {
        const x = pos.getX(i);
        pos.setY(i, pos.getY(i) * (1 - 0.5 * smoothstep(0.0, 0.16, -s * x)) + 0.03 * (1 - (x / 0.15) ** 2));
      }
      browGeo.computeVertexNormals();
    }
    const inner = (x) => smoothstep(0.15, -0.15, s * x);
    const outer = (x) => smoothstep(-0.15, 0.15, s * x);
    morph(browGeo, "browInnerUp", (x) => [0, 0.09 * inner(x), 0]);
    morph(browGeo, "browOuterUp" + name, (x) => [0, 0.09 * outer(x), 0]);
    morph(browGeo, "browDown" + name, (x) => [0, -0.06 - 0.03 * inner(x), 0]);
    const brow = meshWithMorphs(browGeo, hairMat);
    brow.position.set(0.3 * s, 0.36, surfaceZ(0.3, 0.36) + 0.01);
    brow.rotation.y = 0.35 * s;
    group.add(brow);
    parts.push(brow);
    // Ears.
    const ear = new THREE.Mesh(new THREE.SphereGeometry(0.13, 16, 12), skin);
    ear.scale.set(0.35, 1, 0.7);
    ear.position.set(headWidth(0.05) * s, 0.05, -0.05);
    group.add(ear);
  }
  const nose = new THREE.Mesh(noseGeometry(), skin);
  nose.position.set(0, -0.16, surfaceZ(0, -0.16) - 0.02);
  group.add(nose);
  const hair = new THREE.Mesh(new THREE.SphereGeometry(1.02, 48, 24, 0, Math.PI * 2, 0, Math.PI * 0.38), hairMat);
  hair.scale.set(0.84, 1.1, 0.95);
  hair.rotation.x = -0.25;
  group.add(hair);
  const neck = new THREE.Mesh(new THREE.CylinderGeometry(0.36, 0.44, 0.9, 32), skin);
  neck.position.set(0, -1.25, -0.15);

  return {
    group, neck, parts, eyes,
    // Shows one frame's ARKit weights and head rotation.
    pose(weights, rotation) {
      for (const mesh of parts) {
        for (const [name, i] of Object.entries(mesh.morphTargetDictionary)) {
          mesh.morphTargetInfluences[i] = weights[name] || 0;
        }
      }
      // The lower teeth and the tongue ride on the jaw.
      const jaw = weights.jawOpen || 0;
      lowerTeeth.position.set(lowerTeethAt.x + 0.1 * ((weights.jawLeft || 0) - (weights.jawRight || 0)),
        lowerTeethAt.y - JAW_DROP * jaw, lowerTeethAt.z - 0.06 * jaw + 0.08 * (weights.jawForward || 0));
      tongue.position.set(tongueAt.x, tongueAt.y - 0.6 * JAW_DROP * jaw, tongueAt.z + 0.12 * (weights.tongueOut || 0));
      const opening = JAW_DROP * jaw + 0.05 * ((weights.mouthFunnel || 0) + (weights.mouthLowerDownLeft || 0) + (weights.mouthLowerDownRight || 0));
      cavity.scale.set(0.22, 0.08 + 0.5 * opening, 0.16);
      cavity.position.set(0, MOUTH_Y - 0.5 * opening, MOUTH_Z - 0.2);
      for (const { eye, name } of eyes) {
        const s = name === "Left" ? 1 : -1;
        const w = (k) => weights[k + name] || 0;
        eye.rotation.x = 0.45 * (w("eyeLookDown") - w("eyeLookUp"));
        eye.rotation.y = 0.5 * s * (w("eyeLookOut") - w("eyeLookIn"));
      }
      if (rotation) group.quaternion.set(rotation.x, rotation.y, rotation.z, rotation.w);
    },
    // Where the mouth is on the canvas, in CSS pixels: what a test crops to look at it.
    mouthBox(cam, width, height) {
      const corners = [[-1.5 * LIP_W, MOUTH_Y + 0.12], [1.5 * LIP_W, MOUTH_Y + 0.12], [-1.5 * LIP_W, MOUTH_Y - JAW_DROP - 0.1], [1.5 * LIP_W, MOUTH_Y - JAW_DROP - 0.1]];
      const xs = [], ys = [];
      for (const [x, y] of corners) {
        const p = group.localToWorld(new THREE.Vector3(x, y, MOUTH_Z)).project(cam);
        xs.push(((p.x + 1) / 2) * width);
        ys.push(((1 - p.y) / 2) * height);
      }
      return { x: Math.min(...xs), y: Math.min(...ys), width: Math.max(...xs) - Math.min(...xs), height: Math.max(...ys) - Math.min(...ys) };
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

// The last frames received, by index, so a frame can be shown again (`demo.show`).
const KEPT_FRAMES = 3600;
const kept = new Map();
// Resolves once the face has been drawn with what was just set.
const drawn = () => new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve)));
// Poses the face with these ARKit weights (a console or a test can call it).
demo.pose = (weights) => { face.pose(weights, null); showBars(weights); dirty = true; return drawn(); };
// Shows a received frame again, by its index; false if it is no longer kept.
demo.show = (index) => {
  const f = kept.get(index);
  if (!f) return Promise.resolve(false);
  face.pose(f.weights, f.rotation);
  showBars(f.weights);
  dirty = true;
  return drawn().then(() => true);
};
demo.keptFrames = () => [...kept.keys()];
demo.frameWeights = (index) => kept.get(index)?.weights ?? null;
// The mouth's place on the page, in CSS pixels.
demo.mouthBox = () => {
  const r = canvas.getBoundingClientRect();
  const b = face.mouthBox(camera, r.width, r.height);
  return { x: r.left + b.x, y: r.top + b.y, width: b.width, height: b.height };
};

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const px = renderer.getPixelRatio();
  if (canvas.width !== Math.floor(w * px) || canvas.height !== Math.floor(h * px)) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
    return true;
  }
  return false;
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

// The scene is drawn again only when something in it changed (a frame came, the page was
// resized): an idle page costs nothing, which a software-rendered browser notices.
let dirty = true;
function render() {
  if (resize() || dirty) {
    renderer.render(scene, camera);
    dirty = false;
  }
  if (history.length || session) drawPlots();
  const now = performance.now();
  const s = recent(serverLat, now), e = recent(e2eLat, now);
  $("server-latency").textContent = s == null ? "–" : `${(s * 1000).toFixed(2)} ms`;
  $("e2e-latency").textContent = e == null ? "–" : `${e.toFixed(1)} ms`;
  $("frames").textContent = String(demo.frames);
  requestAnimationFrame(render);
}
requestAnimationFrame(render);

// ---------------------------------------------------------------- every weight as a bar
// One bar per channel of the session (all 52 on ARKit), shown when the box is ticked.
let bars = new Map();
function makeBars(channels) {
  const box = $("bars");
  box.innerHTML = "";
  bars = new Map();
  for (const name of channels) {
    const row = document.createElement("div");
    row.className = "bar";
    row.dataset.channel = name;
    row.title = name;
    const label = document.createElement("span");
    label.textContent = name;
    const track = document.createElement("span");
    track.className = "track";
    const fill = document.createElement("span");
    fill.className = "fill";
    track.appendChild(fill);
    row.append(label, track);
    box.appendChild(row);
    bars.set(name, fill);
  }
}
function showBars(weights) {
  if ($("bars").hidden) return;
  for (const [name, fill] of bars) fill.style.width = `${(100 * Math.min(1, Math.max(0, weights[name] || 0))).toFixed(1)}%`;
}
$("show-bars").onchange = (ev) => {
  $("bars").hidden = !ev.target.checked;
  showBars(demo.weights);
};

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
    let data = ev.data.samples;
    // A file's audio starts at its first sample, so frame k is the file at k / FPS s.
    if (fromFile) {
      if (s.startFrame == null || ev.data.frame + data.length <= s.startFrame) return;
      if (ev.data.frame < s.startFrame) data = data.subarray(s.startFrame - ev.data.frame);
    }
    s.pending.push(data);
    s.pendingLen += data.length;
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
      makeBars(m.channels);
      s.lookAhead = m.look_ahead_ms / 1000;
      s.delay = m.resampler_delay_ms / 1000;
      $("look-ahead").textContent = `${m.look_ahead_ms.toFixed(1)} ms`;
      demo.state = "streaming";
      demo.sessions += 1;
      status(fromFile ? `Playing ${fromFile.name}: ${m.model} animates it.` : `Listening: talk, and ${m.model} moves the face.`);
      $("stop").disabled = false;
      if (fromFile) {
        const at = ctx.currentTime + 0.1;
        s.startFrame = Math.round(at * rate);
        source.start(at);
        source.onended = () => end(s);
      }
    } else if (m.type === "frame") {
      const weights = {};
      s.channels.forEach((c, i) => { weights[c] = m.weights[i]; });
      face.pose(weights, m.rotation);
      showBars(weights);
      dirty = true;
      kept.set(m.index, { weights, rotation: m.rotation });
      if (kept.size > KEPT_FRAMES) kept.delete(kept.keys().next().value);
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
  if (s.pendingLen) {
    const rest = new Float32Array(s.pendingLen);
    let at = 0;
    for (const p of s.pending) { rest.set(p, at); at += p.length; }
    s.ws.send(rest.buffer);
  }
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
