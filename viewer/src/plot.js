// The energy after each solver step as a small SVG line plot (log scale when the energy spans > 2 decades).
// history[k] is the energy after step k + 1 (the solver records no energy before its first step), so the
// x axis runs from step 1 to step history.length, and the count it names is the steps' count: the same
// number as the metrics' Gauss-Newton steps (RegistrationResult.iterations).

const NS = 'http://www.w3.org/2000/svg';

function el(name, attrs, text) {
  const node = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  return node;
}

export function energyPlot(history, { width = 260, height = 120, unit = 'steps' } = {}) {
  const svg = el('svg', { viewBox: `0 0 ${width} ${height}`, width, height, role: 'img', class: 'plot' });
  const values = history.filter((e) => Number.isFinite(e));
  if (values.length < 1) {
    svg.appendChild(el('text', { x: 8, y: height / 2 }, 'no energy recorded'));
    return svg;
  }
  const pad = { left: 52, right: 6, top: 6, bottom: 18 };
  const lo = Math.min(...values);
  const hi = Math.max(...values);
  const log = lo > 0 && hi / lo > 100;
  const f = (e) => (log ? Math.log10(e) : e);
  const y0 = f(lo);
  const y1 = f(hi) > y0 ? f(hi) : y0 + 1;
  const n = Math.max(history.length - 1, 1);  // step 1 at the left edge, the last step at the right
  const x = (i) => pad.left + (history.length > 1 ? i / n : 0.5) * (width - pad.left - pad.right);
  const y = (e) => height - pad.bottom - ((f(e) - y0) / (y1 - y0)) * (height - pad.top - pad.bottom);
  const points = history.map((e, i) => (Number.isFinite(e) ? `${x(i).toFixed(1)},${y(e).toFixed(1)}` : null))
    .filter(Boolean).join(' ');
  svg.appendChild(el('rect', { x: pad.left, y: pad.top, width: width - pad.left - pad.right,
    height: height - pad.top - pad.bottom, class: 'frame' }));
  svg.appendChild(el('polyline', { points, class: 'line' }));
  if (values.length === 1) svg.appendChild(el('circle', { cx: x(history.findIndex(Number.isFinite)), cy: y(values[0]), r: 2.5, class: 'dot' }));
  svg.appendChild(el('text', { x: pad.left - 4, y: pad.top + 8, 'text-anchor': 'end' }, fmt(hi)));
  if (hi > lo) svg.appendChild(el('text', { x: pad.left - 4, y: height - pad.bottom, 'text-anchor': 'end' }, fmt(lo)));
  if (history.length > 1) svg.appendChild(el('text', { x: pad.left, y: height - 4 }, '1'));
  svg.appendChild(el('text', { x: width - pad.right, y: height - 4, 'text-anchor': 'end', class: 'count' },
    `${history.length} ${history.length === 1 ? unit.replace(/s$/, '') : unit}${log ? ', log scale' : ''}`));
  return svg;
}

export function fmt(v) {
  if (v === null || v === undefined) return 'n/a';
  if (typeof v !== 'number') return String(v);
  if (Number.isInteger(v)) return String(v);
  const a = Math.abs(v);
  if (!Number.isFinite(v)) return 'n/a';
  return a !== 0 && (a < 1e-3 || a >= 1e5) ? v.toExponential(2) : String(Number(v.toPrecision(4)));
}
