// A minimal reader for the GLB files this service writes (service/exports/export.py,
// service/exports/gltf_animation.py): one mesh with one primitive, float32 POSITION, optional indices;
// mode 4 (triangles) or 0 (points); for sequence results one morph target per frame; optional COLOR_0
// (the source's or template's colors: float VEC3, linear as glTF has them; VEC4 and normalized
// unsigned components read too). Node transforms are not applied: the service writes none.

const GLB_MAGIC = 0x46546c67; // "glTF"
const CHUNK_JSON = 0x4e4f534a;
const CHUNK_BIN = 0x004e4942;
const COMPONENTS = { SCALAR: 1, VEC3: 3, VEC4: 4 };
const ARRAYS = { 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };

export function parseGlb(buffer) {
  const view = new DataView(buffer);
  if (buffer.byteLength < 20 || view.getUint32(0, true) !== GLB_MAGIC) throw new Error('not a GLB file');
  let offset = 12;
  let json = null;
  let bin = null;
  while (offset + 8 <= buffer.byteLength) {
    const length = view.getUint32(offset, true);
    const type = view.getUint32(offset + 4, true);
    const start = offset + 8;
    if (type === CHUNK_JSON) json = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, start, length)));
    else if (type === CHUNK_BIN) bin = buffer.slice(start, start + length);
    offset = start + length;
  }
  if (!json || !json.meshes || !json.meshes.length) throw new Error('the GLB holds no mesh');
  const primitive = json.meshes[0].primitives[0];
  const positions = readAccessor(json, bin, primitive.attributes.POSITION);
  const indices = primitive.indices === undefined ? null : readAccessor(json, bin, primitive.indices);
  const mode = primitive.mode === undefined ? 4 : primitive.mode;
  // a sequence result: one morph target (POSITION displacement) per frame
  const targets = (primitive.targets || []).map((target) => readAccessor(json, bin, target.POSITION));
  const colors = primitive.attributes.COLOR_0 === undefined ? null
    : linearColors(json, readAccessor(json, bin, primitive.attributes.COLOR_0), primitive.attributes.COLOR_0);
  return {
    positions: Float32Array.from(positions), indices: indices ? Uint32Array.from(indices) : null, mode, targets, colors,
  };
}

// COLOR_0 as linear RGB floats, 3 per vertex (alpha dropped; normalized integers scaled to [0, 1]).
function linearColors(json, values, index) {
  const accessor = json.accessors[index];
  const size = COMPONENTS[accessor.type];
  const scale = accessor.componentType === 5126 ? 1 : 1 / (2 ** (8 * values.BYTES_PER_ELEMENT) - 1);
  const out = new Float32Array(accessor.count * 3);
  for (let i = 0; i < accessor.count; i++) {
    for (let c = 0; c < 3; c++) out[3 * i + c] = values[size * i + c] * scale;
  }
  return out;
}

// The positions of morph target `index` applied with weight 1: base + displacement.
export function morphed(glb, index) {
  const out = Float32Array.from(glb.positions);
  const displacement = glb.targets[index];
  for (let i = 0; i < out.length; i++) out[i] += displacement[i];
  return out;
}

function readAccessor(json, bin, index) {
  const accessor = json.accessors[index];
  const bufferView = json.bufferViews[accessor.bufferView];
  const Array = ARRAYS[accessor.componentType];
  const size = COMPONENTS[accessor.type];
  if (!Array || !size) throw new Error(`unsupported accessor ${accessor.type}/${accessor.componentType}`);
  if (bufferView.byteStride && bufferView.byteStride !== size * Array.BYTES_PER_ELEMENT) {
    throw new Error('interleaved GLB buffers are not supported');
  }
  const byteOffset = (bufferView.byteOffset || 0) + (accessor.byteOffset || 0);
  const count = accessor.count * size;
  // copy: the typed array's offset must be a multiple of its element size
  return new Array(bin.slice(byteOffset, byteOffset + count * Array.BYTES_PER_ELEMENT));
}
