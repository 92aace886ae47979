// The result viewer at /viewer/jobs/{id}. Everything it shows comes from the public API:
//   GET /v1/jobs/{id}                      parameters, metrics (energy history), status
//   GET /v1/jobs/{id}/result.glb, .json    deformed source; correspondences and weights
//   GET /v1/geometries/{id}, /file.glb     source and target (bounds: the diagonal for the scale)
// At /viewer/sequence-jobs/{id} it plays a sequence job (sequence.js): the template's result in every
// frame from the animated GLB's morph targets, with a frame slider and play/pause.
// An API key, when the server wants one, is typed into the page and sent as X-API-Key; it is
// kept in this tab's memory, or in sessionStorage if asked, and never put in a URL.

import {
  AmbientLight, BufferAttribute, BufferGeometry, Color, DirectionalLight, DoubleSide, LineBasicMaterial,
  LineSegments, Mesh, MeshBasicMaterial, MeshLambertMaterial, PerspectiveCamera, Points, PointsMaterial, Scene, Vector3,
  WebGLRenderer,
} from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

import { colour, cssGradient, niceCeil, REJECTED } from './colormap.js';
import { parseGlb } from './glb.js';
import {
  distance, jobRows, noResultText, pairMetricRows, paramRows, percent, sequenceMetricRows, table,
} from './panels.js';
import { energyPlot, fmt } from './plot.js';
import { showSequence } from './sequence.js';

const KEY_STORAGE = 'deformreg.apiKey';
const MAX_LINES = 400;
const BACKGROUND = 0xf4f5f7;
const TERMINAL = ['succeeded', 'failed', 'cancelled'];

const $ = (id) => document.getElementById(id);
const jobId = decodeURIComponent(location.pathname.replace(/\/+$/, '').split('/').pop());
const isSequence = location.pathname.startsWith('/viewer/sequence-jobs/');
const jobPath = `/v1/${isSequence ? 'sequence-jobs' : 'jobs'}/${encodeURIComponent(jobId)}`;
let apiKey = sessionStorage.getItem(KEY_STORAGE) || '';

class AuthError extends Error {}

async function api(path, as = 'json') {
  const headers = apiKey ? { 'X-API-Key': apiKey } : {};
  const response = await fetch(path, { headers, cache: 'no-cache', credentials: 'omit' });
  if (response.status === 401) throw new AuthError('this server needs an API key');
  if (!response.ok) {
    let text = `${response.status} ${response.statusText}`;
    try {
      const problem = await response.json();
      text = `${problem.status} ${problem.title}: ${problem.detail}`;
    } catch (_) { /* not problem+json */ }
    throw new Error(`${path}: ${text}`);
  }
  return as === 'json' ? response.json() : response.arrayBuffer();
}

function setStatus(text, kind = 'info') {
  const node = $('status');
  node.textContent = text;
  node.dataset.kind = kind;
}

// ------------------------------------------------------------------------------ API key
function askForKey(message) {
  const form = $('key-form');
  form.hidden = false;
  $('key-message').textContent = message;
  $('key-input').focus();
}

$('key-form').addEventListener('submit', (event) => {
  event.preventDefault();
  apiKey = $('key-input').value.trim();
  $('key-input').value = '';
  if ($('key-remember').checked) sessionStorage.setItem(KEY_STORAGE, apiKey);
  else sessionStorage.removeItem(KEY_STORAGE);
  $('key-form').hidden = true;
  load();
});

$('key-forget').addEventListener('click', () => {
  apiKey = '';
  sessionStorage.removeItem(KEY_STORAGE);
});

// -------------------------------------------------------------------------------- scene
const canvas = $('canvas');
const renderer = new WebGLRenderer({ canvas, antialias: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setClearColor(new Color(BACKGROUND));
const scene = new Scene();
const camera = new PerspectiveCamera(40, 1, 0.001, 1000);
const headlight = new DirectionalLight(0xffffff, 1.6);
camera.add(headlight);
scene.add(camera, new AmbientLight(0xffffff, 0.6));
const controls = new OrbitControls(camera, canvas);
controls.addEventListener('change', requestRender);
const layers = {};
let frame = 0;
let renderPending = false;

function requestRender() {
  if (renderPending) return;
  renderPending = true;
  requestAnimationFrame(() => {
    renderPending = false;
    resize();
    renderer.render(scene, camera);
    frame += 1;
    canvas.dataset.frame = String(frame);
  });
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
  }
}
window.addEventListener('resize', requestRender);

function surface(glb, material, Material = MeshLambertMaterial) {
  const geometry = new BufferGeometry();
  geometry.setAttribute('position', new BufferAttribute(glb.positions, 3));
  if (glb.mode === 0 || !glb.indices) {
    return new Points(geometry, new PointsMaterial({ size: 3, sizeAttenuation: false, vertexColors: material.vertexColors,
      color: material.color, transparent: material.transparent, opacity: material.opacity }));
  }
  geometry.setIndex(new BufferAttribute(glb.indices, 1));
  geometry.computeVertexNormals();
  return new Mesh(geometry, new Material({ side: DoubleSide, ...material }));
}

// The 'colors' checkbox: the result shown in its own colors (the GLB's COLOR_0: the source's, or the template's)
// instead of the residual heat map, and back; residual() gives the heat map's current colours. Disabled when the
// result has no colors. Returns a function telling whether the colors are shown.
function colourToggle(object, colours, residual) {
  const box = $('show-colors');
  box.checked = false;
  box.disabled = !colours;
  $('label-colors').title = colours ? '' : 'the inputs carry no colors';
  if (!colours) return () => false;
  box.addEventListener('change', () => {
    const attribute = object.geometry.getAttribute('color');
    attribute.array.set(box.checked ? colours : residual());
    attribute.needsUpdate = true;
    document.body.dataset.colors = box.checked ? 'source' : 'residuals';
    requestRender();
  });
  return () => box.checked;
}

function addLayer(name, object, visible) {
  object.visible = visible;
  scene.add(object);
  layers[name] = object;
  const box = $(`show-${name}`);
  box.checked = visible;
  box.disabled = false;
  box.addEventListener('change', () => { object.visible = box.checked; requestRender(); });
}

// --------------------------------------------------------------------------- residuals
// Per vertex: distance from the deformed vertex to its matched target point, in % of the
// source's bounding-box diagonal (the solver's unit). Rejected matches (weight 0) are grey.
function residualColours(doc, diagonal, fixedScale = null) {
  const v = doc.vertices;
  const t = doc.correspondences.target_points;
  const w = doc.correspondences.weights;
  const percent = new Float64Array(v.length);
  const matched = [];
  for (let i = 0; i < v.length; i++) {
    const d = Math.hypot(v[i][0] - t[i][0], v[i][1] - t[i][1], v[i][2] - t[i][2]);
    percent[i] = (100 * d) / diagonal;
    if (w[i] > 0) matched.push(percent[i]);
  }
  matched.sort((a, b) => a - b);
  const p95 = matched.length ? matched[Math.min(matched.length - 1, Math.floor(0.95 * matched.length))] : 0;
  const scale = fixedScale || niceCeil(p95);
  const colours = new Float32Array(3 * v.length);
  for (let i = 0; i < v.length; i++) {
    const c = w[i] > 0 ? colour(percent[i] / scale) : REJECTED;
    colours.set(c, 3 * i);
  }
  return { colours, scale, matched: matched.length, p95 };
}

function correspondenceLines(doc) {
  const v = doc.vertices;
  const t = doc.correspondences.target_points;
  const w = doc.correspondences.weights;
  const matched = [];
  for (let i = 0; i < v.length; i++) if (w[i] > 0) matched.push(i);
  const step = Math.max(1, Math.ceil(matched.length / MAX_LINES));
  const chosen = matched.filter((_, k) => k % step === 0);
  const positions = new Float32Array(6 * chosen.length);
  chosen.forEach((i, k) => positions.set([...v[i], ...t[i]], 6 * k));
  const geometry = new BufferGeometry();
  geometry.setAttribute('position', new BufferAttribute(positions, 3));
  const lines = new LineSegments(geometry, new LineBasicMaterial({ color: 0xd03020 }));
  return { lines, shown: chosen.length, matched: matched.length };
}

function boundsOf(positions) {
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < positions.length; i += 3) {
    for (let k = 0; k < 3; k++) {
      lo[k] = Math.min(lo[k], positions[i + k]);
      hi[k] = Math.max(hi[k], positions[i + k]);
    }
  }
  return [lo, hi];
}

function frameCamera(objects) {
  const lo = new Vector3(Infinity, Infinity, Infinity);
  const hi = new Vector3(-Infinity, -Infinity, -Infinity);
  for (const object of objects) {
    object.geometry.computeBoundingBox();
    lo.min(object.geometry.boundingBox.min);
    hi.max(object.geometry.boundingBox.max);
  }
  const centre = lo.clone().add(hi).multiplyScalar(0.5);
  const size = hi.clone().sub(lo).length() || 1;
  camera.near = size / 1000;
  camera.far = size * 100;
  camera.position.copy(centre).add(new Vector3(0.35, 0.45, 1).normalize().multiplyScalar(size * 1.5));
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
}

// ------------------------------------------------------------------------------ panels
function showJob(job, diagonal) {
  const kind = isSequence ? 'sequence' : 'pair';
  $('job-title').textContent = isSequence ? 'sequence job' : 'job';
  $('job-id').textContent = job.id || jobId;
  $('job-status').textContent = job.status || '';
  $('job-status').dataset.status = job.status || '';
  table($('job'), jobRows(job, kind));
  table($('params'), paramRows(job.params), { params: true });
  const m = job.metrics && typeof job.metrics === 'object' ? job.metrics : null;
  const history = m && Array.isArray(m.energy_history) ? m.energy_history : [];
  $('plot-title').textContent = isSequence ? 'Energy after each refinement step' : 'Energy after each Gauss-Newton step';
  $('plot').replaceChildren(energyPlot(history, { unit: isSequence ? 'refinement steps' : 'steps' }));
  $('metrics-section').hidden = !m;
  if (!m) return;
  table($('metrics'), isSequence ? sequenceMetricRows(job, m, diagonal) : pairMetricRows(m, diagonal));
}

function showLegend(scale) {
  $('legend-bar').style.background = cssGradient();
  $('legend-ticks').replaceChildren(...[0, scale / 2, scale].map((v, i) => {
    const span = document.createElement('span');
    span.textContent = `${i === 2 ? '≥ ' : ''}${Number(v.toPrecision(3))} %`;
    return span;
  }));
}

// -------------------------------------------------------------------------------- load
let loaded = false;

async function load() {
  if (loaded) return;
  try {
    setStatus('loading the job…');
    const job = await api(jobPath);
    showJob(job, null);
    if (job.status !== 'succeeded' || job.results_expired) {
      if (TERMINAL.includes(job.status)) {
        setStatus(noResultText(job), job.status === 'cancelled' ? 'warn' : 'error');
        document.body.dataset.state = 'no-result';
      } else {
        const p = job.progress;
        const frames = p && p.num_frames ? `, ${p.frames_done} of ${p.num_frames} frames` : '';
        const share = p && Number.isFinite(p.fraction) ? ` (${Math.round(100 * p.fraction)} %${frames})` : '';
        setStatus(`the job is ${job.status || 'not finished'}${share}; waiting for its result…`);
        setTimeout(load, 2000);
      }
      return;
    }
    setStatus('loading geometry…');
    // the source and target may have been deleted since the job ran: show the result without them
    const optional = (promise) => promise.catch((error) => { if (error instanceof AuthError) throw error; return null; });
    if (isSequence) {
      await showSequence(job, {
        api, optional, surface, addLayer, residualColours, correspondenceLines, boundsOf, frameCamera, table,
        showLegend, requestRender, setStatus, fmt, distance, percent, showJob, colourToggle,
      });
      loaded = true;
      document.body.dataset.state = 'ready';
      requestRender();
      return;
    }
    const [source, result, doc, sourceFile, targetFile] = await Promise.all([
      optional(api(`/v1/geometries/${job.source}`)), api(job.links.result_glb, 'binary'), api(job.links.result_json),
      optional(api(`/v1/geometries/${job.source}/file.glb`, 'binary')),
      optional(api(`/v1/geometries/${job.target}/file.glb`, 'binary')),
    ]);
    const deformedGlb = parseGlb(result);
    const [lo, hi] = source ? source.bounds : boundsOf(deformedGlb.positions);
    const diagonal = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
    showJob(job, diagonal);
    const residuals = residualColours(doc, diagonal);
    const deformed = surface(deformedGlb, { vertexColors: true });
    deformed.geometry.setAttribute('color', new BufferAttribute(Float32Array.from(residuals.colours), 3));
    colourToggle(deformed, deformedGlb.colors, () => residuals.colours);
    const shown = [deformed];
    const missing = [];
    if (sourceFile) {
      const mesh = surface(parseGlb(sourceFile), { color: new Color(0x3b6fd8), transparent: true, opacity: 0.85 });
      addLayer('source', mesh, false);
      shown.push(mesh);
    } else missing.push('source');
    if (targetFile) {
      const mesh = surface(parseGlb(targetFile), { color: new Color(0x707070), wireframe: true, transparent: true,
        opacity: 0.3, depthWrite: false }, MeshBasicMaterial);
      addLayer('target', mesh, true);
      shown.push(mesh);
    } else missing.push('target');
    addLayer('result', deformed, true);
    const corr = correspondenceLines(doc);
    addLayer('lines', corr.lines, true);
    $('lines-count').textContent = `${corr.shown} of ${corr.matched}`;
    showLegend(residuals.scale);
    frameCamera(shown);
    loaded = true;
    const gone = missing.length ? `; the ${missing.join(' and ')} geometry is no longer stored` : '';
    setStatus(`${doc.vertices.length} vertices, ${residuals.matched} matched${gone}; drag to rotate, scroll to zoom`);
    document.body.dataset.state = 'ready';
    requestRender();
  } catch (error) {
    if (error instanceof AuthError) {
      askForKey(apiKey ? 'that key was refused; enter another' : 'this server needs an API key');
      setStatus('waiting for an API key', 'warn');
      return;
    }
    setStatus(String(error.message || error), 'error');
    document.body.dataset.state = 'error';
  }
}

load();
requestRender();
