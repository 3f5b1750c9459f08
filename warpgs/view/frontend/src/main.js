// The warpgs rollout viewer: prediction and ground truth of a test scene as depth-sorted 3D Gaussian splats.
import { mat4, vec3 } from "gl-matrix";
import { parseRollout, sortBackToFront } from "./format.js";

const PALETTE = [[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
  [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [170, 110, 40]];
const FPS = 30;

const VERTEX = `#version 300 es
precision highp float;
in vec2 corner;                 // quad corner in [-1, 1]^2
in vec3 center; in vec4 rotation; in vec3 scale; in vec4 color;
uniform mat4 view, projection; uniform vec2 focal, viewport;
out vec4 vColor; out vec2 vOffset; out vec3 vConic;
mat3 quatToMatrix(vec4 q) {     // w, x, y, z
  float w = q.x, x = q.y, y = q.z, z = q.w;
  return mat3(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y),
              2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x),
              2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y));
}
void main() {
  vec4 cam = view * vec4(center, 1.0);
  if (cam.z > -0.01) { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); return; }   // behind the camera
  mat3 M = quatToMatrix(normalize(rotation)) * mat3(scale.x, 0.0, 0.0, 0.0, scale.y, 0.0, 0.0, 0.0, scale.z);
  mat3 sigma = M * transpose(M);
  mat3 W = mat3(view);
  float z = -cam.z;
  mat3 J = mat3(focal.x / z, 0.0, 0.0, 0.0, focal.y / z, 0.0, focal.x * cam.x / (z * z), focal.y * cam.y / (z * z), 0.0);
  mat3 T = J * W;
  mat3 cov = T * sigma * transpose(T);
  float a = cov[0][0] + 0.3, b = cov[0][1], c = cov[1][1] + 0.3;            // EWA low-pass dilation
  float det = a * c - b * b;
  if (det <= 0.0) { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); return; }
  float mid = 0.5 * (a + c), spread = sqrt(max(0.1, mid * mid - det));
  float radius = ceil(3.0 * sqrt(mid + spread));                            // 3 sigma [px]
  vec4 clip = projection * cam;
  vec2 ndc = clip.xy / clip.w;
  vOffset = corner * radius;                                               // pixel offset from the centre
  vConic = vec3(c, -b, a) / det;
  vColor = color;
  gl_Position = vec4(ndc + vOffset * 2.0 / viewport, clip.z / clip.w, 1.0);
}`;

const FRAGMENT = `#version 300 es
precision highp float;
in vec4 vColor; in vec2 vOffset; in vec3 vConic;
out vec4 fragColor;
void main() {
  vec2 d = vOffset;                                                        // pixels, y up like the conic
  float power = -0.5 * (vConic.x * d.x * d.x + vConic.z * d.y * d.y) - vConic.y * d.x * d.y;
  if (power > 0.0) discard;
  float alpha = min(0.99, vColor.a * exp(power));
  if (alpha < 1.0 / 255.0) discard;
  fragColor = vec4(vColor.rgb * alpha, alpha);                              // premultiplied, back to front
}`;

function compile(gl, type, source) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
  return shader;
}

class SplatRenderer {
  constructor(canvas) {
    const gl = canvas.getContext("webgl2", { antialias: false, premultipliedAlpha: true });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    this.program = program;
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    const quad = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, quad);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
    const cornerLoc = gl.getAttribLocation(program, "corner");
    gl.enableVertexAttribArray(cornerLoc);
    gl.vertexAttribPointer(cornerLoc, 2, gl.FLOAT, false, 0, 0);
    this.instances = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.instances);
    const stride = 14 * 4; // center 3, rotation 4, scale 3, color 4
    let offset = 0;
    for (const [name, size] of [["center", 3], ["rotation", 4], ["scale", 3], ["color", 4]]) {
      const loc = gl.getAttribLocation(program, name);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, gl.FLOAT, false, stride, offset);
      gl.vertexAttribDivisor(loc, 1);
      offset += size * 4;
    }
    this.count = 0;
  }

  /** Upload splats (sorted back to front): interleaved center, rotation, scale, color per splat. */
  upload(data, count) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.instances);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.DYNAMIC_DRAW);
    this.count = count;
  }

  draw(view, projection, focal) {
    const gl = this.gl;
    const { width, height } = gl.canvas;
    gl.viewport(0, 0, width, height);
    gl.clearColor(0.08, 0.08, 0.1, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.useProgram(this.program);
    gl.uniformMatrix4fv(gl.getUniformLocation(this.program, "view"), false, view);
    gl.uniformMatrix4fv(gl.getUniformLocation(this.program, "projection"), false, projection);
    gl.uniform2f(gl.getUniformLocation(this.program, "focal"), focal, focal);
    gl.uniform2f(gl.getUniformLocation(this.program, "viewport"), width, height);
    gl.bindVertexArray(this.vao);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, this.count);
  }
}

const state = { scenes: [], scene: null, meta: null, pred: null, gt: null, frame: 0, playing: false,
  colour: "true", show: "both", yaw: 0.8, pitch: 0.5, distance: 1.2, target: [0, 0, 0.05], dirty: true };

const $ = (id) => document.getElementById(id);

function splatArray(parts) {
  // parts: [{rollout, frame, tint}] -> sorted interleaved Float32Array and its count
  const view = viewMatrix();
  const sources = [];
  for (const part of parts) {
    const { rollout, frame, tint } = part;
    const t = Math.min(frame, rollout.frames - 1);
    sources.push({ rollout, tint, position: rollout.position(t), rotation: rollout.rotation(t) });
  }
  const total = sources.reduce((s, p) => s + p.rollout.gaussians, 0);
  const positions = new Float32Array(3 * total);
  let at = 0;
  for (const s of sources) { positions.set(s.position, 3 * at); at += s.rollout.gaussians; }
  const order = sortBackToFront(positions, view, total);
  const out = new Float32Array(14 * total);
  const owner = new Uint32Array(total);
  const local = new Uint32Array(total);
  at = 0;
  sources.forEach((s, k) => { for (let i = 0; i < s.rollout.gaussians; i++) { owner[at + i] = k; local[at + i] = i; } at += s.rollout.gaussians; });
  for (let j = 0; j < total; j++) {
    const g = order[j];
    const s = sources[owner[g]];
    const i = local[g];
    const r = s.rollout;
    const o = 14 * j;
    out.set(s.position.subarray(3 * i, 3 * i + 3), o);
    out.set(s.rotation.subarray(4 * i, 4 * i + 4), o + 3);
    out.set(r.scale.subarray(3 * i, 3 * i + 3), o + 7);
    let rgb = [r.rgba[4 * i], r.rgba[4 * i + 1], r.rgba[4 * i + 2]];
    if (state.colour === "object") rgb = PALETTE[r.object[i] % PALETTE.length];
    for (let c = 0; c < 3; c++) out[o + 10 + c] = (rgb[c] / 255) * (1 - s.tint[3]) + s.tint[c] * s.tint[3];
    out[o + 13] = r.rgba[4 * i + 3] / 255;
  }
  return [out, total];
}

function viewMatrix() {
  const eye = vec3.fromValues(
    state.target[0] + state.distance * Math.cos(state.pitch) * Math.cos(state.yaw),
    state.target[1] + state.distance * Math.cos(state.pitch) * Math.sin(state.yaw),
    state.target[2] + state.distance * Math.sin(state.pitch));
  return mat4.lookAt(mat4.create(), eye, state.target, [0, 0, 1]);
}

let renderer = null;

function render() {
  if (!renderer || !state.pred) return;
  const canvas = $("view");
  const fov = (50 * Math.PI) / 180;
  const projection = mat4.perspective(mat4.create(), fov, canvas.width / canvas.height, 0.01, 100);
  if (state.dirty) {
    const parts = [];
    if (state.show !== "gt") parts.push({ rollout: state.pred, frame: state.frame, tint: [0, 0, 0, 0] });
    if (state.show !== "pred") parts.push({ rollout: state.gt, frame: state.frame, tint: state.show === "both" ? [0.3, 0.6, 1.0, 0.45] : [0, 0, 0, 0] });
    const [data, count] = splatArray(parts);
    renderer.upload(data, count);
    state.dirty = false;
  }
  renderer.draw(viewMatrix(), projection, canvas.height / (2 * Math.tan(fov / 2)));
}

function drawCurve() {
  const canvas = $("curve");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const curves = state.meta ? state.meta.psnr_per_frame : {};
  const names = Object.keys(curves);
  if (!names.length) { ctx.fillStyle = "#aaa"; ctx.fillText("no eval.json: run python -m warpgs.eval", 8, 20); return; }
  const all = names.flatMap((n) => curves[n]);
  const lo = Math.min(...all), hi = Math.max(...all);
  const steps = curves[names[0]].length;
  const x = (k) => 30 + (k / Math.max(1, steps - 1)) * (canvas.width - 40);
  const y = (v) => canvas.height - 15 - ((v - lo) / Math.max(1e-6, hi - lo)) * (canvas.height - 30);
  names.forEach((name, c) => {
    ctx.strokeStyle = `rgb(${PALETTE[c % PALETTE.length].join(",")})`;
    ctx.beginPath();
    curves[name].forEach((v, k) => (k ? ctx.lineTo(x(k), y(v)) : ctx.moveTo(x(k), y(v))));
    ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle;
    ctx.fillText(name, 34, 12 + 11 * c);
  });
  const k = state.frame - state.meta.input_frames;
  if (k >= 0) { ctx.strokeStyle = "#fff"; ctx.beginPath(); ctx.moveTo(x(k), 0); ctx.lineTo(x(k), canvas.height); ctx.stroke(); }
  ctx.fillStyle = "#aaa";
  ctx.fillText(`PSNR [dB] ${lo.toFixed(1)}..${hi.toFixed(1)}`, 30, canvas.height - 2);
}

function showFrame(frame) {
  state.frame = frame;
  state.dirty = true;
  $("frame").value = String(frame);
  const given = state.meta && frame < state.meta.input_frames ? " (input)" : "";
  $("frameLabel").textContent = `frame ${frame}${given}`;
  const { scenario, name } = state.scene;
  for (const cam of state.meta.cameras) {
    $(`img-${cam}`).src = `/api/scene/${scenario}/${name}/image/${cam}/${frame}.png`;
  }
  drawCurve();
}

async function fetchRollout(scenario, name, kind) {
  const response = await fetch(`/api/scene/${scenario}/${name}/${kind}.bin`);
  if (!response.ok) throw new Error(`${kind}: HTTP ${response.status}`);
  return parseRollout(await response.arrayBuffer());
}

async function openScene(index) {
  state.scene = state.scenes[index];
  const { scenario, name } = state.scene;
  $("status").textContent = `loading ${scenario}/${name} (the first view of a scene runs the model)...`;
  state.meta = await (await fetch(`/api/scene/${scenario}/${name}/meta`)).json();
  [state.pred, state.gt] = await Promise.all([fetchRollout(scenario, name, "pred"), fetchRollout(scenario, name, "gt")]);
  const p = state.gt.position(0);
  const centre = [0, 0, 0];
  for (let i = 0; i < state.gt.gaussians; i++) for (let k = 0; k < 3; k++) centre[k] += p[3 * i + k] / state.gt.gaussians;
  state.target = centre;
  $("frame").max = String(state.pred.frames - 1);
  $("images").innerHTML = state.meta.cameras.map((c) => `<figure><img id="img-${c}" alt="${c}"><figcaption>${c}</figcaption></figure>`).join("");
  $("status").textContent = `${scenario}/${name}: ${state.pred.gaussians} Gaussians, ${state.pred.frames} frames, ${state.pred.objects} objects`;
  location.hash = name;
  showFrame(0);
}

function tick(time) {
  if (state.playing && state.pred) {
    if (!tick.last || time - tick.last > 1000 / FPS) {
      tick.last = time;
      showFrame((state.frame + 1) % state.pred.frames);
    }
  }
  render();
  requestAnimationFrame(tick);
}

function bindControls() {
  $("play").onclick = () => { state.playing = !state.playing; $("play").textContent = state.playing ? "pause" : "play"; };
  $("frame").oninput = (e) => showFrame(Number(e.target.value));
  $("colour").onchange = (e) => { state.colour = e.target.value; state.dirty = true; };
  $("show").onchange = (e) => { state.show = e.target.value; state.dirty = true; };
  $("scene").onchange = (e) => openScene(Number(e.target.value));
  const canvas = $("view");
  let drag = null;
  canvas.onmousedown = (e) => { drag = [e.clientX, e.clientY]; };
  window.onmouseup = () => { drag = null; };
  window.onmousemove = (e) => {
    if (!drag) return;
    state.yaw -= (e.clientX - drag[0]) * 0.01;
    state.pitch = Math.max(-1.5, Math.min(1.5, state.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    state.dirty = true;
  };
  canvas.onwheel = (e) => { e.preventDefault(); state.distance *= Math.exp(e.deltaY * 0.001); state.dirty = true; };
}

async function main() {
  renderer = new SplatRenderer($("view"));
  bindControls();
  state.scenes = await (await fetch("/api/scenes")).json();
  $("scene").innerHTML = state.scenes.map((s, i) => `<option value="${i}">${s.scenario}/${s.name}</option>`).join("");
  const wanted = state.scenes.findIndex((s) => s.name === location.hash.slice(1));
  const first = wanted >= 0 ? wanted : 0;
  $("scene").value = String(first);
  await openScene(first);
  requestAnimationFrame(tick);
}

main().catch((e) => { $("status").textContent = `error: ${e.message}`; });
