// The viewer of GET /view/{id}: WebGL2 traces the DAG in a fragment shader
// (trace.frag.glsl), the payload in an integer texture, streamed level by level.
//
// Query parameters: azimuth, elevation, fov, width, height, framing (render.png's, the
// same camera: GET /dag/{id}/camera computes it), shadows (1/0), chunk (bytes a Range
// request holds at least, default 65536), max_words (a smaller texture budget, words).
//
// State for people and tests on <html>: data-svdag = "loading" | "ready" (the first
// complete frame is drawn) | "error" (the message is shown); data-svdag-level (file levels
// drawn), data-svdag-levels (the file's levels), data-svdag-detail = "coarse" | "full" |
// "limited" (the deeper levels do not fit this browser's textures), data-svdag-colours
// (a DAG with colours: "colours" once they are drawn, after the last level; else why
// not). Colours come from the file's counts and colors sections (colours.js).
// window.svdagViewer has the numbers (timings, camera) and benchmark(frames).

import { ApiError, getJSON } from "./api.js";
import * as cam from "./camera.js";
import { colourLimit, fetchColours, siblingPrefixes, streamLayout } from "./colours.js";
import { fetchChunk, planChunks, readHeader } from "./dag-stream.js";

const root = document.documentElement;
const params = new URLSearchParams(location.search);
const dagId = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop() || "");
const $ = (id) => document.getElementById(id);
const WORD_BUDGET = 1 << 26; // 256 MB of payload words at most, whatever the texture allows
const SLOW_FRAME_MS = 1000; // after a frame this slow, refine straight to all that is coming

const VERTEX = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(2.0 * p - 1.0, 0.0, 1.0);
}`;

const viewer = {
  dagId,
  timings: { start: 0, firstFrame: null, fullDetail: null }, // ms since navigation start
  drawnLevels: [], // the file levels drawn, in the order they were drawn
  frameMs: null,
  camera: null, // the server's camera (GET /dag/{id}/camera)
  orbit: null,
  shadows: params.get("shadows") !== "0",
  error: null,
  colours: "none",
};
window.svdagViewer = viewer;

function fail(err) {
  viewer.error = err.message || String(err);
  root.dataset.svdag = "error";
  const box = $("error");
  box.textContent = viewer.error;
  box.hidden = false;
  $("status").textContent = "error";
}

function numberParam(name, fallback) {
  const text = params.get(name);
  if (text === null || text === "") return fallback;
  const value = Number(text);
  if (!Number.isFinite(value)) throw new ApiError(0, `${name} must be a number, not ${text}`);
  return value;
}

function compile(gl, kind, source) {
  const shader = gl.createShader(kind);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
    throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
  }
  return shader;
}

function program(gl, fragment) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fragment));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) {
    throw new Error(`shader program: ${gl.getProgramInfoLog(p)}`);
  }
  return p;
}

/** The payload texture: width a power of two, as square as the words allow. */
function textureShape(gl, words) {
  const maxSize = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  const maxShift = Math.floor(Math.log2(maxSize));
  const want = Math.ceil(Math.log2(Math.max(256, Math.ceil(Math.sqrt(Math.max(words, 1))))));
  const shift = Math.min(maxShift, want);
  return { shift, width: 1 << shift, rows: Math.max(1, Math.ceil(words / (1 << shift))) };
}

/** Colours: "none" (the DAG has none), "loading" (its sections are on their way: they
 * are drawn once every level is), or why the viewer cannot show them (colours.js). */
function colourSupport(header, stats) {
  const has = Boolean(header.colors) || Boolean(stats && stats.options && stats.options.colors);
  if (!has) return "none";
  if (!header.colors) return "colours: the file has no colors section";
  return colourLimit(header) || "loading";
}

function integerTexture(gl, shape) {
  const texture = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, texture);
  gl.texStorage2D(gl.TEXTURE_2D, 1, gl.R32UI, shape.width, shape.rows);
  for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) {
    gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
  }
  return texture;
}

/** All of `data` (shape.width * shape.rows words) into `texture`. */
function fillTexture(gl, texture, shape, data) {
  gl.bindTexture(gl.TEXTURE_2D, texture);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 4);
  gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, shape.width, shape.rows, gl.RED_INTEGER,
    gl.UNSIGNED_INT, data);
}

class Renderer {
  constructor(canvas, shaderSource, header, camera) {
    const gl = canvas.getContext("webgl2", {
      antialias: false,
      alpha: false,
      depth: false,
      preserveDrawingBuffer: true,
    });
    if (!gl) throw new Error("this browser has no WebGL2: the viewer needs it");
    this.gl = gl;
    this.canvas = canvas;
    this.header = header;
    this.depth = header.depth;
    this.prog = program(gl, shaderSource);
    this.u = {};
    const names = ["words", "row_shift", "depth", "hit_level", "box_lo", "box_hi", "eye",
      "forward", "right", "up", "light", "size", "shadows", "colours", "prefix", "svcc",
      "svcc_shift", "svcc_k", "svcc_base_at", "svcc_records_bit", "svcc_weights_bit"];
    for (const name of names) this.u[name] = gl.getUniformLocation(this.prog, `u_${name}`);
    this.boxLo = camera.box_lo;
    this.boxHi = camera.box_hi;
    this.hitLevel = -1;
    this.colours = null; // {prefix, svcc, svccShape, layout} once setColours ran
    this.vao = gl.createVertexArray();
  }

  /** Room for `words` payload words (the levels that fit). */
  allocate(words) {
    const gl = this.gl;
    const shape = textureShape(gl, words);
    this.shape = shape;
    this.cpu = new Uint32Array(shape.width * shape.rows);
    this.texture = integerTexture(gl, shape);
  }

  /** The colours ({counts, stream} of colours.js), with every level loaded: the sibling
   * prefixes (parallel to the payload words, the same texture shape) and the stream. */
  setColours({ counts, stream }) {
    const gl = this.gl;
    const prefixWords = siblingPrefixes(this.cpu, this.header, counts);
    const prefix = integerTexture(gl, this.shape);
    fillTexture(gl, prefix, this.shape, prefixWords);
    const layout = streamLayout(stream);
    const svccShape = textureShape(gl, stream.length);
    if (svccShape.rows > gl.getParameter(gl.MAX_TEXTURE_SIZE)) {
      throw new Error("the colour stream exceeds this browser's texture limits");
    }
    const words = new Uint32Array(svccShape.width * svccShape.rows);
    words.set(stream);
    const svcc = integerTexture(gl, svccShape);
    fillTexture(gl, svcc, svccShape, words);
    this.colours = { prefix, svcc, svccShape, layout };
  }

  bindColours() {
    const { gl, u, colours } = this;
    const on = colours !== null && this.hitLevel === this.depth - 1;
    gl.uniform1i(u.colours, on ? 1 : 0);
    gl.uniform1i(u.prefix, 1);
    gl.uniform1i(u.svcc, 2);
    if (!on) return; // (units 1 and 2 stay unbound: the shader does not read them)
    const { layout } = colours;
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, colours.prefix);
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_2D, colours.svcc);
    gl.uniform1i(u.svcc_shift, colours.svccShape.shift);
    gl.uniform1ui(u.svcc_k, layout.k);
    gl.uniform1ui(u.svcc_base_at, layout.baseAt);
    gl.uniform1ui(u.svcc_records_bit, layout.recordsBit);
    gl.uniform1ui(u.svcc_weights_bit, layout.weightsBit);
  }

  /** Words offset.. of the payload arrived: into the texture. */
  upload(offset, words) {
    const gl = this.gl;
    const { width } = this.shape;
    this.cpu.set(words, offset);
    const first = Math.floor(offset / width);
    const end = Math.ceil((offset + words.length) / width);
    if (end <= first) return;
    gl.bindTexture(gl.TEXTURE_2D, this.texture);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 4);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, first, width, end - first, gl.RED_INTEGER,
      gl.UNSIGNED_INT, this.cpu, first * width);
  }

  /** Levels 0..fileLevel are loaded: hits are at that level (every level: voxels). */
  setLoaded(fileLevel) {
    this.hitLevel = fileLevel >= this.depth - 2 ? this.depth - 1 : fileLevel;
  }

  /** Draw one frame from `camera` ({eye, forward, right, up, light}); its time in ms. */
  draw(c, shadows) {
    const gl = this.gl;
    const t0 = performance.now();
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.useProgram(this.prog);
    gl.bindVertexArray(this.vao);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.texture);
    const u = this.u;
    gl.uniform1i(u.words, 0);
    gl.uniform1i(u.row_shift, this.shape.shift);
    gl.uniform1i(u.depth, this.depth);
    gl.uniform1i(u.hit_level, this.hitLevel);
    gl.uniform3iv(u.box_lo, this.boxLo);
    gl.uniform3iv(u.box_hi, this.boxHi);
    for (const name of ["eye", "forward", "right", "up", "light"]) gl.uniform3fv(u[name], c[name]);
    gl.uniform2f(u.size, this.canvas.width, this.canvas.height);
    gl.uniform1i(u.shadows, shadows ? 1 : 0);
    this.bindColours();
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    const pixel = new Uint8Array(4); // reading a pixel waits for the frame
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    return performance.now() - t0;
  }
}

// ------------------------------------------------------------------ the page

let renderer = null;
let pending = false;
let currentBasis = null; // the server's basis until the camera moves

function cameraNow() {
  const c = currentBasis || cam.basis(viewer.orbit, renderer.canvas.width,
    renderer.canvas.height, 1 << renderer.depth);
  return c;
}

function drawNow() {
  viewer.frameMs = renderer.draw(cameraNow(), viewer.shadows);
  $("frame").textContent = `${viewer.frameMs.toFixed(1)} ms a frame`;
}

function redraw() {
  if (pending || !renderer || renderer.hitLevel < 0) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    drawNow();
  });
}

function setOrbit(next) {
  viewer.orbit = next;
  currentBasis = null;
  redraw();
}

function describe(level, levels, detail) {
  root.dataset.svdagLevel = String(level + 1);
  root.dataset.svdagLevels = String(levels);
  root.dataset.svdagDetail = detail;
  const text = {
    coarse: `level ${level + 1} of ${levels}: refining…`,
    full: `all ${levels} levels: full detail`,
    limited: `level ${level + 1} of ${levels}: the deeper levels exceed this browser's texture limits`,
  }[detail];
  $("detail").textContent = text;
}

/** Draw with file levels 0..last loaded, and say so. */
function showLevel(last, levels, fits) {
  renderer.setLoaded(last);
  drawNow();
  viewer.drawnLevels.push(last + 1);
  const limited = fits < levels && last + 1 === fits;
  describe(last, levels, last + 1 === levels ? "full" : limited ? "limited" : "coarse");
  if (viewer.timings.firstFrame === null) {
    viewer.timings.firstFrame = performance.now();
    root.dataset.svdag = "ready";
  }
}

function canvasSize(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = params.get("width");
  const h = params.get("height");
  const width = w ? numberParam("width", 640) : Math.floor(window.innerWidth * dpr);
  const height = h ? numberParam("height", 480) : Math.floor(window.innerHeight * dpr);
  canvas.width = Math.max(1, Math.min(4096, Math.round(width)));
  canvas.height = Math.max(1, Math.min(4096, Math.round(height)));
  canvas.style.width = `${canvas.width / dpr}px`;
  canvas.style.height = `${canvas.height / dpr}px`;
}

function cameraQuery(canvas) {
  const q = new URLSearchParams({ width: canvas.width, height: canvas.height });
  for (const name of ["azimuth", "elevation", "fov", "framing"]) {
    if (params.get(name) !== null) q.set(name, params.get(name));
  }
  return q;
}

async function load() {
  root.dataset.svdag = "loading";
  viewer.timings.start = performance.now();
  if (!/^[0-9a-f]{64}$/.test(dagId)) {
    throw new ApiError(404, `no DAG with id ${JSON.stringify(dagId.slice(0, 80))}`);
  }
  const url = `/dag/${dagId}`;
  const canvas = $("canvas");
  canvasSize(canvas);
  $("title").textContent = dagId.slice(0, 12);
  const { header, payloadStart } = await readHeader(url);
  const [shaderSource, camera, stats] = await Promise.all([
    fetch("/static/trace.frag.glsl").then((r) => r.text()),
    getJSON(`${url}/camera?${cameraQuery(canvas)}`),
    getJSON(`${url}/stats`).catch(() => null),
  ]);
  viewer.camera = camera;
  viewer.orbit = { ...camera.orbit };
  viewer.colours = colourSupport(header, stats);
  currentBasis = camera;
  const colours = viewer.colours === "loading" ? fetchColours(url, header, payloadStart) : null;
  colours?.catch(() => null); // (awaited below, once every level is drawn)
  $("colours").textContent = viewer.colours === "none" ? "" : viewer.colours;
  root.dataset.svdagColours = viewer.colours;
  renderer = new Renderer(canvas, shaderSource, header, camera);
  const gl = renderer.gl;
  const maxSize = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  const capacity = Math.min(
    2 ** Math.floor(Math.log2(maxSize)) * maxSize,
    WORD_BUDGET,
    numberParam("max_words", Infinity),
  );
  const levels = header.levels;
  const { chunks, fits } = planChunks(levels, capacity, numberParam("chunk", 65536));
  if (fits === 0) throw new Error("even the root level exceeds this browser's texture limits");
  renderer.allocate(levels[fits - 1].offset + levels[fits - 1].words);
  viewer.levels = levels.length;
  // Every request at once; a frame with what has arrived: the first level group alone
  // (the coarse DAG at once), then after each frame all the groups that came meanwhile
  // (after a frame slower than SLOW_FRAME_MS, software rendering: all of them).
  const arrived = new Array(chunks.length).fill(null);
  const requests = chunks.map((chunk, i) =>
    fetchChunk(url, payloadStart, chunk).then((words) => {
      arrived[i] = words;
      return words;
    }));
  let next = 0;
  while (next < chunks.length) {
    if (next > 0 && viewer.frameMs > SLOW_FRAME_MS) {
      await Promise.all(requests); // frames this slow: the next one shows everything
    }
    renderer.upload(chunks[next].offset, await requests[next]);
    next += 1;
    if (next > 1) await new Promise((resolve) => setTimeout(resolve, 0)); // let answers land
    while (next > 1 && next < chunks.length && arrived[next] !== null) {
      renderer.upload(chunks[next].offset, arrived[next]);
      next += 1;
    }
    showLevel(chunks[next - 1].last, levels.length, fits);
  }
  viewer.timings.fullDetail = performance.now();
  if (colours !== null) await showColours(colours, fits === levels.length);
  $("status").textContent = `${(header.voxels || 0).toLocaleString()} voxels, depth ${header.depth}`;
}

/** With every level loaded, the colours: uploaded, drawn, and said so. A DAG whose
 * colours cannot be shown (a bad section, a stream over the textures) stays drawn. */
async function showColours(colours, complete) {
  if (!complete) {
    viewer.colours = "colours: not shown (the deeper levels exceed this browser's "
      + "textures)";
  } else {
    try {
      renderer.setColours(await colours);
      drawNow();
      viewer.colours = "colours";
    } catch (err) {
      viewer.colours = `colours: not shown (${err.message || err})`;
    }
  }
  $("colours").textContent = viewer.colours;
  root.dataset.svdagColours = viewer.colours;
}

/** Draw `frames` frames turning the camera a little each time: frames per second. */
viewer.benchmark = (frames = 10) => {
  const start = viewer.orbit;
  const t0 = performance.now();
  for (let i = 0; i < frames; i += 1) {
    viewer.orbit = { ...start, azimuth: start.azimuth + 0.5 * (i + 1) };
    currentBasis = null;
    drawNow();
  }
  const seconds = (performance.now() - t0) / 1000;
  viewer.orbit = start;
  return frames / seconds;
};

/** The JavaScript camera (for the tests that compare it with the server's). */
viewer.basis = (where, width, height, size) => cam.basis(where, width, height, size);
viewer.orbitFor = (...args) => cam.orbit(...args);

// ------------------------------------------------------------------ controls

function installControls(canvas) {
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.button !== 0 || e.shiftKey };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", () => {
    drag = null;
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag || !viewer.orbit) return;
    const dx = e.clientX - drag.x;
    const dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    const o = viewer.orbit;
    if (drag.pan) {
      const { right, up } = cam.axes(o);
      const perPixel = (2 * o.distance * Math.tan((o.fov * Math.PI) / 360)) / canvas.clientHeight;
      const delta = right.map((r, a) => -dx * perPixel * r + dy * perPixel * up[a]);
      setOrbit(cam.moved(o, delta));
    } else {
      const elevation = Math.max(-89.9, Math.min(89.9, o.elevation + dy * 0.3));
      setOrbit({ ...o, azimuth: o.azimuth - dx * 0.3, elevation });
    }
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    if (!viewer.orbit) return;
    const factor = Math.exp(Math.sign(e.deltaY) * 0.1);
    setOrbit({ ...viewer.orbit, distance: viewer.orbit.distance * factor });
  }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (!viewer.orbit || e.target.tagName === "INPUT") return;
    if (onKey(e.key.toLowerCase())) e.preventDefault();
  });
  $("shadows").checked = viewer.shadows;
  $("shadows").addEventListener("change", (e) => {
    viewer.shadows = e.target.checked;
    redraw();
  });
}

function onKey(key) {
  const o = viewer.orbit;
  const step = 0.05 * o.distance;
  const { forward, right, up } = cam.axes(o);
  const fly = { w: [forward, 1], s: [forward, -1], d: [right, 1], a: [right, -1],
    e: [up, 1], q: [up, -1] }[key];
  if (fly) {
    setOrbit(cam.moved(o, fly[0].map((v) => v * step * fly[1])));
  } else if (key === "arrowleft" || key === "arrowright") {
    setOrbit({ ...o, azimuth: o.azimuth + (key === "arrowleft" ? 5 : -5) });
  } else if (key === "arrowup" || key === "arrowdown") {
    const el = o.elevation + (key === "arrowup" ? 5 : -5);
    setOrbit({ ...o, elevation: Math.max(-89.9, Math.min(89.9, el)) });
  } else if (key === "+" || key === "=" || key === "-") {
    setOrbit({ ...o, distance: o.distance * (key === "-" ? 1.1 : 1 / 1.1) });
  } else if (key === "l") {
    viewer.shadows = !viewer.shadows;
    $("shadows").checked = viewer.shadows;
    redraw();
  } else if (key === "r") {
    viewer.orbit = { ...viewer.camera.orbit };
    currentBasis = viewer.camera;
    redraw();
  } else {
    return false;
  }
  return true;
}

window.addEventListener("resize", () => {
  if (!renderer || params.get("width") || params.get("height")) return;
  canvasSize(renderer.canvas);
  currentBasis = null;
  redraw();
});

installControls($("canvas"));
load().catch(fail);
