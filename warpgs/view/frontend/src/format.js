// Decoder of the binary rollout format written by warpgs/view/frames.py (see that file for the layout).

const HEADER_BYTES = 32;
const STATIC_BYTES = 12; // 3 f16 scale, 4 u8 rgba, u16 object
const FRAME_BYTES = 14; // 3 f16 position, 4 f16 rotation (w, x, y, z)

// float16 -> float32 for every 16-bit pattern, built once.
const HALF = (() => {
  const table = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const sign = h & 0x8000 ? -1 : 1;
    const exponent = (h >> 10) & 0x1f;
    const mantissa = h & 0x3ff;
    if (exponent === 0) table[h] = sign * 2 ** -14 * (mantissa / 1024);
    else if (exponent === 31) table[h] = mantissa ? NaN : sign * Infinity;
    else table[h] = sign * 2 ** (exponent - 15) * (1 + mantissa / 1024);
  }
  return table;
})();

export function halfToFloat(bits) {
  return HALF[bits];
}

/** Parse a rollout buffer: {frames, gaussians, objects, scale, rgba, object, position(t), rotation(t)}. */
export function parseRollout(buffer) {
  if (buffer.byteLength < HEADER_BYTES) throw new Error(`rollout: ${buffer.byteLength} bytes, no header`);
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  const version = view.getUint32(4, true);
  if (magic !== "WGSF" || version !== 1) throw new Error(`rollout: not a version-1 warpgs buffer (${magic} v${version})`);
  const frames = view.getUint32(8, true);
  const n = view.getUint32(12, true);
  const objects = view.getUint32(16, true);
  const expected = HEADER_BYTES + n * STATIC_BYTES + frames * n * FRAME_BYTES;
  if (buffer.byteLength !== expected) throw new Error(`rollout: ${buffer.byteLength} bytes, header says ${expected}`);
  const scale = new Float32Array(3 * n);
  const rgba = new Uint8Array(4 * n);
  const object = new Uint16Array(n);
  for (let i = 0; i < n; i++) {
    const o = HEADER_BYTES + i * STATIC_BYTES;
    for (let k = 0; k < 3; k++) scale[3 * i + k] = HALF[view.getUint16(o + 2 * k, true)];
    for (let k = 0; k < 4; k++) rgba[4 * i + k] = view.getUint8(o + 6 + k);
    object[i] = view.getUint16(o + 10, true);
  }
  const framesStart = HEADER_BYTES + n * STATIC_BYTES;
  const halves = new Uint16Array(buffer.slice(framesStart)); // T x N x 7
  return {
    frames, gaussians: n, objects, scale, rgba, object,
    /** (N*3) float32 positions of frame t. */
    position(t) {
      const out = new Float32Array(3 * n);
      const base = t * n * 7;
      for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) out[3 * i + k] = HALF[halves[base + 7 * i + k]];
      return out;
    },
    /** (N*4) float32 rotations w, x, y, z of frame t. */
    rotation(t) {
      const out = new Float32Array(4 * n);
      const base = t * n * 7;
      for (let i = 0; i < n; i++) for (let k = 0; k < 4; k++) out[4 * i + k] = HALF[halves[base + 7 * i + 3 + k]];
      return out;
    },
  };
}

/** Back-to-front order of n points by view depth (16-bit counting sort, as web splat viewers do). */
export function sortBackToFront(positions, view, n) {
  const depth = new Float32Array(n);
  let lo = Infinity;
  let hi = -Infinity;
  for (let i = 0; i < n; i++) {
    // camera-space z of a column-major view matrix; the camera looks down -z, so larger z is nearer
    const z = view[2] * positions[3 * i] + view[6] * positions[3 * i + 1] + view[10] * positions[3 * i + 2] + view[14];
    depth[i] = z;
    if (z < lo) lo = z;
    if (z > hi) hi = z;
  }
  const scale = hi > lo ? 65535 / (hi - lo) : 0;
  const counts = new Uint32Array(65537);
  const keys = new Uint16Array(n);
  for (let i = 0; i < n; i++) {
    keys[i] = Math.min(65535, Math.floor((depth[i] - lo) * scale));
    counts[keys[i] + 1]++;
  }
  for (let k = 1; k < counts.length; k++) counts[k] += counts[k - 1];
  const order = new Uint32Array(n);
  for (let i = 0; i < n; i++) order[counts[keys[i]]++] = i; // farthest (most negative z) first
  return order;
}
