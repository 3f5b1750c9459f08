import { test } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { halfToFloat, parseRollout, sortBackToFront } from "../src/format.js";

test("float16 decoding", () => {
  assert.equal(halfToFloat(0x3c00), 1);
  assert.equal(halfToFloat(0xc000), -2);
  assert.equal(halfToFloat(0x3555), 0.333251953125);
  assert.equal(halfToFloat(0x0001), 2 ** -24);
  assert.equal(halfToFloat(0x7c00), Infinity);
});

test("a rollout written by warpgs decodes to its values", () => {
  // Written by tests/test_view.py with warpgs.view.encode_rollout; expected values beside it.
  const path = process.env.WARPGS_ROLLOUT_BIN;
  if (!path) return;
  const data = readFileSync(path);
  const r = parseRollout(data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength));
  const expected = JSON.parse(readFileSync(path + ".json", "utf8"));
  assert.equal(r.frames, expected.frames);
  assert.equal(r.gaussians, expected.gaussians);
  assert.deepEqual(Array.from(r.object), expected.object);
  const last = r.position(r.frames - 1);
  for (let k = 0; k < last.length; k++) assert.ok(Math.abs(last[k] - expected.last_position[k]) < 1e-6);
  const rot = r.rotation(0);
  for (let k = 0; k < rot.length; k++) assert.ok(Math.abs(rot[k] - expected.first_rotation[k]) < 1e-6);
});

test("back-to-front order", () => {
  const view = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, -5, 1]); // camera at z=+5 looking down -z
  const positions = new Float32Array([0, 0, 1, 0, 0, -1, 0, 0, 0]);
  assert.deepEqual(Array.from(sortBackToFront(positions, view, 3)), [1, 2, 0]);
});
