// The hub's viewer: the fused skeletons as mannequins, each sensor's own skeleton, the sensors as frusta, and a
// panel per sensor. Plain ES modules, no build step; three.js is vendored (vendor/three/README.md).
//
// Data: WebSocket /ws/skeleton?sensors=1 (schema 1.0, docs/api.md): a hello with the joint names and bones, then
// one skeleton message per tick. World frame: metres, right-handed, +Y up (the reference sensor's, levelled),
// which is three.js's own convention, so positions go in unchanged.
//
// For tests and tools the page exposes window.mocapViewer: frames rendered, ticks received, the latest persons'
// joints and the sensors it lists.

import * as THREE from "three";
import { OrbitControls } from "./vendor/three/examples/jsm/controls/OrbitControls.js";

const SENSOR_COLOURS = [0xff8a3d, 0x3dc1ff, 0xb36bff, 0x6be07b, 0xffd23d, 0xff5fa2, 0x3dffd0, 0xc0c0c0];
const PERSON_COLOURS = [0xe8e3d8, 0x9fd3ff, 0xffc9a0, 0xc8f0b0];
const FLOOR_HISTORY = 150; // ticks of foot heights the floor estimate looks back over (5 s at 30 Hz)
const FLOOR_DEFAULT_Y = -1.0; // before anyone is seen: a sensor about a metre above the floor
const RECONNECT_MAX_MS = 5000;

// Mannequin radii (metres) by the bone's child joint; the head is a sphere of its own.
const BONE_RADIUS = {
  HipCenter: 0.11, ShoulderCenter: 0.12, Head: 0.045,
  ShoulderLeft: 0.05, ElbowLeft: 0.045, WristLeft: 0.037, HandLeft: 0.03,
  ShoulderRight: 0.05, ElbowRight: 0.045, WristRight: 0.037, HandRight: 0.03,
  HipLeft: 0.075, KneeLeft: 0.07, AnkleLeft: 0.05, FootLeft: 0.035,
  HipRight: 0.075, KneeRight: 0.07, AnkleRight: 0.05, FootRight: 0.035,
};
const HEAD_RADIUS = 0.11;

const state = {
  jointNames: [],
  bones: [],
  connected: false,
  ticks: 0,
  frames: 0,
  lastSeq: null,
  latest: null,
  dirty: false,
  tickTimes: [],
  frameTimes: [],
  footHeights: [],
  targetSet: false,
  recording: null,
};

// --- the scene ---------------------------------------------------------------------------------------------------
const container = document.getElementById("scene");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x14171c);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 100);
// Behind and above the reference sensor (at the origin, looking along +Z), towards where actors stand.
camera.position.set(-1.2, 1.4, -2.2);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0, 2.5);
controls.update();

scene.add(new THREE.HemisphereLight(0xffffff, 0x303540, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(2, 5, -3);
scene.add(sun);

const grid = new THREE.GridHelper(10, 20, 0x3a4250, 0x262c35);
grid.position.set(0, FLOOR_DEFAULT_Y, 2.5);
scene.add(grid);
const axes = new THREE.AxesHelper(0.3);
scene.add(axes);

const personGroup = new THREE.Group();
const sensorSkeletonGroup = new THREE.Group();
const sensorGroup = new THREE.Group();
scene.add(personGroup, sensorSkeletonGroup, sensorGroup);

function resize() {
  const w = container.clientWidth || 1;
  const h = container.clientHeight || 1;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  state.dirty = true;
}
window.addEventListener("resize", resize);
resize();

// --- helpers -------------------------------------------------------------------------------------------------------
const Y_AXIS = new THREE.Vector3(0, 1, 0);

function point(p) {
  return Array.isArray(p) && p.length === 3 && p.every((v) => typeof v === "number") ? p : null;
}

function sensorColour(id) {
  const ids = (state.latest?.sensors ?? []).map((s) => s.id).sort();
  const index = Math.max(0, ids.indexOf(id));
  return SENSOR_COLOURS[index % SENSOR_COLOURS.length];
}

function hex(colour) {
  return "#" + colour.toString(16).padStart(6, "0");
}

// --- fused persons: mannequin and plain skeleton -------------------------------------------------------------------
const unitCylinder = new THREE.CylinderGeometry(1, 1, 1, 14);
const unitSphere = new THREE.SphereGeometry(1, 18, 12);
const persons = new Map(); // person id -> {group, limbs, joints, head, lines}

function makePerson(id) {
  const colour = PERSON_COLOURS[persons.size % PERSON_COLOURS.length];
  const skin = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.7, metalness: 0.05 });
  const jointSkin = new THREE.MeshStandardMaterial({ color: 0x8c98a8, roughness: 0.6 });
  const group = new THREE.Group();
  const mannequin = new THREE.Group();
  const limbs = state.bones.map(() => {
    const mesh = new THREE.Mesh(unitCylinder, skin);
    mannequin.add(mesh);
    return mesh;
  });
  const joints = state.jointNames.map(() => {
    const mesh = new THREE.Mesh(unitSphere, jointSkin);
    mannequin.add(mesh);
    return mesh;
  });
  const head = new THREE.Mesh(unitSphere, skin);
  head.scale.setScalar(HEAD_RADIUS);
  mannequin.add(head);
  const plain = new THREE.Group();
  const lineGeometry = new THREE.BufferGeometry();
  lineGeometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(state.bones.length * 6), 3));
  const lines = new THREE.LineSegments(lineGeometry, new THREE.LineBasicMaterial({ color: colour }));
  plain.add(lines);
  const dots = new THREE.Points(
    new THREE.BufferGeometry().setAttribute("position",
      new THREE.BufferAttribute(new Float32Array(state.jointNames.length * 3), 3)),
    new THREE.PointsMaterial({ color: 0xffffff, size: 0.04 }));
  plain.add(dots);
  group.add(mannequin, plain);
  personGroup.add(group);
  const person = { id, group, mannequin, plain, limbs, joints, head, lines, dots };
  persons.set(id, person);
  return person;
}

const _a = new THREE.Vector3();
const _b = new THREE.Vector3();
const _d = new THREE.Vector3();

function updatePerson(person, joints) {
  const mannequinOn = document.getElementById("show-mannequin").checked;
  person.mannequin.visible = mannequinOn;
  person.plain.visible = !mannequinOn;
  const linePositions = person.lines.geometry.attributes.position;
  state.bones.forEach(([parent, child], k) => {
    const p = point(joints[parent]);
    const c = point(joints[child]);
    const mesh = person.limbs[k];
    if (!p || !c) {
      mesh.visible = false;
      linePositions.setXYZ(2 * k, 0, 0, 0);
      linePositions.setXYZ(2 * k + 1, 0, 0, 0);
      return;
    }
    _a.fromArray(p);
    _b.fromArray(c);
    _d.subVectors(_b, _a);
    const length = _d.length();
    const radius = BONE_RADIUS[state.jointNames[child]] ?? 0.04;
    mesh.visible = length > 1e-4;
    mesh.position.addVectors(_a, _b).multiplyScalar(0.5);
    mesh.quaternion.setFromUnitVectors(Y_AXIS, _d.normalize());
    mesh.scale.set(radius, length, radius);
    linePositions.setXYZ(2 * k, p[0], p[1], p[2]);
    linePositions.setXYZ(2 * k + 1, c[0], c[1], c[2]);
  });
  linePositions.needsUpdate = true;
  const dotPositions = person.dots.geometry.attributes.position;
  joints.forEach((j, i) => {
    const q = point(j);
    const mesh = person.joints[i];
    mesh.visible = !!q;
    if (q) {
      const child = state.bones.findIndex(([, c]) => c === i);
      const radius = child >= 0 ? BONE_RADIUS[state.jointNames[i]] ?? 0.04 : 0.1;
      mesh.position.fromArray(q);
      mesh.scale.setScalar(Math.min(radius * 1.1, 0.12));
      dotPositions.setXYZ(i, q[0], q[1], q[2]);
    }
  });
  dotPositions.needsUpdate = true;
  const head = point(joints[state.jointNames.indexOf("Head")]);
  person.head.visible = !!head;
  if (head) person.head.position.fromArray(head);
}

// --- each sensor's own skeletons and the sensors themselves --------------------------------------------------------
const sensorSkeletons = new Map(); // sensor id -> LineSegments (all its bodies)
const frusta = new Map(); // sensor id -> Group

// Each sensor's field of view (horizontal, vertical degrees) as its node told the hub (/api/sensors, polled with the
// status); a Kinect v2's until the hub says.
const DEFAULT_FOV_DEG = [70.6, 60.0];
const sensorFov = new Map(); // sensor id -> [h, v]

function frustumGeometry([hDeg, vDeg]) {
  // A pyramid opening along the sensor's +Z with the sensor's field of view, 0.4 m deep.
  const z = 0.4, x = Math.tan((hDeg / 2) * (Math.PI / 180)) * z, y = Math.tan((vDeg / 2) * (Math.PI / 180)) * z;
  const corners = [[x, y, z], [-x, y, z], [-x, -y, z], [x, -y, z]];
  const v = [];
  for (const c of corners) v.push(0, 0, 0, ...c);
  for (let i = 0; i < 4; i++) v.push(...corners[i], ...corners[(i + 1) % 4]);
  return new THREE.BufferGeometry().setAttribute("position", new THREE.BufferAttribute(new Float32Array(v), 3));
}

function updateSensors(sensors) {
  const showSkeletons = document.getElementById("show-sensor-skeletons").checked;
  const showSensors = document.getElementById("show-sensors").checked;
  sensorSkeletonGroup.visible = showSkeletons;
  sensorGroup.visible = showSensors;
  const seen = new Set();
  for (const sensor of sensors) {
    seen.add(sensor.id);
    const colour = sensorColour(sensor.id);
    // Frustum from world_from_sensor (row-major 4x4, null while uncalibrated).
    let frustum = frusta.get(sensor.id);
    if (!frustum) {
      frustum = new THREE.Group();
      frustum.matrixAutoUpdate = false;
      const material = new THREE.LineBasicMaterial({ color: colour });
      frustum.userData.fov = DEFAULT_FOV_DEG;
      frustum.userData.pyramid = new THREE.LineSegments(frustumGeometry(DEFAULT_FOV_DEG), material);
      frustum.add(frustum.userData.pyramid);
      const body = new THREE.Mesh(new THREE.BoxGeometry(0.25, 0.06, 0.06),
        new THREE.MeshStandardMaterial({ color: colour }));
      frustum.add(body);
      sensorGroup.add(frustum);
      frusta.set(sensor.id, frustum);
    }
    const fov = sensorFov.get(sensor.id) ?? DEFAULT_FOV_DEG;
    if (fov[0] !== frustum.userData.fov[0] || fov[1] !== frustum.userData.fov[1]) {
      frustum.userData.pyramid.geometry.dispose();
      frustum.userData.pyramid.geometry = frustumGeometry(fov);
      frustum.userData.fov = fov;
    }
    const m = sensor.world_from_sensor;
    const valid = Array.isArray(m) && m.flat().every((v) => typeof v === "number");
    frustum.visible = valid;
    if (valid) {
      frustum.matrix.set(...m.flat());
      frustum.matrixWorldNeedsUpdate = true;
    }
    // This sensor's skeletons in the world frame.
    let lines = sensorSkeletons.get(sensor.id);
    const bodies = sensor.skeletons ?? [];
    const needed = Math.max(1, bodies.length) * state.bones.length * 6;
    if (!lines || lines.geometry.attributes.position.array.length < needed) {
      if (lines) { sensorSkeletonGroup.remove(lines); lines.geometry.dispose(); }
      const geometry = new THREE.BufferGeometry();
      geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(needed), 3));
      lines = new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: colour }));
      lines.frustumCulled = false;
      sensorSkeletonGroup.add(lines);
      sensorSkeletons.set(sensor.id, lines);
    }
    const positions = lines.geometry.attributes.position;
    let n = 0;
    for (const body of bodies) {
      for (const [parent, child] of state.bones) {
        const p = point(body.joints_m[parent]);
        const c = point(body.joints_m[child]);
        if (!p || !c) continue;
        positions.setXYZ(n++, p[0], p[1], p[2]);
        positions.setXYZ(n++, c[0], c[1], c[2]);
      }
    }
    lines.geometry.setDrawRange(0, n);
    positions.needsUpdate = true;
  }
  for (const [id, frustum] of frusta) if (!seen.has(id)) { sensorGroup.remove(frustum); frusta.delete(id); }
  for (const [id, lines] of sensorSkeletons) if (!seen.has(id)) { sensorSkeletonGroup.remove(lines); sensorSkeletons.delete(id); }
}

// --- the floor: a little below the lowest foot of the last few seconds --------------------------------------------
function updateFloor(personsIn) {
  const feet = ["FootLeft", "FootRight", "AnkleLeft", "AnkleRight"].map((n) => state.jointNames.indexOf(n));
  let lowest = Infinity;
  for (const p of personsIn) for (const f of feet) { const q = point(p.joints_m[f]); if (q) lowest = Math.min(lowest, q[1]); }
  if (lowest < Infinity) {
    state.footHeights.push(lowest);
    if (state.footHeights.length > FLOOR_HISTORY) state.footHeights.shift();
    grid.position.y = Math.min(...state.footHeights) - 0.03;
  }
}

// --- the panel -----------------------------------------------------------------------------------------------------
const sensorsPanel = document.getElementById("sensors");
const panels = new Map(); // sensor id -> element

function number(v, digits = 1) {
  return typeof v === "number" ? v.toFixed(digits) : "–";
}

function updatePanel(sensors) {
  if (sensors.length && sensorsPanel.querySelector(".empty")) sensorsPanel.innerHTML = "";
  const seen = new Set();
  for (const s of sensors) {
    seen.add(s.id);
    let el = panels.get(s.id);
    if (!el) {
      el = document.createElement("article");
      el.className = "sensor";
      el.dataset.sensor = s.id;
      el.innerHTML = `
        <h2><span class="id"></span><span><span class="badge lead">lead</span> <span class="badge reference">reference</span> <span class="badge mirrored">mirrored</span></span></h2>
        <dl>
          <dt>rank upper / lower</dt><dd class="rank"></dd>
          <dt>alpha / beta</dt><dd class="angles"></dd>
          <dt>calibration</dt><dd class="calibration"></dd>
          <dt>residual</dt><dd class="residual"></dd>
        </dl>
        <button type="button" class="recalibrate">Recalibrate</button>`;
      el.querySelector(".id").textContent = s.id;
      el.querySelector(".recalibrate").addEventListener("click", () => recalibrate(s.id));
      sensorsPanel.appendChild(el);
      panels.set(s.id, el);
    }
    el.style.setProperty("--sensor-colour", hex(sensorColour(s.id)));
    el.querySelector(".rank").textContent = `${s.rank_upper} / ${s.rank_lower}`;
    el.querySelector(".angles").textContent = `${number(s.alpha_deg)}° / ${number(s.beta_deg)}°`;
    const cal = el.querySelector(".calibration");
    cal.textContent = s.calibration?.state ?? "–";
    cal.className = `calibration cal-${s.calibration?.state ?? "uncalibrated"}`;
    el.querySelector(".residual").textContent =
      typeof s.calibration?.residual_mm === "number" ? `${s.calibration.residual_mm.toFixed(1)} mm` : "–";
    el.querySelector(".lead").classList.toggle("on", !!s.lead);
    el.querySelector(".reference").classList.toggle("on", !!s.reference);
    el.querySelector(".mirrored").classList.toggle("on", !!s.mirrored);
  }
  for (const [id, el] of panels) if (!seen.has(id)) { el.remove(); panels.delete(id); }
}

// --- controls: recalibrate, record -------------------------------------------------------------------------------
const messageEl = document.getElementById("message");
const recordButton = document.getElementById("record");

// A hub with a token (docs/security.md) needs it for changes, and for reads too with protect_reads: open the
// viewer as http://HUB:8600/?token=TOKEN. The token stays in this page; it is never put in a link.
const token = new URLSearchParams(location.search).get("token");
const authHeaders = token ? { Authorization: `Bearer ${token}` } : {};

async function post(path, body) {
  const response = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", ...authHeaders },
    body: JSON.stringify(body),
  });
  const data = await response.json().catch(() => ({}));
  if (response.status === 401 && !token) throw new Error("this hub needs its token: open the viewer as /?token=TOKEN");
  if (!response.ok) throw new Error(typeof data.detail === "string" ? data.detail : `HTTP ${response.status}`);
  return data;
}

async function recalibrate(sensorId) {
  try {
    await post("/api/calibration/reset", sensorId ? { sensor_id: sensorId } : {});
    messageEl.textContent = sensorId ? `recalibrating ${sensorId}` : "recalibrating all sensors";
  } catch (error) {
    messageEl.textContent = `recalibrate failed: ${error.message}`;
  }
}

function showRecording(id) {
  state.recording = id;
  recordButton.dataset.recording = id ? "true" : "false";
  recordButton.textContent = id ? `Stop recording (${id})` : "Start recording";
}

recordButton.addEventListener("click", async () => {
  try {
    const info = await post("/api/recordings", { action: state.recording ? "stop" : "start" });
    showRecording(info.state === "recording" ? info.id : null);
    messageEl.textContent = info.state === "recording" ? `recording ${info.id}` : `saved ${info.id} (${info.size_bytes} bytes)`;
  } catch (error) {
    messageEl.textContent = `recording: ${error.message}`;
  }
});
document.getElementById("recalibrate-all").addEventListener("click", () => recalibrate(null));
for (const id of ["show-mannequin", "show-sensor-skeletons", "show-sensors"]) {
  document.getElementById(id).addEventListener("change", () => { state.dirty = true; applyTick(); });
}

async function pollStatus() {
  try {
    const response = await fetch("/api/status", { headers: authHeaders });
    if (response.ok) showRecording((await response.json()).recording ?? null);
    else if (response.status === 401 || response.status === 403) {
      messageEl.textContent = token ? "the hub refused this page's token" : "this hub needs its token: open the viewer as /?token=TOKEN";
      return;
    }
    const sensors = await fetch("/api/sensors", { headers: authHeaders });
    if (sensors.ok) {
      for (const s of await sensors.json()) {
        const fov = s.fov_deg;
        if (Array.isArray(fov) && fov.length === 2 && fov.every((d) => Number.isFinite(d) && d > 0 && d < 180)) {
          sensorFov.set(s.id, fov);
        }
      }
    }
  } catch {
    // the hub is away; the WebSocket status says so
  }
}
setInterval(pollStatus, 2000);
pollStatus();

// --- the stream ----------------------------------------------------------------------------------------------------
const connectionEl = document.getElementById("connection");
let reconnectMs = 250;

function setConnection(text, cls) {
  connectionEl.textContent = text;
  connectionEl.className = cls;
}

function applyTick() {
  const message = state.latest;
  if (!message) return;
  const present = new Set();
  for (const p of message.persons) {
    present.add(p.id);
    updatePerson(persons.get(p.id) ?? makePerson(p.id), p.joints_m);
  }
  for (const [id, person] of persons) if (!present.has(id)) { personGroup.remove(person.group); persons.delete(id); }
  updateSensors(message.sensors);
  updateFloor(message.persons);
  if (!state.targetSet && message.persons.length) {
    const root = point(message.persons[0].joints_m[state.jointNames.indexOf("Spine")]);
    if (root) {
      // Look at the first person from behind the reference sensor (the origin), a little to the side and above.
      controls.target.fromArray(root);
      const back = new THREE.Vector3(-root[0], 0, -root[2]);
      if (back.lengthSq() < 1e-6) back.set(0, 0, -1);
      back.normalize();
      const side = new THREE.Vector3().crossVectors(back, Y_AXIS).multiplyScalar(1.6);
      camera.position.set(root[0], root[1], root[2]).addScaledVector(back, 4.2).add(side).add(new THREE.Vector3(0, 1.3, 0));
      controls.update();
      state.targetSet = true;
    }
  }
  updatePanel(message.sensors);
  document.getElementById("persons").textContent = String(message.persons.length);
  document.getElementById("seq").textContent = String(message.seq);
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const tokenQuery = token ? `&token=${encodeURIComponent(token)}` : "";
  const ws = new WebSocket(`${scheme}://${location.host}/ws/skeleton?sensors=1${tokenQuery}`);
  setConnection("connecting", "state-connecting");
  ws.onopen = () => { state.connected = true; reconnectMs = 250; setConnection("connected", "state-open"); };
  ws.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "hello") {
      state.jointNames = message.joints;
      state.bones = message.bones;
      for (const person of persons.values()) personGroup.remove(person.group);
      persons.clear();
    } else if (message.type === "skeleton" && state.bones.length) {
      state.latest = message;
      state.lastSeq = message.seq;
      state.ticks += 1;
      state.tickTimes.push(performance.now());
      state.dirty = true;
    } else if (message.type === "error") {
      messageEl.textContent = message.detail;
    }
  };
  ws.onclose = () => {
    state.connected = false;
    setConnection(`disconnected, retrying in ${(reconnectMs / 1000).toFixed(1)} s`, "state-closed");
    setTimeout(connect, reconnectMs);
    reconnectMs = Math.min(reconnectMs * 2, RECONNECT_MAX_MS);
  };
}
connect();

// --- the render loop -----------------------------------------------------------------------------------------------
function rate(times, now) {
  while (times.length && now - times[0] > 1000) times.shift();
  return times.length;
}

function render(now) {
  requestAnimationFrame(render);
  controls.update();
  if (state.dirty) {
    applyTick();
    state.dirty = false;
  }
  renderer.render(scene, camera);
  state.frames += 1;
  state.frameTimes.push(now);
  if (state.frames % 10 === 0) {
    document.getElementById("fps").textContent = String(rate(state.frameTimes, now));
    document.getElementById("tick-rate").textContent = String(rate(state.tickTimes, performance.now()));
  }
}
requestAnimationFrame(render);

// For tests and tools: what the page has drawn (no secrets here, only what the stream carries).
window.mocapViewer = {
  get frames() { return state.frames; },
  get ticks() { return state.ticks; },
  get seq() { return state.lastSeq; },
  get connected() { return state.connected; },
  get persons() { return (state.latest?.persons ?? []).map((p) => ({ id: p.id, joints_m: p.joints_m })); },
  get sensors() { return [...panels.keys()]; },
  get floorY() { return grid.position.y; },
  get frusta() { return Object.fromEntries([...frusta].map(([id, f]) => [id, f.userData.fov])); },
};
