// FuseMap map viewer: the jobs, and a job's object map in 3D (three.js, vendored), live while the
// job runs (server-sent events from /jobs/{id}/map/events). Every URL is relative to the page's
// <base>, so the page works under any prefix the API is served at.
//
// window.fusemapViewer exposes the state a test reads: ready, jobId, drawn (objects drawn after
// the filters), total, webgl; #viewport carries data-drawn-objects and data-total-objects.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';
import { CSS2DRenderer, CSS2DObject } from 'three/addons/CSS2DRenderer.js';

const $ = (id) => document.getElementById(id);
const api = (path) => new URL(path, document.baseURI).toString();
const CLASSES = window.FUSEMAP_CLASSES || [];            // [[name, "#rrggbb"], ...] in class-list order
const CLASS_NAMES = CLASSES.map((c) => c[0]);
const CLASS_HEX = Object.fromEntries(CLASSES);
const BRANCH_HEX = { '2d': '#4fc3f7', '3d': '#ffb74d', both: '#ce93d8' };
const EVAL_HEX = { matched: '#66bb6a', missed: '#ff5252', false_positive: '#ff5252', group: '#9aa1ad' };
const TRAJECTORY_HEX = '#ffd54f';
const GT_HEX = '#b8bec8';                                 // ground-truth boxes the map matched
const SELECTED_HEX = '#00e5ff';
const ENDED = new Set(window.FUSEMAP_ENDED_STATES || []);   // the job states that are for good, as the API serves them
const CONFIDENT = 0.5;                                    // labels mode "confident": objects at least this probable

const viewer = window.fusemapViewer = {
  ready: false, settled: false, jobId: null, drawn: 0, total: 0, webgl: false, updates: 0, poses: 0, selected: null,
  sightLines: 0, errors: [],
};
window.addEventListener('error', (e) => viewer.errors.push(String(e.message || e)));
window.addEventListener('unhandledrejection', (e) => viewer.errors.push(String(e.reason && e.reason.message || e.reason)));

const state = {
  jobs: [], job: null, objects: new Map(), trajectory: new Map(), evaluation: null,
  selected: null, selectedDetail: null, events: null, framed: false, generation: 0,
  filter: { cls: '', minProb: 0 },
  show: { labels: 'confident', trajectory: true, gt: false },
};

async function getJSON(path) {
  const r = await fetch(api(path), { headers: { Accept: 'application/json' } });
  let body = null;
  try { body = await r.json(); } catch (e) { /* not JSON */ }
  if (!r.ok) {
    const err = new Error((body && body.error) || `${r.status} ${r.statusText}`);
    err.status = r.status;
    throw err;
  }
  return body;
}

function classHex(name) {
  if (CLASS_HEX[name]) return CLASS_HEX[name];
  let h = 0;
  for (const ch of String(name)) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
  return `hsl(${h % 360}, 60%, 55%)`;
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}

// -- the scene ----------------------------------------------------------------------------------
const viewport = $('viewport');
const scene = new THREE.Scene();
scene.background = new THREE.Color('#1b1e24');
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 500);
camera.up.set(0, 0, 1);                                   // the map frame is z-up
camera.position.set(-7, -9, 8);
let renderer = null;
try {
  renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  viewport.appendChild(renderer.domElement);
  viewer.webgl = true;
} catch (e) {
  $('status').textContent = 'WebGL is not available in this browser: the map cannot be drawn (' + e.message + ')';
}
const labelRenderer = new CSS2DRenderer();
labelRenderer.domElement.className = 'labels-layer';
viewport.appendChild(labelRenderer.domElement);
const controls = new OrbitControls(camera, renderer ? renderer.domElement : viewport);
controls.target.set(0, 0, 0.5);
controls.update();

scene.add(new THREE.HemisphereLight('#ffffff', '#40444c', 2.2));
const sun = new THREE.DirectionalLight('#ffffff', 1.4);
sun.position.set(3, -5, 10);
scene.add(sun);
const grid = new THREE.GridHelper(20, 20, '#4a505c', '#2f343d');
grid.rotation.x = Math.PI / 2;                            // into the xy plane (the floor)
scene.add(grid);
const axes = new THREE.AxesHelper(0.6);
scene.add(axes);

const groups = {
  objects: new THREE.Group(), gt: new THREE.Group(), links: new THREE.Group(),
  trajectory: new THREE.Group(), sight: new THREE.Group(),
};
for (const g of Object.values(groups)) scene.add(g);
const unitBox = new THREE.BoxGeometry(1, 1, 1);
const unitEdges = new THREE.EdgesGeometry(unitBox);

let dirty = true;
const redraw = () => { dirty = true; };
controls.addEventListener('change', redraw);

function resize() {
  const w = viewport.clientWidth, h = viewport.clientHeight;
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
  if (renderer) renderer.setSize(w, h);
  labelRenderer.setSize(w, h);
  redraw();
}
window.addEventListener('resize', resize);
resize();

function loop() {
  requestAnimationFrame(loop);
  if (!dirty) return;
  dirty = false;
  if (renderer) renderer.render(scene, camera);
  labelRenderer.render(scene, camera);
}
loop();

// -- objects ------------------------------------------------------------------------------------
function objectView(o) {
  const color = new THREE.Color(classHex(o.class));
  const fill = new THREE.Mesh(unitBox, new THREE.MeshLambertMaterial({ color, transparent: true, depthWrite: false }));
  const edges = new THREE.LineSegments(unitEdges, new THREE.LineBasicMaterial({ color, transparent: true }));
  const group = new THREE.Group();
  group.add(fill, edges);
  const div = document.createElement('div');
  div.className = 'label3d';
  const label = new CSS2DObject(div);
  group.add(label);
  fill.userData.objectId = o.id;
  group.userData = { fill, edges, label, div };
  groups.objects.add(group);
  return group;
}

function placeObject(o) {
  const v = o.view || (o.view = objectView(o));
  const { fill, edges, label, div } = v.userData;
  const color = new THREE.Color(classHex(o.class));
  fill.material.color.copy(color);
  const p = Math.min(1, Math.max(0, o.probability));        // the less probable, the fainter
  fill.material.opacity = 0.1 + 0.6 * p;
  edges.material.opacity = 0.35 + 0.65 * p;
  v.position.set(...o.centroid);
  fill.scale.set(...o.extent.map((e) => Math.max(e, 0.01)));
  edges.scale.copy(fill.scale);
  label.position.set(0, 0, o.extent[2] / 2 + 0.06);
  div.style.borderLeftColor = classHex(o.class);
  div.textContent = `${o.class} ${o.probability.toFixed(2)}`;
}

function removeObject(o) {
  if (!o.view) return;
  groups.objects.remove(o.view);
  o.view.userData.fill.material.dispose();
  o.view.userData.edges.material.dispose();
  o.view.userData.label.element.remove();
  o.view = null;
}

function setObjects(list) {
  for (const o of state.objects.values()) removeObject(o);
  state.objects.clear();
  for (const o of list) { state.objects.set(o.id, o); placeObject(o); }
  refresh();
}

function applyUpdate(u) {
  for (const id of u.removed || []) {
    const o = state.objects.get(id);
    if (o) { removeObject(o); state.objects.delete(id); }
    if (state.selected === id) select(null);
  }
  for (const c of u.changed || []) {
    const o = state.objects.get(c.id);
    if (o) { c.view = o.view; }
    state.objects.set(c.id, c);
    placeObject(c);
  }
  if (u.pose) state.trajectory.set(u.pose.seq, u.pose);
  viewer.updates += 1;
  refresh();
}

function passes(o) {
  const f = state.filter;
  return (!f.cls || o.class === f.cls) && o.probability >= f.minProb;
}

function evalStatus(id) {
  const e = state.evaluation;
  return e && e.byObject ? (e.byObject.get(id) || null) : null;
}

function styleObjects() {
  let drawn = 0;
  const gtOn = state.show.gt && state.evaluation;
  for (const o of state.objects.values()) {
    const visible = passes(o);
    const v = o.view;
    v.visible = visible;
    const mode = state.show.labels;
    v.userData.label.visible = visible && (mode === 'all' || (mode === 'confident' && o.probability >= CONFIDENT) ||
                                           o.id === state.selected);
    v.userData.label.element.style.display = v.userData.label.visible ? '' : 'none';
    const ev = gtOn ? evalStatus(o.id) : null;
    v.userData.edges.material.color.set(ev ? EVAL_HEX[ev.status] : classHex(o.class));
    v.userData.edges.material.opacity = 0.35 + 0.65 * Math.min(1, Math.max(0, o.probability));
    v.userData.div.classList.toggle('fp', !!(ev && ev.status === 'false_positive'));
    if (o.id === state.selected) {
      v.userData.edges.material.color.set(SELECTED_HEX);
      v.userData.edges.material.opacity = 1;
    }
    if (visible) drawn += 1;
  }
  viewer.drawn = drawn;
  viewer.total = state.objects.size;
  viewport.dataset.drawnObjects = String(drawn);
  viewport.dataset.totalObjects = String(state.objects.size);
  $('counts').textContent = `${drawn} of ${state.objects.size} objects drawn`;
}

function updateClassOptions() {
  const sel = $('class-filter');
  const counts = new Map();
  for (const o of state.objects.values()) counts.set(o.class, (counts.get(o.class) || 0) + 1);
  const names = [...counts.keys()].sort((a, b) => counts.get(b) - counts.get(a) || a.localeCompare(b));
  if (state.filter.cls && !counts.has(state.filter.cls)) names.push(state.filter.cls);
  const want = ['', ...names].join('\n');
  if (sel.dataset.options !== want || sel.dataset.counts !== JSON.stringify([...counts])) {
    sel.innerHTML = `<option value="">all classes (${state.objects.size})</option>` +
      names.map((n) => `<option value="${esc(n)}">${esc(n)} (${counts.get(n) || 0})</option>`).join('');
    sel.value = state.filter.cls;
    sel.dataset.options = want;
    sel.dataset.counts = JSON.stringify([...counts]);
  }
}

// -- ground truth -------------------------------------------------------------------------------
function clearGroup(g) {
  for (const c of [...g.children]) {
    g.remove(c);
    if (c.geometry && c.geometry !== unitEdges && c.geometry !== unitBox) c.geometry.dispose();
    if (c.material) c.material.dispose();
  }
}

function drawGroundTruth() {
  clearGroup(groups.gt);
  clearGroup(groups.links);
  const e = state.evaluation;
  const on = state.show.gt && e;
  groups.gt.visible = groups.links.visible = !!on;
  if (!on) return;
  const linkPoints = [];
  for (const g of e.ground_truth) {
    if (state.filter.cls && g.class !== state.filter.cls) continue;
    const missed = g.status === 'missed';
    const mat = missed
      ? new THREE.LineDashedMaterial({ color: EVAL_HEX.missed, dashSize: 0.08, gapSize: 0.06 })
      : new THREE.LineBasicMaterial({ color: GT_HEX, transparent: true, opacity: 0.7 });
    const box = new THREE.LineSegments(unitEdges.clone(), mat);
    box.position.set(...g.centroid);
    box.scale.set(...g.extent.map((x) => Math.max(x, 0.01)));
    if (missed) box.computeLineDistances();
    groups.gt.add(box);
    const o = g.object_id != null ? state.objects.get(g.object_id) : null;
    if (o && passes(o)) linkPoints.push(new THREE.Vector3(...g.centroid), new THREE.Vector3(...o.centroid));
  }
  if (linkPoints.length) {
    const geo = new THREE.BufferGeometry().setFromPoints(linkPoints);
    groups.links.add(new THREE.LineSegments(geo, new THREE.LineBasicMaterial({ color: EVAL_HEX.matched })));
  }
}

function renderLegend() {
  const e = state.evaluation;
  const items = [];
  if (state.show.gt && e) {
    const n = (list, s) => list.filter((x) => x.status === s).length;
    items.push(`<span><i class="swatch line" style="border-color:${GT_HEX}"></i>ground truth, matched ${n(e.ground_truth, 'matched')}</span>`);
    items.push(`<span><i class="swatch dashed" style="border-color:${EVAL_HEX.missed}"></i>missed ${n(e.ground_truth, 'missed')}</span>`);
    items.push(`<span><i class="swatch line" style="border-color:${EVAL_HEX.matched}"></i>object matched ${n(e.objects, 'matched')}</span>`);
    items.push(`<span><i class="swatch line" style="border-color:${EVAL_HEX.false_positive}"></i>false positive ${n(e.objects, 'false_positive')}</span>`);
  }
  if (state.show.trajectory && state.trajectory.size) {
    items.push(`<span><i class="swatch line" style="border-color:${TRAJECTORY_HEX}"></i>camera, ${state.trajectory.size} frames</span>`);
  }
  const counts = new Map();
  for (const o of state.objects.values()) if (passes(o)) counts.set(o.class, (counts.get(o.class) || 0) + 1);
  for (const [name, n] of [...counts].sort((a, b) => b[1] - a[1])) {
    items.push(`<span><i class="swatch" style="background:${classHex(name)}"></i>${esc(name)} ${n}</span>`);
  }
  $('legend').innerHTML = items.join('');
}

// -- trajectory and provenance ------------------------------------------------------------------
function drawTrajectory() {
  clearGroup(groups.trajectory);
  groups.trajectory.visible = state.show.trajectory;
  const poses = [...state.trajectory.values()].sort((a, b) => a.seq - b.seq);
  viewer.poses = poses.length;
  if (!poses.length) return;
  const pts = poses.map((p) => new THREE.Vector3(...p.position));
  const line = new THREE.Line(new THREE.BufferGeometry().setFromPoints(pts), new THREE.LineBasicMaterial({ color: TRAJECTORY_HEX }));
  groups.trajectory.add(line);
  const dots = new THREE.Points(new THREE.BufferGeometry().setFromPoints(pts),
    new THREE.PointsMaterial({ color: TRAJECTORY_HEX, size: 4, sizeAttenuation: false }));
  groups.trajectory.add(dots);
  groups.trajectory.add(frustum(poses[poses.length - 1], TRAJECTORY_HEX, 0.35));
}

function frustum(pose, color, size) {
  // the camera's optical frame: x right, y down, z forward (OpenCV)
  const T = new THREE.Matrix4();
  const m = pose.T_map_cam;
  T.set(m[0][0], m[0][1], m[0][2], m[0][3], m[1][0], m[1][1], m[1][2], m[1][3],
        m[2][0], m[2][1], m[2][2], m[2][3], 0, 0, 0, 1);
  const w = size * 0.6, h = size * 0.45, d = size;
  const c = [[0, 0, 0], [-w, -h, d], [w, -h, d], [w, h, d], [-w, h, d]].map((p) => new THREE.Vector3(...p).applyMatrix4(T));
  const seg = [0, 1, 0, 2, 0, 3, 0, 4, 1, 2, 2, 3, 3, 4, 4, 1].map((i) => c[i]);
  return new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(seg), new THREE.LineBasicMaterial({ color }));
}

function drawSightLines() {
  clearGroup(groups.sight);
  viewer.sightLines = 0;
  const d = state.selectedDetail;
  const o = d && state.objects.get(d.id);
  if (!o || !d.provenance) return;
  const byBranch = {};
  const seen = new Set();
  for (const s of d.provenance.sightings) {
    const pose = state.trajectory.get(s.seq);
    if (!pose || seen.has(`${s.seq} ${s.branch}`)) continue;
    seen.add(`${s.seq} ${s.branch}`);
    (byBranch[s.branch || 'unknown'] ||= []).push(new THREE.Vector3(...pose.position), new THREE.Vector3(...o.centroid));
    viewer.sightLines += 1;
  }
  for (const [branch, pts] of Object.entries(byBranch)) {
    const mat = new THREE.LineBasicMaterial({ color: BRANCH_HEX[branch] || '#9aa1ad', transparent: true, opacity: 0.7 });
    groups.sight.add(new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(pts), mat));
  }
}

function refresh() {
  styleObjects();
  updateClassOptions();
  drawGroundTruth();
  drawTrajectory();
  drawSightLines();
  renderLegend();
  redraw();
}

// -- framing ------------------------------------------------------------------------------------
function frameAll() {
  const box = new THREE.Box3();
  for (const o of state.objects.values()) {
    box.expandByPoint(new THREE.Vector3(...o.centroid.map((c, i) => c - o.extent[i] / 2)));
    box.expandByPoint(new THREE.Vector3(...o.centroid.map((c, i) => c + o.extent[i] / 2)));
  }
  for (const p of state.trajectory.values()) box.expandByPoint(new THREE.Vector3(...p.position));
  if (box.isEmpty()) return false;
  const center = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  const radius = Math.max(size.x, size.y, size.z * 2, 2) * 0.62;
  const dist = radius / Math.tan((camera.fov * Math.PI) / 360);
  controls.target.copy(center);
  camera.position.copy(center).add(new THREE.Vector3(-0.45, -0.78, 0.75).normalize().multiplyScalar(dist));
  camera.near = dist / 100;
  camera.far = dist * 20;
  camera.updateProjectionMatrix();
  controls.update();
  redraw();
  return true;
}

// -- picking ------------------------------------------------------------------------------------
const raycaster = new THREE.Raycaster();
const pointer = new THREE.Vector2();

function pick(ev) {
  const r = viewport.getBoundingClientRect();
  pointer.set(((ev.clientX - r.left) / r.width) * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
  raycaster.setFromCamera(pointer, camera);
  const fills = [];
  for (const o of state.objects.values()) if (o.view && o.view.visible) fills.push(o.view.userData.fill);
  const hits = raycaster.intersectObjects(fills, false);
  if (!hits.length) return null;
  // the smallest box hit, so an object inside a larger one can be picked
  hits.sort((a, b) => volume(a.object) - volume(b.object));
  return state.objects.get(hits[0].object.userData.objectId) || null;
}
const volume = (m) => m.scale.x * m.scale.y * m.scale.z;

let hoverPending = null;
viewport.addEventListener('pointermove', (ev) => {
  if (hoverPending) return;
  hoverPending = requestAnimationFrame(() => {
    hoverPending = null;
    const o = pick(ev);
    const tip = $('tooltip');
    if (!o) { tip.hidden = true; viewport.style.cursor = ''; return; }
    const ev2 = state.show.gt ? evalStatus(o.id) : null;
    tip.innerHTML = `<b style="color:${classHex(o.class)}">${esc(o.class)}</b> p=${o.probability.toFixed(2)}` +
      ` · ${o.observations} observations · #${o.id}` + (ev2 ? ` · ${ev2.status.replace('_', ' ')}` : '');
    const r = viewport.getBoundingClientRect();
    tip.style.left = `${ev.clientX - r.left + 14}px`;
    tip.style.top = `${ev.clientY - r.top + 12}px`;
    tip.hidden = false;
    viewport.style.cursor = 'pointer';
  });
});
viewport.addEventListener('pointerleave', () => { $('tooltip').hidden = true; });

let downAt = null;
viewport.addEventListener('pointerdown', (ev) => { downAt = [ev.clientX, ev.clientY]; });
viewport.addEventListener('pointerup', (ev) => {
  if (!downAt || Math.hypot(ev.clientX - downAt[0], ev.clientY - downAt[1]) > 4) return;   // a drag, not a click
  const o = pick(ev);
  select(o ? o.id : null);
});

async function select(id) {
  state.selected = viewer.selected = id;
  state.selectedDetail = null;
  $('detail-section').hidden = id == null;
  refresh();
  if (id == null) return;
  const job = state.job.id;
  $('detail-title').textContent = `#${id}`;
  $('detail').innerHTML = '<span class="muted">loading…</span>';
  try {
    const d = await getJSON(`jobs/${job}/map/objects/${id}`);
    if (state.selected !== id || state.job.id !== job) return;
    state.selectedDetail = d;
    renderDetail(d);
    drawSightLines();
    redraw();
  } catch (e) {
    $('detail').innerHTML = `<span class="error">${esc(e.message)}</span>`;
  }
}
$('detail-close').addEventListener('click', () => select(null));

function renderDetail(d) {
  const top = d.label_probs.map((p, i) => [CLASS_NAMES[i] || `class ${i}`, p])
    .filter(([n]) => n !== 'background').sort((a, b) => b[1] - a[1]).slice(0, 3);
  const prov = d.provenance || { branch_counts: {}, sightings: [] };
  const counts = prov.branch_counts || {};
  const total = Object.values(counts).reduce((a, b) => a + b, 0) || 1;
  const bars = ['2d', '3d', 'both'].map((b) =>
    `<div style="width:${(100 * (counts[b] || 0)) / total}%;background:${BRANCH_HEX[b]}"></div>`).join('');
  const ev = evalStatus(d.id);
  const frames = prov.sightings.map((s) =>
    `<span title="frame ${s.seq}: ${s.branch || 'branch unknown'}" style="background:${BRANCH_HEX[s.branch] || '#9aa1ad'}">${s.seq}</span>`).join('');
  const shown = prov.sightings.length < d.observations ? ` (the latest ${prov.sightings.length} of ${d.observations})` : '';
  $('detail').innerHTML = `<table>
    <tr><td>class</td><td><b style="color:${classHex(d.class)}">${esc(d.class)}</b> p=${d.probability.toFixed(3)}</td></tr>
    <tr><td>next best</td><td>${top.slice(1).map(([n, p]) => `${esc(n)} ${p.toFixed(3)}`).join(', ')}</td></tr>
    <tr><td>observations</td><td>${d.observations}, frames ${d.first_seq}–${d.last_seq}</td></tr>
    <tr><td>centroid</td><td>${d.centroid.map((x) => x.toFixed(2)).join(', ')} m</td></tr>
    <tr><td>extent</td><td>${d.extent.map((x) => x.toFixed(2)).join(' × ')} m</td></tr>
    ${ev ? `<tr><td>evaluation</td><td>${evalText(ev)}</td></tr>` : ''}
    <tr><td>seen by</td><td>${['2d', '3d', 'both'].map((b) =>
      `<span style="color:${BRANCH_HEX[b]}">${b} ${counts[b] || 0}</span>`).join(' · ')}
      <div class="bars">${bars}</div></td></tr>
  </table>
  <div class="small muted">frames that saw it${shown}, coloured by branch; lines in the view join each camera to it:</div>
  <div class="frames">${frames || '<span class="muted">none recorded</span>'}</div>`;
}

function evalText(ev) {
  if (ev.status === 'matched') {
    const g = state.evaluation.ground_truth[ev.gt_index];
    return `matched ${esc(g ? g.class : '')} (quality ${ev.pairwise.toFixed(2)}: label ${ev.label.toFixed(2)}, IoU ${ev.spatial.toFixed(2)})`;
  }
  if (ev.status === 'false_positive') return `<span style="color:${EVAL_HEX.false_positive}">false positive</span> (cost ${ev.cost.toFixed(2)})`;
  return 'inside a ground-truth group';
}

// -- the job ------------------------------------------------------------------------------------
function renderJobs() {
  const ul = $('jobs');
  const jobs = [...state.jobs].reverse();
  $('jobs-count').textContent = jobs.length ? `(${jobs.length})` : '';
  if (!jobs.length) { ul.innerHTML = '<li class="muted">no jobs yet: POST /jobs, or run <code>fusemap job</code></li>'; return; }
  ul.innerHTML = jobs.map((j) => `<li data-job="${esc(j.id)}" class="${state.job && state.job.id === j.id ? 'current' : ''}">
      <span class="src" title="${esc(j.id)} · ${esc(j.mode)}">${esc(j.source)} <span class="muted">${esc(j.mode)}</span></span>
      <span class="muted small" title="frames fused / in the source${j.frames.skipped ? ', and those skipped (keyframes, lag)' : ''}">${j.frames.fused}/${j.frames.total ?? '?'}${j.frames.skipped ? ` (${j.frames.skipped} skipped)` : ''}</span>
      <span class="badge ${esc(j.state)}">${esc(j.state)}</span></li>`).join('');
  for (const li of ul.querySelectorAll('li[data-job]')) li.addEventListener('click', () => openJob(li.dataset.job));
}

async function pollJobs() {
  try {
    state.jobs = (await getJSON('jobs')).jobs;
    renderJobs();
  } catch (e) {
    $('jobs').innerHTML = `<li class="error">${esc(e.message)}</li>`;
  }
}

function renderJob(j) {
  $('job-section').hidden = false;
  $('job-id').textContent = j.id;
  $('job-state').textContent = j.state;
  $('job-state').className = `badge ${j.state}`;
  if (j.source !== undefined) $('job-meta').textContent = `${j.source} · ${j.mode}`;
  const f = j.frames || {};
  const pct = f.total ? (100 * f.fused) / f.total : (ENDED.has(j.state) ? 100 : 0);
  $('progress-bar').style.width = `${Math.min(100, pct)}%`;
  $('progress-text').textContent = `${f.fused ?? 0} of ${f.total ?? '?'} frames fused (${f.sent ?? 0} sent)`;
  $('job-error').hidden = !j.error;
  $('job-error').textContent = j.error || '';
}

function renderScores() {
  const e = state.evaluation;
  if (!e) {
    $('scores').innerHTML = state.job && state.job.has_ground_truth === false
      ? '<span class="muted small">no ground truth for this source: no OMQ</span>' : '';
    return;
  }
  $('scores').innerHTML = `<div class="omq" title="Object Map Quality">OMQ ${e.OMQ.toFixed(3)}</div>
    <div class="parts">TP ${e.TP} · FP ${e.FP} · FN ${e.FN}<br>pairwise ${e.avg_pairwise.toFixed(2)} · label ${e.avg_label.toFixed(2)} ·
    spatial ${e.avg_spatial.toFixed(2)}${e.complete ? '' : ' · <i>map not complete</i>'}</div>`;
}

async function loadEvaluation(gen) {
  if (!state.job || !state.job.has_ground_truth) { state.evaluation = null; renderScores(); return; }
  try {
    const e = await getJSON(`jobs/${state.job.id}/evaluation/objects`);
    if (gen !== state.generation) return;
    e.byObject = new Map(e.objects.map((o) => [o.id, o]));
    state.evaluation = e;
  } catch (err) {
    if (gen !== state.generation) return;
    state.evaluation = null;
  }
  $('show-gt').disabled = !state.evaluation;
  $('gt-note').textContent = state.evaluation ? '' : '(none for this source)';
  renderScores();
  refresh();
  if (state.selectedDetail) renderDetail(state.selectedDetail);
}

async function loadMap(gen) {
  const id = state.job.id;
  const [objs, traj] = await Promise.all([
    getJSON(`jobs/${id}/map/objects`).catch((e) => (e.status === 503 ? { objects: [] } : Promise.reject(e))),
    getJSON(`jobs/${id}/trajectory`).catch((e) => (e.status === 503 ? { poses: [] } : Promise.reject(e))),
  ]);
  if (gen !== state.generation) return;
  state.trajectory = new Map(traj.poses.map((p) => [p.seq, p]));
  setObjects(objs.objects);
  if (!state.framed) state.framed = frameAll();
}

function closeEvents() {
  if (state.events) { state.events.close(); state.events = null; }
}

function follow(gen) {
  closeEvents();
  const es = new EventSource(api(`jobs/${state.job.id}/map/events`));
  state.events = es;
  let lastEval = 0;
  es.addEventListener('snapshot', (m) => {
    if (gen !== state.generation) return;
    const s = JSON.parse(m.data);
    state.trajectory = new Map(s.trajectory.map((p) => [p.seq, p]));
    setObjects(s.objects);
    if (!state.framed) state.framed = frameAll();
  });
  es.addEventListener('update', (m) => {
    if (gen !== state.generation) return;
    applyUpdate(JSON.parse(m.data));
    if (!state.framed) state.framed = frameAll();
  });
  es.addEventListener('progress', (m) => {
    if (gen !== state.generation) return;
    const p = JSON.parse(m.data);
    Object.assign(state.job, p);
    renderJob(state.job);
    const now = Date.now();
    if (now - lastEval > 4000 && state.job.has_ground_truth) { lastEval = now; loadEvaluation(gen); }
  });
  es.addEventListener('end', async () => {
    if (gen !== state.generation) return;
    closeEvents();
    await finishJob(gen);
  });
}

async function finishJob(gen) {
  // the map as the API serves it once the job has ended: what the page draws is what /map/objects says
  try {
    state.job = await getJSON(`jobs/${state.job.id}`);
    renderJob(state.job);
    await loadMap(gen);
    await loadEvaluation(gen);
  } catch (e) {
    $('status').textContent = e.message;
  }
  if (gen === state.generation) markReady();
}

function markReady() {
  viewer.ready = true;
  $('status').textContent = state.objects.size ? '' : 'no objects in this map yet';
  redraw();
}

async function openJob(id) {
  const gen = ++state.generation;
  closeEvents();
  viewer.ready = false;
  viewer.jobId = id;
  state.framed = false;
  state.evaluation = null;
  state.selected = null;
  state.selectedDetail = null;
  $('detail-section').hidden = true;
  const url = new URL(location.href);
  if (url.searchParams.get('job') !== id) url.searchParams.delete('object');
  url.searchParams.set('job', id);
  history.replaceState(null, '', url);
  $('status').textContent = 'loading…';
  try {
    state.job = await getJSON(`jobs/${id}`);
  } catch (e) {
    $('status').textContent = `job ${id}: ${e.message}`;
    return;
  }
  if (gen !== state.generation) return;
  renderJob(state.job);
  renderJobs();
  renderScores();
  $('show-gt').disabled = !state.job.has_ground_truth;
  $('gt-note').textContent = state.job.has_ground_truth ? '' : '(none for this source)';
  try {
    await loadMap(gen);
  } catch (e) {
    $('status').textContent = e.message;
  }
  if (gen !== state.generation) return;
  if (ENDED.has(state.job.state)) {
    await loadEvaluation(gen);
    markReady();
  } else {
    $('status').textContent = 'live: the map updates as frames are fused';
    loadEvaluation(gen);
    follow(gen);
    viewer.ready = true;
  }
}

// -- controls -----------------------------------------------------------------------------------
$('class-filter').addEventListener('change', (e) => { state.filter.cls = e.target.value; refresh(); });
$('min-prob').addEventListener('input', (e) => {
  state.filter.minProb = Number(e.target.value);
  $('min-prob-value').textContent = state.filter.minProb.toFixed(2);
  refresh();
});
$('labels-mode').addEventListener('change', (e) => { state.show.labels = e.target.value; refresh(); });
$('show-trajectory').addEventListener('change', (e) => { state.show.trajectory = e.target.checked; refresh(); });
$('show-gt').addEventListener('change', (e) => { state.show.gt = e.target.checked; refresh(); });

viewer.setFilter = ({ cls = state.filter.cls, minProb = state.filter.minProb } = {}) => {
  state.filter = { cls, minProb };
  $('class-filter').value = cls;
  $('min-prob').value = String(minProb);
  $('min-prob-value').textContent = minProb.toFixed(2);
  refresh();
  return viewer.drawn;
};
viewer.select = select;
viewer.frameAll = frameAll;
viewer.screenOf = (id) => {        // where an object's centre is on the screen (page pixels), if in view
  const o = state.objects.get(id);
  if (!o) return null;
  const p = new THREE.Vector3(...o.centroid).project(camera);
  const r = viewport.getBoundingClientRect();
  if (Math.abs(p.x) > 1 || Math.abs(p.y) > 1 || p.z > 1) return null;
  return { x: r.left + ((p.x + 1) / 2) * r.width, y: r.top + ((1 - p.y) / 2) * r.height };
};

(async function main() {
  // a link can carry the view: ?job=ID&class=chair&min=0.3&gt=1&labels=all&object=12
  const params = new URLSearchParams(location.search);
  if (params.get('gt') === '1') { state.show.gt = true; $('show-gt').checked = true; }
  if (['all', 'none', 'confident'].includes(params.get('labels'))) {
    state.show.labels = params.get('labels');
    $('labels-mode').value = state.show.labels;
  }
  if (params.get('trajectory') === '0') { state.show.trajectory = false; $('show-trajectory').checked = false; }
  const min = Number(params.get('min'));
  if (min > 0 && min <= 1) {
    state.filter.minProb = min;
    $('min-prob').value = String(min);
    $('min-prob-value').textContent = min.toFixed(2);
  }
  if (params.get('class')) state.filter.cls = params.get('class');
  await pollJobs();
  setInterval(pollJobs, 3000);
  const want = params.get('job') || (state.jobs.length ? state.jobs[state.jobs.length - 1].id : null);
  if (want) await openJob(want);
  else { $('status').textContent = 'no job to show yet'; viewer.ready = true; }
  const object = Number(params.get('object'));
  if (want && object && state.objects.has(object)) await select(object);
  viewer.settled = true;                                  // the link's view is in place
})();
