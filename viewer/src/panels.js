// The side panel's tables: the job (status, times, why it stopped), its metrics with units, its
// parameters. A row is [label, value] or [label, value, note]; a row whose value is null or undefined
// is left out, so a field the job does not have never shows as "undefined". Values: a number (formatted),
// a string, or { text, sub } (a second, smaller line, e.g. the same distance in the source's units).

import { fmt } from './plot.js';

// timings entries that count things rather than seconds (the sequence solver reports both in one map)
const COUNT_KEYS = /(_iterations|_passes|_refits|_factorizations|_solves)$/;

const STOPPED = {
  cancelled: 'stopped on request before it finished',
  failed: 'stopped by an error',
};

export const present = (v) => v !== null && v !== undefined && !(typeof v === 'number' && Number.isNaN(v));

export function seconds(v) {
  if (!present(v) || typeof v !== 'number') return null;
  if (v >= 120) return `${fmt(v)} s (${Math.floor(v / 60)} min ${Math.round(v % 60)} s)`;
  return `${fmt(v)} s`;
}

export function percent(fraction) {
  return present(fraction) && typeof fraction === 'number' ? `${fmt(100 * fraction)} %` : null;
}

// A distance in the caller's units, shown as % of `diagonal` first and in units below
export function distance(value, diagonal, of = 'the diagonal') {
  if (!present(value) || typeof value !== 'number') return null;
  if (!diagonal) return `${fmt(value)} (source units)`;
  return { text: `${fmt((100 * value) / diagonal)} % of ${of}`, sub: `${fmt(value)} in source units` };
}

// "2026-12-18T18:51:05.718948Z" -> the local date and time, to the second
export function when(iso) {
  if (!iso) return null;
  const t = new Date(iso);
  if (Number.isNaN(t.getTime())) return String(iso);
  const pad = (n) => String(n).padStart(2, '0');
  return `${t.getFullYear()}-${pad(t.getMonth() + 1)}-${pad(t.getDate())} ${pad(t.getHours())}:${pad(t.getMinutes())}:${pad(t.getSeconds())}`;
}

export function elapsed(fromIso, toIso) {
  if (!fromIso || !toIso) return null;
  const s = (new Date(toIso) - new Date(fromIso)) / 1000;
  return Number.isFinite(s) && s >= 0 ? s : null;
}

// "linear_solve" -> "linear solve" (labels wrap at word boundaries)
export const words = (key) => String(key).replace(/_/g, ' ');

function valueText(v, params) {  // params: as the API spells them (true, not "yes")
  if (typeof v === 'boolean') return params ? String(v) : (v ? 'yes' : 'no');
  if (Array.isArray(v)) return v.map((x) => valueText(x, params)).join(', ');
  if (typeof v === 'object' && v !== null) {
    return Object.entries(v).map(([k, x]) => `${params ? k : words(k)}: ${valueText(x, params)}`).join('; ');
  }
  return fmt(v);
}

// A parameter's name as the API spells it, with a line-break opportunity after each underscore
function paramName(node, name) {
  String(name).split('_').forEach((part, i, all) => {
    node.append(part + (i < all.length - 1 ? '_' : ''));
    if (i < all.length - 1) node.append(document.createElement('wbr'));
  });
}

export function table(node, rows, { params = false } = {}) {  // params: label with the API's names
  node.classList.add('kv');
  node.replaceChildren(...rows.filter((row) => row && (row.group || present(row[1]))).map((row) => {
    const tr = document.createElement('tr');
    if (row.group) {  // a heading row over the rows that follow
      const th = document.createElement('th');
      th.colSpan = 2;
      th.className = 'group';
      th.textContent = row.group;
      tr.append(th);
      return tr;
    }
    const [k, v, note] = row;
    const th = document.createElement('th');
    const td = document.createElement('td');
    if (params) paramName(th, k);
    else th.textContent = k;
    if (note) th.title = note;
    if (typeof v === 'object' && v !== null && 'text' in v) {
      td.append(v.text);
      if (present(v.sub)) {
        const sub = document.createElement('span');
        sub.className = 'sub';
        sub.textContent = v.sub;
        td.append(sub);
      }
    } else {
      td.textContent = valueText(v, params);
    }
    if (row.className) tr.className = row.className;
    tr.append(th, td);
    return tr;
  }));
}

// The parameters, a nested section (a sequence job's "registration") as a titled group
export function paramRows(params) {
  const value = (v) => (v === null || v === undefined ? 'not set' : v);
  const entries = Object.entries(params || {});
  const isSection = (v) => v && typeof v === 'object' && !Array.isArray(v);
  const rows = entries.filter(([, v]) => !isSection(v)).map(([k, v]) => [k, value(v)]);
  for (const [k, section] of entries.filter(([, v]) => isSection(v))) {
    rows.push({ group: k }, ...Object.entries(section).map(([kk, vv]) => [kk, value(vv)]));
  }
  return rows;
}

// Seconds per phase; the entries that are counts (sequence jobs) plain
export function timingRows(timings) {
  return Object.entries(timings || {}).map(([k, v]) => (COUNT_KEYS.test(k)
    ? [words(k), typeof v === 'number' ? Math.round(v) : v, 'a count, not a time']
    : [words(k), seconds(v), k.startsWith('cpu_') ? 'processor time' : 'wall-clock time']));
}

// The job itself: status, why it stopped, when
export function jobRows(job, kind) {
  const rows = [['status', job.status]];
  const error = job.error && typeof job.error === 'object' ? job.error : null;
  if (job.status === 'cancelled') {
    rows.push(['reason', STOPPED.cancelled]);
    if (error) rows.push(['earlier run', `${words(error.code || 'error')}: ${error.detail || ''}`.trim()]);
  } else if (job.status === 'failed') {
    rows.push(['reason', error ? words(error.code || 'error') : STOPPED.failed]);
    if (error && error.detail) rows.push(['detail', error.detail, null]);
  } else if (error) {
    rows.push(['earlier run', `${words(error.code || 'error')}: ${error.detail || ''}`.trim(), 'the run was repeated']);
  }
  const p = job.progress;
  if (p && job.status !== 'succeeded') {
    const frames = present(p.num_frames) ? `, ${fmt(p.frames_done)} of ${fmt(p.num_frames)} frames` : '';
    const stage = p.stage_name || (p.stage === 'deform' && present(p.num_stages)
      ? `deform, stiffness stage ${fmt(p.stage_index + 1)} of ${fmt(p.num_stages)}` : (p.stage ? words(p.stage) : null));
    const label = job.status === 'queued' || job.status === 'running' ? 'progress' : 'stopped at';
    const done = Number.isFinite(p.fraction) ? `${(100 * p.fraction).toFixed(1)} % done` : 'not reported';
    rows.push([label, { text: `${done}${frames}`, sub: stage }]);
  }
  rows.push(['created', when(job.created_at)], ['started', when(job.started_at)], ['finished', when(job.finished_at)]);
  rows.push(['run time', seconds(elapsed(job.started_at, job.finished_at)), 'from started to finished']);
  if (job.attempts > 1) rows.push(['runs', job.attempts, 'runs started (a run is repeated when its worker dies)']);
  if (kind === 'sequence') rows.push(['frames', Array.isArray(job.frames) ? job.frames.length : null]);
  if (job.num_landmarks) rows.push(['landmarks', job.num_landmarks]);
  if (job.results_expired) rows.push(['results', 'deleted (past the retention time)']);
  return rows;
}

// The status line under the view for a job that has no result to show
export function noResultText(job) {
  const error = job.error && typeof job.error === 'object' ? job.error : null;
  if (job.status === 'cancelled') return 'the job was cancelled before it finished; there is no result to show';
  if (job.status === 'failed') {
    const why = error ? `: ${words(error.code || 'error')}${error.detail ? `, ${error.detail}` : ''}` : '';
    return `the job failed${why}; there is no result to show`;
  }
  if (job.results_expired) return 'the job succeeded, but its results have been deleted (past the retention time)';
  return `the job ended as ${job.status}; there is no result to show`;
}

export function pairMetricRows(m, diagonal) {
  const g = m.global_matching && typeof m.global_matching === 'object' ? m.global_matching : {};
  return [
    ['Gauss-Newton steps', m.iterations, 'steps of the non-rigid solve (the rigid pre-alignment not counted); '
      + 'the energy chart has one point per step'],
    ['converged', typeof m.converged === 'boolean' ? (m.converged ? 'yes' : 'no, stopped at max_iterations') : null,
      'the last stiffness stage met the tolerance'],
    ['matched', present(m.matched_fraction) ? `${percent(m.matched_fraction)} of the vertices` : null,
      'vertices with an accepted match'],
    ['residual mean', distance(m.residual_mean, diagonal), 'distance of a deformed vertex to its match'],
    ['residual p95', distance(m.residual_p95, diagonal), '95th percentile of that distance'],
    ['final energy', m.final_energy, 'the solver\'s objective after the last step (no unit)'],
    ['vertices', m.num_vertices],
    ['graph nodes', m.num_nodes],
    ...(Object.keys(g).length ? [
      { group: 'global matching' },
      ['guided solve', typeof g.guided_solve === 'boolean' ? (g.guided_solve ? 'ran' : 'not needed') : null],
      ['kept', g.kept ? `the ${g.kept} solve` : null],
      ['disagreement', percent(g.disagreement), 'sampled points whose geodesic match disagreed'],
      ['guides', g.guides], ['anchors', g.anchors],
      ['guided steps', g.guided_iterations], ['polish steps', g.polish_iterations],
    ] : []),
    ...(m.timings && Object.keys(m.timings).length ? [{ group: 'times' }, ...timingRows(m.timings)] : []),
  ];
}

export function sequenceMetricRows(job, m, diagonal) {
  const g = m.first_frame_global_matching && typeof m.first_frame_global_matching === 'object'
    ? m.first_frame_global_matching : {};
  return [
    ['frames', m.num_frames ?? (Array.isArray(job.frames) ? job.frames.length : null)],
    ['graph nodes', m.num_nodes],
    ['frame rate', present(job.frame_rate) ? `${fmt(job.frame_rate)} frames/s` : null],
    ['refinement steps', Array.isArray(m.energy_history) ? m.energy_history.length : null,
      'steps of the global refinement; the energy chart has one point per step'],
    ['frame noise', distance(Number.isFinite(m.frame_noise) ? m.frame_noise : null, diagonal, 'the template diagonal'),
      'σ of the first frame\'s point-to-plane offsets after its fit'],
    ['frame stiffness', Number.isFinite(m.frame_stiffness) ? m.frame_stiffness : null, 'the ARAP weight of the frame fits'],
    ['threads', m.threads],
    ...(g.kept ? [['first frame kept', `the ${g.kept} solve`, 'global matching of the template to the first frame']] : []),
    ...(m.timings && Object.keys(m.timings).length ? [{ group: 'times' }, ...timingRows(m.timings)] : []),
  ];
}
