// node validate.mjs FILE.glb ... -> one JSON line per file: the Khronos glTF-Validator's issue counts and messages.
import { readFileSync } from 'node:fs';
import validator from 'gltf-validator';

for (const path of process.argv.slice(2)) {
  const report = await validator.validateBytes(new Uint8Array(readFileSync(path)), { maxIssues: 50 });
  const { numErrors, numWarnings, messages } = report.issues;
  const info = report.info || {};
  console.log(JSON.stringify({ path, numErrors, numWarnings, messages, animationCount: info.animationCount,
    morphTargetCount: info.totalMorphTargets ?? null, info }));
}
