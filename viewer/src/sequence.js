// A sequence job in the viewer (/viewer/sequence-jobs/{id}): the template deformed into every frame,
// read from the animated result.glb (one morph target per frame), coloured by that frame's residuals
// from result.json, with that frame's correspondences and its uploaded geometry as the target layer.
// A slider picks the frame; play/pause steps through them at the job's frame rate.
//   GET /v1/sequence-jobs/{id}/result.glb, .json     morph targets; per-frame correspondences, metrics
//   GET /v1/geometries/{frame id}/file.glb            each frame's geometry, fetched when first shown
//   GET /v1/sequence-jobs/{id}/fused_template.glb       the template refitted to all frames, when the job has one
//   GET /v1/sequence-jobs/{id}/template_mesh.glb        the point-cloud template meshed, animated, when the job has one

import { BufferAttribute, Color, Group, MeshBasicMaterial } from 'three';

import { niceCeil } from './colormap.js';
import { morphed, parseGlb } from './glb.js';

const $ = (id) => document.getElementById(id);

// ui: the page's helpers (main.js), passed in rather than imported so the modules do not import each other.
export async function showSequence(job, ui) {
  const fusedLink = job.links.fused_template_glb;
  const meshLink = job.links.template_mesh_glb;
  const [buffer, doc, fusedBuffer, meshBuffer] = await Promise.all([ui.api(job.links.result_glb, 'binary'),
    ui.api(job.links.result_json), fusedLink ? ui.optional(ui.api(fusedLink, 'binary')) : null,
    meshLink ? ui.optional(ui.api(meshLink, 'binary')) : null]);
  const glb = parseGlb(buffer);
  const count = doc.frames.length;
  if (glb.targets.length !== count) {
    throw new Error(`result.glb has ${glb.targets.length} morph targets for ${count} frames`);
  }
  const [lo, hi] = ui.boundsOf(glb.positions);
  const diagonal = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
  ui.showJob(job, diagonal);  // the frame noise as % of the template's diagonal too
  // one colour scale for the whole sequence, so colours compare across frames: the largest per-frame p95
  const scale = niceCeil(Math.max(...doc.frames.map((f) => ui.residualColours(f, diagonal).p95), 1e-6));

  const template = ui.surface(glb, { color: new Color(0x3b6fd8), transparent: true, opacity: 0.85 });
  const deformed = ui.surface({ ...glb, positions: morphed(glb, 0) }, { vertexColors: true });
  deformed.geometry.setAttribute('color', new BufferAttribute(new Float32Array(glb.positions.length), 3));
  let current = -1;
  const residuals = () => ui.residualColours(doc.frames[current], diagonal, scale).colours;
  const showingColours = ui.colourToggle(deformed, glb.colors, residuals);
  const targets = new Group();
  const lines = ui.correspondenceLines(doc.frames[0]).lines;
  ui.addLayer('source', template, false);
  ui.addLayer('target', targets, true);
  ui.addLayer('result', deformed, true);
  ui.addLayer('lines', lines, true);
  const layers = [template, deformed];
  if (fusedBuffer) {  // in the template's pose, beside the template it was refitted from
    const fused = ui.surface(parseGlb(fusedBuffer), { color: new Color(0xd8833b), transparent: true, opacity: 0.85 });
    ui.addLayer('fused', fused, false);
    $('label-fused').hidden = false;
    layers.push(fused);
  }
  document.body.dataset.fusedTemplate = fusedBuffer ? 'available' : 'none';
  // the template meshed, animated like result.glb (a morph target per frame): it follows the slider
  const meshGlb = meshBuffer ? parseGlb(meshBuffer) : null;
  const templateMesh = meshGlb && meshGlb.targets.length === count
    ? ui.surface({ ...meshGlb, positions: morphed(meshGlb, 0) }, { color: new Color(0x4aa36b) }) : null;
  if (templateMesh) {
    ui.addLayer('mesh', templateMesh, false);
    $('label-mesh').hidden = false;
    layers.push(templateMesh);
  }
  document.body.dataset.templateMesh = templateMesh ? 'available' : 'none';
  $('label-source').textContent = 'template';
  $('label-target').textContent = 'frame geometry';
  $('diagonal-of').textContent = 'template';
  $('colors-of').textContent = 'template';

  const frameMeshes = new Map(); // geometry id -> Promise of its mesh (null when it is no longer stored)
  const frameMesh = (id) => {
    if (!frameMeshes.has(id)) {
      frameMeshes.set(id, ui.optional(ui.api(`/v1/geometries/${id}/file.glb`, 'binary')).then((data) => data
        && ui.surface(parseGlb(data), { color: new Color(0x707070), wireframe: true, transparent: true, opacity: 0.3,
          depthWrite: false }, MeshBasicMaterial)));
    }
    return frameMeshes.get(id);
  };

  const slider = $('frame-slider');
  async function setFrame(index) {
    current = index;
    const position = deformed.geometry.getAttribute('position');
    position.array.set(morphed(glb, index));
    position.needsUpdate = true;
    if (deformed.isMesh) deformed.geometry.computeVertexNormals();
    deformed.geometry.computeBoundingSphere();
    if (templateMesh) {
      const meshPosition = templateMesh.geometry.getAttribute('position');
      meshPosition.array.set(morphed(meshGlb, index));
      meshPosition.needsUpdate = true;
      templateMesh.geometry.computeVertexNormals();
      templateMesh.geometry.computeBoundingSphere();
    }
    const frame = doc.frames[index];
    const colours = deformed.geometry.getAttribute('color');
    colours.array.set(showingColours() ? glb.colors : residuals());
    colours.needsUpdate = true;
    const corr = ui.correspondenceLines(frame);
    lines.geometry.dispose();
    lines.geometry = corr.lines.geometry;
    $('lines-count').textContent = `${corr.shown} of ${corr.matched}`;
    slider.value = String(index);
    $('frame-label').textContent = `${index + 1} of ${count}`;
    const m = frame.metrics || {};
    const of = 'the template diagonal';
    ui.table($('frame-metrics'), [
      ['residual mean', ui.distance(m.residual_mean, diagonal, of), 'distance of a deformed vertex to its match'],
      ['residual p95', ui.distance(m.residual_p95, diagonal, of), '95th percentile of that distance'],
      ['matched', m.matched_fraction === undefined ? null : `${ui.percent(m.matched_fraction)} of the vertices`],
      ['Gauss-Newton steps', m.iterations, "steps of this frame's tracking fit"],
      ['energy', (m.energies || {}).total, 'the frame\'s total energy (no unit)'],
    ]);
    document.body.dataset.frameIndex = String(index);
    ui.requestRender();
    const mesh = await frameMesh(job.frames[index]);
    if (current !== index) return; // another frame was picked meanwhile
    targets.clear();
    if (mesh) targets.add(mesh);
    document.body.dataset.targetFrame = String(index);
    ui.requestRender();
  }

  let timer = null;
  const stop = () => {
    if (timer !== null) clearInterval(timer);
    timer = null;
    $('play').textContent = 'play';
    document.body.dataset.playing = 'false';
  };
  const play = () => {
    timer = setInterval(() => setFrame((current + 1) % count), 1000 / (job.frame_rate || 10));
    $('play').textContent = 'pause';
    document.body.dataset.playing = 'true';
  };
  slider.max = String(count - 1);
  slider.addEventListener('input', () => { stop(); setFrame(Number(slider.value)); });
  $('play').addEventListener('click', () => (timer === null ? play() : stop()));
  $('play').disabled = count < 2;
  $('frames-panel').hidden = false;
  stop();

  await setFrame(0);
  ui.frameCamera(layers);
  ui.showLegend(scale);
  const fusedNote = fusedBuffer ? '; the fused template is a layer' : '';
  ui.setStatus(`${count} frames, ${glb.positions.length / 3} template vertices${fusedNote}; drag the slider or press play`);
}
