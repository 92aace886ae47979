// The residual colour scale (viridis, 11 stops), shared with the server's preview.png
// (service/exports/preview.py keeps the same stops). t in [0, 1] -> [r, g, b] in [0, 1].

export const STOPS = [
  [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530], [0.207, 0.372, 0.553],
  [0.164, 0.471, 0.558], [0.128, 0.567, 0.551], [0.135, 0.659, 0.518], [0.267, 0.749, 0.441],
  [0.478, 0.821, 0.318], [0.741, 0.873, 0.150], [0.993, 0.906, 0.144],
];
export const REJECTED = [0.62, 0.62, 0.62];

export function colour(t) {
  const x = Math.min(Math.max(Number.isFinite(t) ? t : 0, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(x), STOPS.length - 2);
  const f = x - i;
  const a = STOPS[i];
  const b = STOPS[i + 1];
  return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
}

export function cssGradient() {
  const parts = STOPS.map((c, i) => `rgb(${c.map((v) => Math.round(v * 255)).join(',')}) ${(100 * i / (STOPS.length - 1)).toFixed(1)}%`);
  return `linear-gradient(to right, ${parts.join(', ')})`;
}

// A round upper end for the scale: 1, 2 or 5 times a power of ten, at least `value`.
export function niceCeil(value) {
  if (!(value > 0)) return 1;
  const p = 10 ** Math.floor(Math.log10(value));
  for (const m of [1, 2, 5, 10]) if (m * p >= value * (1 - 1e-9)) return m * p;
  return 10 * p;
}
