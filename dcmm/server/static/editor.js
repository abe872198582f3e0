// DCMM editor page logic (ES module). Talks to the JSON API of dcmm.server.app.
//
// State for tests and tooling lives in window.dcmmEditor:
//   {ready, info, current: {id, kind, label, frames, fps, keyFrames}, frame, playing, advanced,
//    keys: [{clip_id, clipLabel, frame, target_frame}], results: [summaries], timeline: [ids],
//    job: {id, status, iteration, max_iter, best_error, result_id}, interp: {a, b, t, requests, resultId},
//    ghosts: [{key, label, clip_id, source_frame, frame, visible, missing, warp_deg, error_before_deg,
//              error_after_deg, text, yaw_deg, offset}],
//    lastError, errors, setFrame(i), play(), pause(), show(id),
//    figureJoints(), ghostJoints(i): {joint: [x, y, z]} world positions of the figure / key i's ghost}
import * as THREE from 'three';
import { BVHLoader } from 'three/addons/loaders/BVHLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const ed = window.dcmmEditor;
const $ = (id) => document.getElementById(id);
const FRONT_VIEW = new THREE.Vector3(0.55, 0.35, 1).normalize();
const Y_AXIS = new THREE.Vector3(0, 1, 0);
const COLOR = '#ff9f43';
const KEY_COLOR = '#1dd1a1';
const GHOST_COLOR = '#6fb1ff';

// ------------------------------------------------------------------------------------------ API

function formatDetail(detail) {
  if (Array.isArray(detail)) {
    return detail.map((d) => `${(d.loc || []).filter((p) => p !== 'body').join('.')}: ${d.msg}`).join('; ');
  }
  return typeof detail === 'string' ? detail : JSON.stringify(detail);
}

// The client contract: every /api request but /api/info and /api/session carries this page's session
// token in the X-DCMM-Token header. The page gets it from GET /api/session (same origin only); on a
// server listening on the network that call needs the master token, which the URL `dcmm serve`
// prints carries in its fragment (#token=..., never sent to the server by the browser itself).
const session = { header: 'X-DCMM-Token', token: null };

function authHeaders() {
  return session.token ? { [session.header]: session.token } : {};
}

const SESSION_KEY = 'dcmm-session';  // this tab's session: a reload keeps it, and the results in its store

async function keptSession() {
  let kept = null;
  try { kept = JSON.parse(sessionStorage.getItem(SESSION_KEY)); } catch (e) { kept = null; }
  if (!kept || typeof kept.header !== 'string' || typeof kept.token !== 'string') return null;
  const res = await fetch('/api/results', { headers: { [kept.header]: kept.token } }).catch(() => null);
  return res && res.ok ? kept : null;  // 401: the server restarted or dropped it
}

async function startSession() {
  const kept = await keptSession();
  if (kept) { Object.assign(session, kept); return; }
  const master = new URLSearchParams(location.hash.slice(1)).get('token');
  if (!master) throw new Error('open the editor with the URL `dcmm serve` printed: its #token=... lets this page in');
  const res = await fetch('/api/session', { headers: { 'X-DCMM-Token': master } });
  const data = await res.json().catch(() => null);
  if (!res.ok) throw new Error(`${res.status}: ${data && data.detail ? formatDetail(data.detail) : 'no session'}`);
  session.header = data.header;
  session.token = data.token;
  sessionStorage.setItem(SESSION_KEY, JSON.stringify({ header: data.header, token: data.token }));
}

async function api(method, path, body) {
  const init = { method, headers: authHeaders() };
  if (body instanceof FormData) init.body = body;
  else if (body !== undefined) { init.body = JSON.stringify(body); init.headers['Content-Type'] = 'application/json'; }
  const res = await fetch(path, init);
  const text = await res.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (e) { data = text; }
  if (!res.ok) {
    const msg = data && data.detail !== undefined ? formatDetail(data.detail) : `${res.status} ${res.statusText}`;
    if (res.status === 401) {  // the server restarted or dropped this page's session: a reload makes a new one
      sessionStorage.removeItem(SESSION_KEY);
      throw new Error(`${res.status}: ${msg} (this page's session has ended: reload the page)`);
    }
    throw new Error(`${res.status}: ${msg}`);
  }
  return data;
}

async function apiText(path) {
  const res = await fetch(path, { headers: authHeaders() });
  if (!res.ok) throw new Error(`${res.status}: could not fetch ${path}`);
  return res.text();
}

function showError(err) {
  const msg = err && err.message ? err.message : String(err);
  ed.lastError = msg;
  ed.errors.push(msg);
  $('error-text').textContent = msg;
  $('error').hidden = false;
}

function clearError() { $('error').hidden = true; }

let busyCount = 0;
async function busy(fn) {
  busyCount++;
  $('busy').hidden = false;
  try { return await fn(); } catch (err) { showError(err); return undefined; } finally {
    busyCount--;
    $('busy').hidden = busyCount === 0;
  }
}

// ------------------------------------------------------------------------------------------ 3D view

function parseBvh(text, name) {
  const problems = [];
  const original = console.error;
  console.error = (...args) => { problems.push(args.join(' ')); original.apply(console, args); };
  let result;
  try { result = new BVHLoader().parse(text); } finally { console.error = original; }
  if (problems.length) throw new Error(`${name}: ${problems[0]}`);
  return result;
}

function frameTimeOf(text, clip) {
  const m = /Frame\s+Time\s*:\s*([-+0-9.eE]+)/.exec(text);
  const t = m ? parseFloat(m[1]) : NaN;
  if (t > 0) return t;
  const times = clip.tracks.length ? clip.tracks[0].times : [];
  return times.length > 1 ? times[1] - times[0] : 0.1;
}

class MotionView {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color('#1f2228');
    this.camera = new THREE.PerspectiveCamera(32, 1, 1, 10000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x404048, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.8);
    sun.position.set(1, 2, 1.5);
    this.scene.add(sun);
    this.jointMaterial = new THREE.MeshStandardMaterial({ color: COLOR, roughness: 0.55 });
    this.stickMaterial = new THREE.MeshStandardMaterial({ color: '#d5d9de', roughness: 0.7 });
    const ghostly = { transparent: true, opacity: 0.45, depthWrite: false, roughness: 0.6 };
    this.ghostJointMaterial = new THREE.MeshStandardMaterial({ color: GHOST_COLOR, ...ghostly });
    this.ghostStickMaterial = new THREE.MeshStandardMaterial({ color: GHOST_COLOR, ...ghostly });
    this.entry = null;
    this.ghosts = [];
    this.grid = null;
    this.resize();
    new ResizeObserver(() => { this.resize(); this.render(); }).observe(canvas);
  }

  resize() {
    const w = Math.max(1, this.canvas.clientWidth);
    const h = Math.max(1, this.canvas.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  clear() {
    this.clearGhosts();
    if (!this.entry) return;
    this.scene.remove(this.entry.group);
    for (const s of this.entry.sticks) this.scene.remove(s);
    this.entry = null;
  }

  /** Show a BVH text; returns {frames, frameTime}. keepView: leave the camera where it is. */
  load(text, name, keepView = false) {
    const rig = makeRig(text, name);
    const frames = rig.frames;
    this.clear();
    this.scene.add(rig.group);
    const entry = Object.assign(rig, { sticks: [] });
    this.entry = entry;
    this.applyFrame(0);
    // size from the first pose, then spheres and sticks scaled to it
    const box = this.poseBox(new THREE.Box3());
    const size = box.getSize(new THREE.Vector3());
    entry.size = size.y > 1e-6 ? size.y : Math.max(size.x, size.z, 1);
    entry.sticks = dressRig(entry, entry.size, this.jointMaterial, this.stickMaterial);
    for (const mesh of entry.sticks) this.scene.add(mesh);
    if (!keepView || !this.framed) {
      const swept = new THREE.Box3();
      const step = Math.max(1, Math.floor(frames / 60));
      for (let f = 0; f < frames; f += step) { this.applyFrame(f); this.poseBox(swept); }
      this.applyFrame(frames - 1);
      this.poseBox(swept);
      this.frameCamera(swept, entry.size);
      this.framed = true;
      entry.swept = swept;  // what frameGhosts widens to take the ghosts in
    }
    this.applyFrame(0);
    return { frames, frameTime: entry.frameTime };
  }

  poseBox(box) {
    const p = new THREE.Vector3();
    for (const bone of this.entry.bodyBones) box.expandByPoint(bone.getWorldPosition(p));
    return box;
  }

  frameCamera(box, figure) {
    const center = box.getCenter(new THREE.Vector3());
    const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, figure * 0.6);
    const fov = THREE.MathUtils.degToRad(this.camera.fov);
    const fit = Math.min(fov, 2 * Math.atan(Math.tan(fov / 2) * this.camera.aspect));
    const distance = (radius / Math.sin(fit / 2)) * 0.85;
    this.camera.position.copy(center).addScaledVector(FRONT_VIEW, distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
    this.controls.update();
    if (this.grid) this.scene.remove(this.grid);
    const extent = Math.max(box.max.x - box.min.x, box.max.z - box.min.z, 2.5 * figure) * 1.6;
    const cell = niceStep(extent / 10);
    const div = Math.max(4, Math.ceil(extent / cell / 2) * 2);
    this.grid = new THREE.GridHelper(div * cell, div, 0x6b717c, 0x3d424b);
    this.grid.position.set(Math.round(center.x / cell) * cell, Math.min(0, box.min.y), Math.round(center.z / cell) * cell);
    this.scene.add(this.grid);
  }

  applyFrame(frame) {
    if (this.entry) poseRig(this.entry, frame);
  }

  setHighlight(on) { this.jointMaterial.color.set(on ? KEY_COLOR : COLOR); }

  render() {
    if (this.entry) placeSticks(this.entry.sticks, true);
    for (const g of this.ghosts) placeSticks(g.rig.sticks, g.rig.group.visible);
    this.renderer.render(this.scene, this.camera);
    this.placeTags();
  }

  // ---- ghosts: a key-pose result's keys, each standing beside the figure at its landed frame

  clearGhosts() {
    for (const g of this.ghosts) {
      this.scene.remove(g.rig.group);
      for (const s of g.rig.sticks) this.scene.remove(s);
      g.tag.remove();
    }
    this.ghosts = [];
  }

  /** The side the ghosts stand on: the camera's right, on the ground, one figure width or so away. */
  ghostOffset() {
    const right = new THREE.Vector3().setFromMatrixColumn(this.camera.matrixWorld, 0);
    right.y = 0;
    if (right.lengthSq() < 1e-9) right.set(1, 0, 0);
    return right.normalize().multiplyScalar(0.75 * this.entry.size);
  }

  /**
   * Add a ghost: ``frame`` of a BVH text (a key's source clip), turned about Y to the figure's heading
   * at ``landed`` and set beside it (``offset``, horizontal); its height is the source's own.
   * ``anchorName``: the model's root joint (its heading and position are the figure's).
   */
  addGhost(text, name, frame, landed, offset, anchorName, tag) {
    const e = this.entry;
    const rig = makeRig(text, name);
    poseRig(rig, frame);
    const shown = e.frame;
    poseRig(e, landed);
    const anchorOf = (r) => r.bodyBones.find((b) => b.name === anchorName) || r.bodyBones[0];
    const fq = anchorOf(e).getWorldQuaternion(new THREE.Quaternion());
    const fp = anchorOf(e).getWorldPosition(new THREE.Vector3());
    poseRig(e, shown);
    const gq = anchorOf(rig).getWorldQuaternion(new THREE.Quaternion());
    const gp = anchorOf(rig).getWorldPosition(new THREE.Vector3());
    // the yaw taking the source's root onto the figure's: exact where the warp made their tilts equal
    const yaw = new THREE.Euler().setFromQuaternion(fq.multiply(gq.invert()), 'YXZ').y;
    rig.group.quaternion.setFromAxisAngle(Y_AXIS, yaw);
    const target = new THREE.Vector3(fp.x + offset.x, gp.y, fp.z + offset.z);
    rig.group.position.copy(target.sub(gp.applyQuaternion(rig.group.quaternion)));
    rig.group.updateMatrixWorld(true);
    rig.sticks = dressRig(rig, e.size, this.ghostJointMaterial, this.ghostStickMaterial);
    for (const s of rig.sticks) { s.renderOrder = 1; this.scene.add(s); }
    rig.group.visible = false;
    this.scene.add(rig.group);
    const ghost = { rig, tag, yaw, anchor: anchorOf(rig) };
    this.ghosts.push(ghost);
    return ghost;
  }

  /** Frame the camera on the figure's sweep and every ghost (where load framed it: not on keepView). */
  frameGhosts() {
    if (!this.entry.swept || !this.ghosts.length) return;
    const box = this.entry.swept.clone();
    const p = new THREE.Vector3();
    for (const g of this.ghosts) for (const b of g.rig.bodyBones) box.expandByPoint(b.getWorldPosition(p));
    this.frameCamera(box, this.entry.size);
  }

  /** Keep each visible ghost's label above its head. */
  placeTags() {
    const rect = this.canvas.getBoundingClientRect();
    const p = new THREE.Vector3();
    for (const g of this.ghosts) {
      g.tag.hidden = !g.rig.group.visible;
      if (g.tag.hidden) continue;
      const box = new THREE.Box3();
      for (const b of g.rig.bodyBones) box.expandByPoint(b.getWorldPosition(p));
      box.getCenter(p);
      p.y = box.max.y + 0.06 * this.entry.size;
      p.project(this.camera);
      g.tag.style.left = `${((p.x + 1) / 2) * rect.width}px`;
      g.tag.style.top = `${((1 - p.y) / 2) * rect.height}px`;
    }
  }
}

/** Body-bone world positions of a rig: {name: [x, y, z]} (end sites left out). */
function jointPositions(rig) {
  const p = new THREE.Vector3();
  const out = {};
  for (const b of rig.bodyBones) if (b.name !== 'ENDSITE') out[b.name] = b.getWorldPosition(p).toArray();
  return out;
}

/** A BVH text as a posable rig: its bones under a group, one channel per track, the body bones. */
function makeRig(text, name) {
  const { skeleton, clip } = parseBvh(text, name);
  const frames = clip.tracks.length ? clip.tracks[0].times.length : 0;
  if (!frames) throw new Error(`${name} has no frames`);
  const root = skeleton.bones[0];
  const group = new THREE.Group();
  group.add(root);
  const byName = new Map(skeleton.bones.map((b) => [b.name, b]));
  const channels = clip.tracks.map((track) => {
    const { nodeName, propertyName } = THREE.PropertyBinding.parseTrackName(track.name);
    const bone = byName.get(nodeName);
    let values = track.values;
    if (propertyName === 'position') {
      // BVHLoader adds the joint's OFFSET to its position channels; DCMM (dcmm.kinematics, Blender)
      // reads the channels as the translation itself. Undo the addition (bone.position is still the
      // OFFSET here) so that the figure stands where the server's kinematics puts it.
      const offset = bone.position.toArray();
      values = values.map((v, i) => v - offset[i % 3]);
    }
    return { target: bone[propertyName], size: track.getValueSize(), values };
  });
  // A root whose one child bone translates relative to it (a reference joint at the origin above
  // the hips) is not a body part: no sphere, no stick to the body, not counted for framing.
  const detached = detachedRoot(skeleton, clip);
  const bodyBones = skeleton.bones.filter((b) => !detached || b !== root);
  return { skeleton, root, group, frames, channels, bodyBones, detached, frameTime: frameTimeOf(text, clip), frame: 0 };
}

function poseRig(rig, frame) {
  const k = Math.max(0, Math.min(rig.frames - 1, frame));
  for (const ch of rig.channels) ch.target.fromArray(ch.values, k * ch.size);
  rig.frame = k;
  rig.group.updateMatrixWorld(true);
}

/** Spheres on a rig's body bones (sized to a figure of height ``size``); returns its sticks, which
 * live in the scene (world space) and follow the bones in placeSticks. */
function dressRig(rig, size, jointMaterial, stickMaterial) {
  const joint = new THREE.SphereGeometry(0.024 * size, 14, 10);
  const end = new THREE.SphereGeometry(0.016 * size, 10, 8);
  const stick = new THREE.CylinderGeometry(1, 1, 1, 8).translate(0, 0.5, 0);
  const sticks = [];
  for (const bone of rig.bodyBones) {
    bone.add(new THREE.Mesh(bone.name === 'ENDSITE' ? end : joint, jointMaterial));
    if (bone.parent && bone.parent.isBone && !(rig.detached && bone.parent === rig.root)) {
      const mesh = new THREE.Mesh(stick, stickMaterial);
      mesh.userData = { child: bone, parent: bone.parent, radius: 0.011 * size };
      sticks.push(mesh);
    }
  }
  return sticks;
}

function placeSticks(sticks, visible) {
  const a = new THREE.Vector3();
  const b = new THREE.Vector3();
  for (const mesh of sticks) {
    const { child, parent, radius } = mesh.userData;
    parent.getWorldPosition(a);
    child.getWorldPosition(b);
    const len = b.sub(a).length();
    mesh.visible = visible && len > 1e-6;
    if (!mesh.visible) continue;
    mesh.position.copy(a);
    mesh.quaternion.setFromUnitVectors(Y_AXIS, b.divideScalar(len));
    mesh.scale.set(radius, len, radius);
  }
}

function detachedRoot(skeleton, clip) {
  const root = skeleton.bones[0];
  const children = root.children.filter((c) => c.isBone);
  if (children.length !== 1) return false;
  const track = clip.tracks.find((t) => t.name === `${children[0].name}.position`);
  if (!track) return false;
  const v = track.values;
  for (let i = 3; i < v.length; i++) if (Math.abs(v[i] - v[i % 3]) > 1e-3) return true;
  return false;
}

function niceStep(x) {
  const p = Math.pow(10, Math.floor(Math.log10(Math.max(x, 1e-9))));
  for (const m of [1, 2, 5, 10]) if (m * p >= x) return m * p;
  return 10 * p;
}

// ------------------------------------------------------------------------------------------ state

Object.assign(ed, {
  info: null, current: null, frame: 0, playing: false, advanced: 0, keys: [], results: [], timeline: [],
  job: null, interp: { a: null, b: null, t: 0, requests: 0, resultId: null }, ghosts: [], skeleton: null,
});
let view = null;
let clock = { time: 0, last: performance.now() };

function resultById(id) { return ed.results.find((r) => r.id === id); }

function upsertResult(summary) {
  const i = ed.results.findIndex((r) => r.id === summary.id);
  if (i >= 0) ed.results[i] = summary; else ed.results.push(summary);
  renderResults();
}

// ------------------------------------------------------------------------------------------ showing

/** Show an item (clip or result) in the viewer. bvh: its text if already at hand. */
async function show(summary, bvh, { keepView = false, remember = true } = {}) {
  const text = bvh !== undefined ? bvh : await apiText(`/api/results/${encodeURIComponent(summary.id)}/bvh`);
  const { frames, frameTime } = view.load(text, summary.label, keepView);
  ed.current = { id: summary.id, kind: summary.kind, label: summary.label, frames, fps: 1 / frameTime,
                 frameTime, keyFrames: summary.key_frames || [], hasLatent: summary.has_latent };
  await showGhosts(summary);
  if (remember && summary.kind !== 'interpolate') ed.lastShown = summary.id;
  $('empty-hint').hidden = true;
  $('current-kind').textContent = summary.kind;
  $('current-kind').className = `badge ${summary.kind}`;
  $('current-label').textContent = summary.label;
  const meta = summary.meta || {};
  const bits = [`${frames} frames @ ${(1 / frameTime).toFixed(0)} fps`];
  if (meta.error !== undefined && meta.error !== null) bits.push(`error ${meta.error.toFixed(3)}`);
  if (meta.key_errors_deg) bits.push(`key errors ${meta.key_errors_deg.map((e) => (e ?? 0).toFixed(1)).join(', ')}\u00b0`);
  $('current-meta').textContent = bits.join(' \u00b7 ');
  const slider = $('frame-slider');
  slider.max = String(frames - 1);
  clock.time = 0;
  setFrameInternal(0);
  renderMarkers();
  updateDownload();
  renderResults();
  $('cleanup').disabled = false;
  setPlaying(true);
}

function setFrameInternal(f) {
  if (!ed.current) return;
  const frame = Math.max(0, Math.min(ed.current.frames - 1, f));
  if (frame !== ed.frame) ed.advanced++;
  ed.frame = frame;
  view.applyFrame(frame);
  $('frame-slider').value = String(frame);
  $('frame-counter').textContent = `Frame ${frame} / ${ed.current.frames - 1} \u00b7 ${(frame * ed.current.frameTime).toFixed(2)} s`;
  const isKey = ed.current.keyFrames.includes(frame);
  const isMark = ed.keys.some((k) => k.clip_id === ed.current.id && k.frame === frame);
  $('key-badge').hidden = !(isKey || isMark);
  $('key-badge').textContent = isKey ? 'KEY POSE' : 'MARKED';
  view.setHighlight(isKey || isMark);
  $('mark-key').textContent = `Mark frame ${frame} as key`;
  updateGhosts();
}

// ------------------------------------------------------------------------------------------ ghosts
// A key-pose result's keys as translucent figures beside the result, each shown within a frame of
// where it landed, with the warp it took (the result's meta: key_sources, key_frames, warp.keys).

const sourceTexts = new Map();  // clip id -> its BVH text (a key's source clip, fetched once)
const GHOST_REACH = 1;  // a ghost shows while the playhead is this many frames from its key or nearer

async function sourceText(id) {
  if (!sourceTexts.has(id)) sourceTexts.set(id, await apiText(`/api/results/${encodeURIComponent(id)}/bvh`));
  return sourceTexts.get(id);
}

const deg = (v) => (v === null || v === undefined ? '\u2013' : `${v.toFixed(1)}\u00b0`);

function warpText(w) {
  if (!w) return 'not warped';
  return `warp ${deg(w.max_offset_deg)} \u00b7 error ${deg(w.error_before_deg)} \u2192 ${deg(w.error_after_deg)}`;
}

let ghostRun = 0;  // the latest showGhosts call; an older one still fetching gives up

async function showGhosts(summary) {
  const run = ++ghostRun;
  ed.ghosts = [];
  const meta = summary.meta || {};
  const sources = meta.key_sources || [];
  const warps = meta.warp ? meta.warp.keys : [];
  const offset = sources.length ? view.ghostOffset() : null;
  for (const [i, src] of sources.entries()) {
    const w = warps[i] || null;
    const g = { key: i, label: `K${i + 1}`, clip_id: src.clip_id, source_frame: src.frame, frame: summary.key_frames[i],
                visible: false, missing: null, warp_deg: w ? w.max_offset_deg : null,
                error_before_deg: w ? w.error_before_deg : null, error_after_deg: w ? w.error_after_deg : null };
    g.text = `${g.label} \u00b7 frame ${g.frame} \u00b7 ${warpText(w)}`;
    let text = null;
    try { text = await sourceText(src.clip_id); } catch (err) { g.missing = `source ${src.clip_id} is gone (${err.message})`; }
    if (run !== ghostRun) return;
    if (text !== null) {
      const tag = el('div', { class: 'ghost-tag', text: `${g.label} \u00b7 ${w ? `warp ${deg(w.max_offset_deg)}` : 'raw'}` });
      tag.hidden = true;
      $('viewport').appendChild(tag);
      const ghost = view.addGhost(text, src.clip_id, src.frame, g.frame, offset, ed.skeleton.root, tag);
      ghost.key = i;
      g.yaw_deg = THREE.MathUtils.radToDeg(ghost.yaw);
      g.offset = offset.toArray();
    }
    ed.ghosts.push(g);
  }
  view.frameGhosts();
  renderLegend();
}

function renderLegend() {
  const list = $('ghost-legend');
  list.textContent = '';
  for (const g of ed.ghosts) {
    list.appendChild(el('li', { class: 'ghost-key', 'data-key': String(g.key), title: g.missing || `${g.clip_id}, frame ${g.source_frame}` }, [
      el('span', { class: 'swatch' }), el('span', { text: g.missing ? `${g.label} \u00b7 source gone` : g.text })]));
  }
  list.hidden = ed.ghosts.length === 0;
}

function updateGhosts() {
  const rows = $('ghost-legend').children;
  for (const g of ed.ghosts) {
    const ghost = ghostOf(g.key);
    g.visible = ghost !== undefined && Math.abs(ed.frame - g.frame) <= GHOST_REACH;
    if (ghost) ghost.rig.group.visible = g.visible;
    if (rows[g.key]) rows[g.key].classList.toggle('on', g.visible);
  }
}

function ghostOf(key) { return view.ghosts.find((v) => v.key === key); }

function setPlaying(on) {
  ed.playing = Boolean(on) && ed.current !== null && ed.current.frames > 1;
  $('play').innerHTML = ed.playing ? '&#10074;&#10074;' : '&#9654;';
  $('play').setAttribute('aria-label', ed.playing ? 'pause' : 'play');
  clock.last = performance.now();
  clock.time = ed.frame * (ed.current ? ed.current.frameTime : 0.1);
}

function renderMarkers() {
  const layer = $('markers');
  layer.textContent = '';
  if (!ed.current) return;
  const last = Math.max(1, ed.current.frames - 1);
  const add = (f, cls, title) => {
    const m = document.createElement('div');
    m.className = `marker ${cls}`;
    m.style.left = `${(100 * f) / last}%`;
    m.title = title;
    layer.appendChild(m);
  };
  for (const f of ed.current.keyFrames) add(f, 'key', `key pose landed at frame ${f}`);
  for (const k of ed.keys) if (k.clip_id === ed.current.id) add(k.frame, 'mark', `marked key at frame ${k.frame}`);
}

function tick(now) {
  const dt = Math.min((now - clock.last) / 1000, 0.1);
  clock.last = now;
  if (ed.playing && ed.current) {
    const c = ed.current;
    clock.time += dt;
    if (clock.time > c.frames * c.frameTime) clock.time = 0;   // loop (holding the last frame one step)
    setFrameInternal(Math.min(c.frames - 1, Math.floor(clock.time / c.frameTime + 1e-6)));
  }
  view.render();
  requestAnimationFrame(tick);
}

function updateDownload() {
  const a = $('download');
  if (!ed.current) { a.removeAttribute('href'); return; }
  const fps = $('export-fps').value;
  const query = new URLSearchParams({ token: session.token });  // a link cannot send the header
  if (fps) query.set('fps', fps);
  a.href = `/api/results/${encodeURIComponent(ed.current.id)}/bvh?${query}`;
}

// ------------------------------------------------------------------------------------------ lists

function el(tag, props = {}, children = []) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.appendChild(typeof c === 'string' ? document.createTextNode(c) : c);
  return e;
}

function renderKeys() {
  const list = $('keys');
  list.textContent = '';
  ed.keys.forEach((k, i) => {
    const target = el('input', { type: 'number', min: '0', max: String((ed.info ? ed.info.frames : 30) - 1),
                                 placeholder: 'any', title: 'pin to this frame of the result (blank: any frame)',
                                 'aria-label': `key ${i + 1} target frame` });
    if (k.target_frame !== null && k.target_frame !== undefined) target.value = String(k.target_frame);
    target.addEventListener('change', () => {
      k.target_frame = target.value === '' ? null : Math.max(0, Math.round(Number(target.value)));
    });
    list.appendChild(el('li', { class: 'key-item' }, [
      el('span', { class: 'name', title: `${k.clipLabel}, frame ${k.frame}` }, [
        el('b', { text: `${i + 1}. frame ${k.frame}` }), el('span', { class: 'small', text: ` ${k.clipLabel}` })]),
      el('span', { class: 'small', text: 'at' }), target,
      el('button', { type: 'button', class: 'remove-key', title: 'remove this key', 'aria-label': `remove key ${i + 1}`,
                     text: '\u00d7', onclick: () => { ed.keys.splice(i, 1); renderKeys(); renderMarkers(); setFrameInternal(ed.frame); } }),
    ]));
  });
  $('keys-empty').hidden = ed.keys.length > 0;
  $('run-search').disabled = ed.keys.length === 0 || (ed.job && ['queued', 'running'].includes(ed.job.status));
}

function renderResults() {
  const list = $('results');
  list.textContent = '';
  for (const r of ed.results) {
    const row = el('li', { class: `result-item${ed.current && ed.current.id === r.id ? ' current' : ''}`, 'data-id': r.id,
                          onclick: () => busy(() => show(r)) }, [
      el('span', { class: `badge ${r.kind}`, text: r.kind }),
      el('span', { class: 'name', title: r.label, text: r.label }),
      el('span', { class: 'small', text: `${r.frames}f` }),
    ]);
    if (r.has_latent) {
      row.appendChild(el('button', { type: 'button', class: 'add-timeline', title: 'add to the timeline', text: '+',
                                     onclick: (ev) => { ev.stopPropagation(); ed.timeline.push(r.id); renderTimeline(); } }));
    }
    list.appendChild(row);
  }
  $('results-empty').hidden = ed.results.length > 0;
  fillInterpSelects();
}

function fillInterpSelects() {
  const latent = ed.results.filter((r) => r.has_latent);
  for (const [id, which] of [['interp-a', 'a'], ['interp-b', 'b']]) {
    const sel = $(id);
    const keep = ed.interp[which];
    sel.textContent = '';
    for (const r of latent) sel.appendChild(el('option', { value: r.id, text: r.label }));
    const other = which === 'b' ? ed.interp.a : null;
    if (keep && latent.some((r) => r.id === keep) && !(keep === other && latent.length > 1)) sel.value = keep;
    else if (latent.length) {
      const pick = which === 'a' ? latent[Math.max(0, latent.length - 2)]
        : latent.filter((r) => r.id !== other).pop() || latent[latent.length - 1];
      sel.value = pick.id;
    }
    ed.interp[which] = sel.value || null;
  }
  const ok = ed.interp.a && ed.interp.b;
  $('interp-t').disabled = !ok;
  $('interp-keep').disabled = !ok;
  $('transition').disabled = !ok;
}

function renderTimeline() {
  const list = $('timeline');
  list.textContent = '';
  ed.timeline.forEach((id, i) => {
    const r = resultById(id);
    list.appendChild(el('li', { class: 'timeline-item' }, [
      el('span', { class: 'name', text: `${i + 1}. ${r ? r.label : id}` }),
      el('button', { type: 'button', title: 'remove', text: '\u00d7',
                     onclick: () => { ed.timeline.splice(i, 1); renderTimeline(); } }),
    ]));
  });
  $('timeline-empty').hidden = ed.timeline.length > 0;
  $('compose').disabled = ed.timeline.length === 0;
}

// ------------------------------------------------------------------------------------------ actions

async function openClip(clip) {
  upsertResult(clip);
  await show(clip, clip.bvh);
}

async function uploadFile(file) {
  const form = new FormData();
  form.append('file', file, file.name);
  const clip = await api('POST', '/api/clips', form);
  await openClip(clip);
}

async function loadDataList() {
  const q = $('data-filter').value.trim();
  const data = await api('GET', `/api/data/clips?limit=500${q ? `&q=${encodeURIComponent(q)}` : ''}`);
  const sel = $('data-list');
  sel.textContent = '';
  for (const c of data.clips) {
    const short = c.path.split(/::|\//).pop();
    sel.appendChild(el('option', { value: c.path, text: short, title: `${c.path} (${Math.round(c.size / 1024)} KiB)` }));
  }
  $('data-count').textContent = `${data.clips.length} of ${data.total} clips`;
}

function markKey() {
  if (!ed.current) throw new Error('open or sample a clip first');
  if (ed.info && ed.keys.length >= ed.info.limits.max_keys) throw new Error(`at most ${ed.info.limits.max_keys} keys`);
  if (ed.keys.some((k) => k.clip_id === ed.current.id && k.frame === ed.frame)) return;
  setPlaying(false);
  ed.keys.push({ clip_id: ed.current.id, clipLabel: ed.current.label, frame: ed.frame, target_frame: null });
  renderKeys();
  renderMarkers();
  setFrameInternal(ed.frame);
}

let pollTimer = null;
async function runSearch() {
  if (!ed.keys.length) throw new Error('mark at least one key pose first');
  const body = {
    keys: ed.keys.map((k) => ({ clip_id: k.clip_id, frame: k.frame,
                                ...(k.target_frame !== null && k.target_frame !== undefined ? { target_frame: k.target_frame } : {}) })),
    method: $('method').value || 'precise',
    max_iter: Number($('max-iter').value) || 200,
    seed: Number($('search-seed').value) || 0,
    any_order: $('any-order').checked,
  };
  if ($('restarts').value) body.restarts = Number($('restarts').value);  // empty: the method's own
  const job = await api('POST', '/api/keypose', body);
  setJob(job);
  pollJob(job.id);
}

function setJob(job) {
  ed.job = job;
  const running = ['queued', 'running'].includes(job.status);
  $('cancel-search').disabled = !running;
  $('run-search').disabled = running || ed.keys.length === 0;
  $('progress-bar').style.width = `${Math.min(100, (100 * job.iteration) / Math.max(1, job.max_iter))}%`;
  const err = job.best_error === null || job.best_error === undefined ? '\u2013' : job.best_error.toFixed(4);
  let text = `${job.status} \u00b7 iteration ${job.iteration} / ${job.max_iter} \u00b7 best error ${err}`;
  if (job.status === 'done') { text += ` \u00b7 ${job.stop_reason}`; $('progress-bar').style.width = '100%'; }
  if (job.status === 'failed') text = `failed: ${job.error}`;
  $('job-text').textContent = text;
}

function pollJob(id) {
  clearTimeout(pollTimer);
  pollTimer = setTimeout(() => busyless(async () => {
    const job = await api('GET', `/api/jobs/${encodeURIComponent(id)}`);
    setJob(job);
    if (['queued', 'running'].includes(job.status)) { pollJob(id); return; }
    if (job.status === 'done' && job.result_id) {
      const r = await api('GET', `/api/results/${encodeURIComponent(job.result_id)}`);
      upsertResult(r);
      await show(r);
    } else if (job.status === 'failed') {
      throw new Error(`search failed: ${job.error}`);
    }
  }), 200);
}

async function busyless(fn) { try { await fn(); } catch (err) { showError(err); } }

async function cancelSearch() {
  if (!ed.job) return;
  setJob(await api('POST', `/api/jobs/${encodeURIComponent(ed.job.id)}/cancel`));
}

async function sample() {
  const n = Math.max(1, Math.min(16, Number($('sample-n').value) || 4));
  const seed = Math.max(0, Number($('sample-seed').value) || 0);
  const data = await api('POST', '/api/sample', { n, seed });
  for (const r of data.results) upsertResult(r);
  $('sample-seed').value = String(seed + 1);
  await show(data.results[0]);
}

// Interpolation slider: debounced; at most one request in flight, the latest position wins.
let interpTimer = null;
let interpBusy = false;
let interpQueued = false;
function interpChanged() {
  ed.interp.t = Number($('interp-t').value);
  $('interp-value').textContent = ed.interp.t.toFixed(2);
  clearTimeout(interpTimer);
  interpTimer = setTimeout(interpRequest, 120);
}

async function interpRequest() {
  if (interpBusy) { interpQueued = true; return; }
  if (!ed.interp.a || !ed.interp.b) return;
  interpBusy = true;
  try {
    const r = await api('POST', '/api/interpolate', { a: ed.interp.a, b: ed.interp.b, t: ed.interp.t });
    ed.interp.requests++;
    ed.interp.resultId = r.id;
    ed.interp.shownT = r.meta.t;
    await show(r, r.bvh, { keepView: true });
  } catch (err) { showError(err); } finally {
    interpBusy = false;
    if (interpQueued) { interpQueued = false; interpRequest(); }
  }
}

async function keepInterp() {
  const r = await api('POST', '/api/interpolate', { a: ed.interp.a, b: ed.interp.b, t: ed.interp.t, keep: true });
  upsertResult(r);
  await show(r, r.bvh);
}

async function makeTransition() {
  const r = await api('POST', '/api/transition', { a: ed.interp.a, b: ed.interp.b });
  upsertResult(r);
  await show(r);
}

async function composeTimeline() {
  const r = await api('POST', '/api/compose', { segments: ed.timeline, hold: $('timeline-hold').checked });
  upsertResult(r);
  await show(r);
}

async function cleanupCurrent() {
  if (!ed.current) return;
  const r = await api('POST', `/api/results/${encodeURIComponent(ed.current.id)}/cleanup`);
  upsertResult(r);
  await show(r);
}

// ------------------------------------------------------------------------------------------ wiring

function wire() {
  $('error-close').addEventListener('click', clearError);
  $('upload').addEventListener('change', (ev) => {
    const file = ev.target.files[0];
    if (file) busy(() => uploadFile(file)).finally(() => { ev.target.value = ''; });
  });
  $('data-open').addEventListener('click', () => {
    const path = $('data-list').value;
    if (!path) { showError(new Error('pick a clip from the list')); return; }
    busy(async () => openClip(await api('POST', '/api/data/open', { path })));
  });
  $('data-list').addEventListener('dblclick', () => $('data-open').click());
  let filterTimer = null;
  $('data-filter').addEventListener('input', () => { clearTimeout(filterTimer); filterTimer = setTimeout(() => busy(loadDataList), 250); });
  $('sample').addEventListener('click', () => busy(sample));
  $('mark-key').addEventListener('click', () => { try { markKey(); } catch (err) { showError(err); } });
  $('run-search').addEventListener('click', () => busy(runSearch));
  $('cancel-search').addEventListener('click', () => busy(cancelSearch));
  $('play').addEventListener('click', () => setPlaying(!ed.playing));
  $('frame-slider').addEventListener('input', () => { setPlaying(false); setFrameInternal(Number($('frame-slider').value)); });
  $('export-fps').addEventListener('change', updateDownload);
  $('interp-a').addEventListener('change', () => { ed.interp.a = $('interp-a').value; });
  $('interp-b').addEventListener('change', () => { ed.interp.b = $('interp-b').value; });
  $('interp-t').addEventListener('input', interpChanged);
  $('interp-keep').addEventListener('click', () => busy(keepInterp));
  $('transition').addEventListener('click', () => busy(makeTransition));
  $('compose').addEventListener('click', () => busy(composeTimeline));
  $('cleanup').addEventListener('click', () => busy(cleanupCurrent));
  window.addEventListener('keydown', (ev) => {
    if (ev.target instanceof HTMLInputElement && ev.target.type !== 'range') return;
    if (!ed.current) return;
    if (ev.key === ' ') { ev.preventDefault(); setPlaying(!ed.playing); }
    else if (ev.key === 'ArrowRight') { setPlaying(false); setFrameInternal(ed.frame + 1); }
    else if (ev.key === 'ArrowLeft') { setPlaying(false); setFrameInternal(ed.frame - 1); }
    else if (ev.key === 'k') { try { markKey(); } catch (err) { showError(err); } }
  });
}

async function main() {
  view = new MotionView($('canvas'));
  wire();
  await startSession();
  const info = await api('GET', '/api/info');
  ed.info = info;
  ed.skeleton = await api('GET', '/api/skeleton');
  $('model-facts').textContent = `${info.model} \u00b7 latent ${info.latent_dim} \u00b7 ${info.frames} frames @ ${info.fps} fps`
    + ` \u00b7 ${info.joint_names.length} joints`;
  $('max-iter').max = String(info.limits.max_iter);
  $('cleanup').hidden = !info.cleanup;
  $('cleanup').disabled = true;
  if (info.data_root) {
    $('data-block').hidden = false;
    await loadDataList().catch(showError);
  }
  const session = await api('GET', '/api/results');
  ed.results = session.results;
  renderResults();
  renderKeys();
  renderTimeline();
  Object.assign(ed, {
    setFrame: (i) => { setPlaying(false); setFrameInternal(Math.round(Number(i)) || 0); return ed.frame; },
    play: () => setPlaying(true),
    pause: () => setPlaying(false),
    ghostJoints: (i) => jointPositions(ghostOf(i).rig),
    figureJoints: () => jointPositions(view.entry),
    show: (id) => busy(async () => { const r = resultById(id) || await api('GET', `/api/results/${encodeURIComponent(id)}`); await show(r); }),
  });
  ed.ready = true;
  requestAnimationFrame(tick);
}

main().catch((err) => { showError(err); });
