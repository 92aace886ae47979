// The home page at /: the caller's registration jobs and sequence jobs, newest first, with links to
// the viewer, the results and the API docs. Everything comes from the public API:
//   GET /v1/jobs?limit=&cursor=            { items: [job], next_cursor }
//   GET /v1/sequence-jobs?limit=&cursor=   the same for sequence jobs
// An API key, when the server wants one, is typed into the page and sent as X-API-Key, as the viewer
// does: kept in this tab's memory, or in sessionStorage (the viewer's entry) if asked; never in a URL.
// The lists are fetched again every few seconds while one of their jobs is queued or running.
(() => {
  'use strict';

  const KEY_STORAGE = 'deformreg.apiKey';
  // jobs per request: ?limit= in the page's address (1-200, the API's range), 50 without
  const PAGE_SIZE = Math.min(Math.max(Math.round(Number(new URLSearchParams(location.search).get('limit'))) || 50, 1), 200);
  const POLL_MS = 3000;
  const ACTIVE = new Set(['queued', 'running']);
  const KINDS = [
    { id: 'jobs', path: '/v1/jobs', viewer: '/viewer/jobs/', preview: true },
    { id: 'sequence-jobs', path: '/v1/sequence-jobs', viewer: '/viewer/sequence-jobs/', preview: false },
  ];

  const $ = (id) => document.getElementById(id);
  let apiKey = sessionStorage.getItem(KEY_STORAGE) || '';
  let timer = null;
  const state = Object.fromEntries(KINDS.map((k) => [k.id, { pages: 1, items: [], next: null }]));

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
    return as === 'json' ? response.json() : response.blob();
  }

  // ---------------------------------------------------------------------------- formatting
  const pad = (n) => String(n).padStart(2, '0');
  function when(iso) {
    if (!iso) return '';
    const t = new Date(iso);
    if (Number.isNaN(t.getTime())) return String(iso);
    return `${t.getFullYear()}-${pad(t.getMonth() + 1)}-${pad(t.getDate())} ${pad(t.getHours())}:${pad(t.getMinutes())}:${pad(t.getSeconds())}`;
  }

  function seconds(fromIso, toIso) {
    const s = (new Date(toIso) - new Date(fromIso)) / 1000;
    if (!fromIso || !toIso || !Number.isFinite(s) || s < 0) return '';
    return s < 120 ? `${s < 10 ? s.toFixed(1) : Math.round(s)} s` : `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  }

  const words = (key) => String(key || '').replace(/_/g, ' ');

  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === undefined || v === null || v === false) continue;
      if (k === 'dataset') Object.assign(node.dataset, v);
      else if (k === 'className') node.className = v;
      else node.setAttribute(k, String(v));
    }
    node.append(...children.filter((c) => c !== null && c !== undefined && c !== ''));
    return node;
  }

  function progressCell(job) {
    const p = job.progress;
    if (job.status === 'succeeded') {
      const took = seconds(job.started_at, job.finished_at);
      return el('td', {}, took ? `done in ${took}` : 'done');
    }
    if (!p) return el('td', { className: 'muted' }, job.status === 'queued' ? 'waiting for a worker' : '');
    const share = Number.isFinite(p.fraction) ? Math.max(0, Math.min(1, p.fraction)) : 0;
    const frames = Number.isFinite(p.num_frames) ? `${p.frames_done ?? 0} of ${p.num_frames} frames` : '';
    const stage = p.stage_name || (p.stage === 'deform' && Number.isFinite(p.num_stages)
      ? `deform, stiffness stage ${p.stage_index + 1}/${p.num_stages}` : words(p.stage));
    const text = `${Math.round(100 * share)} %${frames ? `, ${frames}` : ''}`;
    const fill = el('span');
    fill.style.width = `${(100 * share).toFixed(1)}%`;  // through the CSSOM: the page's CSP allows no style attributes
    const bar = el('span', { className: 'bar' }, fill);
    const active = ACTIVE.has(job.status);
    return el('td', {}, active ? bar : null, el('span', {}, active ? text : `stopped at ${text}`),
      stage ? el('span', { className: 'sub' }, stage) : null);
  }

  function statusCell(job) {
    const td = el('td', {}, el('span', { className: 'badge', dataset: { status: job.status || '' } }, job.status || '?'));
    const error = job.error && typeof job.error === 'object' ? job.error : null;
    if (job.status === 'failed' && error) {
      td.append(el('span', { className: 'sub error' }, `${words(error.code)}${error.detail ? `: ${error.detail}` : ''}`));
    } else if (job.status === 'cancelled') {
      td.append(el('span', { className: 'sub' }, 'stopped on request'));
    } else if (job.cancel_requested && ACTIVE.has(job.status)) {
      td.append(el('span', { className: 'sub' }, 'cancelling…'));
    }
    return td;
  }

  // a result link; with a key it is fetched with the key and saved (a plain link cannot send the header)
  function download(href, label, filename) {
    return el('a', { href, className: 'download', dataset: { filename } }, label);
  }

  function resultsCell(kind, job) {
    const id = job.id || '';
    const links = job.links || {};
    const viewer = el('a', { href: links.viewer || `${kind.viewer}${encodeURIComponent(id)}`, className: 'viewer' }, 'viewer');
    const td = el('td', { className: 'links' }, viewer);
    if (job.status === 'succeeded' && !job.results_expired) {
      td.append(download(links.result_glb || `${kind.path}/${id}/result.glb`, 'result.glb', `${id}.glb`),
        download(links.result_json || `${kind.path}/${id}/result.json`, 'result.json', `${id}.json`));
      if (kind.preview && links.preview_png) td.append(download(links.preview_png, 'preview.png', `${id}.png`));
    } else if (job.results_expired) {
      td.append(el('span', { className: 'muted' }, 'results deleted'));
    } else if (!ACTIVE.has(job.status)) {
      td.append(el('span', { className: 'muted' }, 'no result'));
    }
    return td;
  }

  function row(kind, job) {
    const id = job.id || '';
    const title = kind.id === 'jobs' ? `source ${job.source || '?'} → target ${job.target || '?'}`
      : `${Array.isArray(job.frames) ? job.frames.length : '?'} frames${job.template ? `, template ${job.template}` : ''}`;
    return el('tr', { dataset: { jobId: id, status: job.status || '' } },
      el('td', {}, el('code', { title: `${id}\n${title}` }, id.slice(0, 8)),
        el('span', { className: 'sub' }, kind.id === 'jobs' ? '' : title)),
      statusCell(job), progressCell(job),
      el('td', { title: job.created_at || '' }, when(job.created_at)),
      resultsCell(kind, job));
  }

  function render(kind) {
    const s = state[kind.id];
    const section = $(`section-${kind.id}`);
    section.querySelector('tbody').replaceChildren(...s.items.map((job) => row(kind, job)));
    section.querySelector('table').hidden = s.items.length === 0;
    section.querySelector('.empty').hidden = s.items.length > 0;
    section.querySelector('.more').hidden = !s.next;
  }

  // ------------------------------------------------------------------------------ loading
  // The pages shown so far, fetched again from the newest (a new job moves the others down)
  async function fetchKind(kind) {
    const s = state[kind.id];
    const items = [];
    let cursor = null;
    for (let page = 0; page < s.pages; page++) {
      const query = `?limit=${PAGE_SIZE}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ''}`;
      const body = await api(`${kind.path}${query}`);
      items.push(...(Array.isArray(body.items) ? body.items : []));
      cursor = body.next_cursor || null;
      if (!cursor) break;
    }
    const seen = new Set();
    s.items = items.filter((j) => !seen.has(j.id) && seen.add(j.id));
    s.next = cursor;
  }

  function setStatus(text, kind = 'info') {
    $('status').textContent = text;
    $('status').dataset.kind = kind;
  }

  async function refresh() {
    clearTimeout(timer);
    timer = null;
    try {
      await Promise.all(KINDS.map(fetchKind));
      KINDS.forEach(render);
      $('key-form').hidden = true;
      const all = KINDS.flatMap((k) => state[k.id].items);
      const active = all.filter((j) => ACTIVE.has(j.status)).length;
      const now = new Date();
      const stamp = `${pad(now.getHours())}:${pad(now.getMinutes())}:${pad(now.getSeconds())}`;
      setStatus(active ? `${active} job${active === 1 ? '' : 's'} queued or running; updating every ${POLL_MS / 1000} s (last at ${stamp})`
        : `${all.length} job${all.length === 1 ? '' : 's'} shown, none running (updated at ${stamp})`);
      document.body.dataset.state = 'ready';
      document.body.dataset.polling = String(active > 0);
      if (active > 0) timer = setTimeout(refresh, POLL_MS);
    } catch (error) {
      document.body.dataset.polling = 'false';
      if (error instanceof AuthError) {
        $('key-form').hidden = false;
        $('key-message').textContent = apiKey ? 'that key was refused; enter another' : 'this server needs an API key';
        $('key-input').focus();
        setStatus('waiting for an API key', 'warn');
        document.body.dataset.state = 'needs-key';
        return;
      }
      setStatus(String(error.message || error), 'error');
      document.body.dataset.state = 'error';
    }
  }

  // --------------------------------------------------------------------------------- events
  $('key-form').addEventListener('submit', (event) => {
    event.preventDefault();
    apiKey = $('key-input').value.trim();
    $('key-input').value = '';
    if ($('key-remember').checked) sessionStorage.setItem(KEY_STORAGE, apiKey);
    else sessionStorage.removeItem(KEY_STORAGE);
    refresh();
  });

  $('key-forget').addEventListener('click', () => {
    apiKey = '';
    sessionStorage.removeItem(KEY_STORAGE);
  });

  $('refresh').addEventListener('click', () => refresh());

  for (const kind of KINDS) {
    $(`section-${kind.id}`).querySelector('.more').addEventListener('click', () => {
      state[kind.id].pages += 1;
      refresh();
    });
  }

  document.addEventListener('click', async (event) => {
    const link = event.target.closest && event.target.closest('a.download');
    if (!link || !apiKey || event.button !== 0 || event.ctrlKey || event.metaKey || event.shiftKey) return;
    event.preventDefault();
    try {
      const url = URL.createObjectURL(await api(link.getAttribute('href'), 'blob'));
      const a = el('a', { href: url, download: link.dataset.filename || '' });
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
    } catch (error) {
      setStatus(String(error.message || error), 'error');
    }
  });

  refresh();
})();
