// Build the viewer into service/static/viewer/ (or the folder given as the first argument):
// viewer.js (three.js and src/, bundled and minified by esbuild), viewer.css, index.html.
//   npm ci && npm run build
import { copyFileSync, mkdirSync } from 'node:fs';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';

import { build } from 'esbuild';

const here = dirname(fileURLToPath(import.meta.url));
const out = resolve(process.argv[2] || join(here, '..', 'service', 'static', 'viewer'));
mkdirSync(out, { recursive: true });

await build({
  entryPoints: [join(here, 'src', 'main.js')],
  outfile: join(out, 'viewer.js'),
  bundle: true,
  minify: true,
  format: 'iife',
  target: 'es2020',
  legalComments: 'eof',
  charset: 'utf8',
  logLevel: 'warning',
});
for (const name of ['index.html', 'viewer.css']) copyFileSync(join(here, 'src', name), join(out, name));
console.log(`built the viewer into ${out}`);
