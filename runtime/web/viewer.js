// The nerdf viewer: look around a deployed scene in the browser. Plain ES module, no build step,
// nothing fetched from elsewhere (works offline).
//
// Two modes, named by <meta name="nerdf-mode"> in index.html:
//   server  frames come from nerdf-serve's POST /render?session=ID (reuse along the motion);
//           the depth view asks for format=exr and decodes it here.
//   client  the static bundle of nerdf-export --web: the graph (scene.onnx) runs in this page
//           with onnxruntime-web (WASM; WebGPU where the browser has an adapter). Rays are built
//           per pixel exactly as runtime/cameras.py builds them: world rays (rays_o, rays_d),
//           since the graph itself folds in everything scene-specific (NDC for forward-facing
//           scenes included; runtime/contract.py). Every frame is evaluated whole (no reuse).
// Both read viewer.json (runtime/viewer.py: viewer_document): the default camera, the training
// pose statistics, the camera path and the frame model's factor.
//
// The camera is kept inside the training poses' region: a move whose pose risk (the same score
// as runtime/pose_stats.py: pose_risk) would pass 1 is shortened until it stays inside.
//
// URL parameters (for tests and benchmarks): w, h (frame size, overriding the window), ep
// (client: "wasm" or "webgpu"), threads (client: WASM threads), depth=1.

const MODE = document.querySelector('meta[name="nerdf-mode"]')?.content || "server";
const params = new URLSearchParams(location.search);
const CHUNK = 4096;          // rays per onnxruntime-web call (memory grows with it)
const RISK_INSIDE = 1.0;     // runtime/pose_stats.py: RISK_INSIDE
const $ = (id) => document.getElementById(id);

// ----------------------------------------------------------------------------- vectors

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
  a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => mul(a, 1 / Math.max(norm(a), 1e-300));
const deg = (r) => r * 180 / Math.PI;
const col = (m, j) => [m[0][j], m[1][j], m[2][j]];
const angleDeg = (a, b) => deg(Math.atan2(norm(cross(a, b)), dot(a, b)));
const wrapDeg = (a) => ((((a + 180) % 360) + 360) % 360) - 180;   // Python's (a + 180) % 360 - 180

/** 4x4 camera-to-world (rows) at eye looking at target, y towards up: runtime/cameras.py look_at. */
export function lookAt(eye, target, up) {
  const z = unit(sub(eye, target));
  const x = unit(cross(up, z));
  const y = cross(z, x);
  return [[x[0], y[0], z[0], eye[0]], [x[1], y[1], z[1], eye[1]], [x[2], y[2], z[2], eye[2]],
    [0, 0, 0, 1]];
}

/** Rotation of v about the unit axis k by angle a (Rodrigues). */
function rotate(v, k, a) {
  const c = Math.cos(a), s = Math.sin(a);
  return add(add(mul(v, c), mul(cross(k, v), s)), mul(k, dot(k, v) * (1 - c)));
}

// ----------------------------------------------------------------------------- pose risk

/** The pose risk of c2w under the training-pose statistics (runtime/pose_stats.py pose_risk). */
export function poseRisk(dist, c2w) {
  const p = col(c2w, 3);
  const v = unit(mul(col(c2w, 2), -1));
  if (dist.rig === "forward") {
    const d = sub(p, dist.position_mean);
    const m = dist.position_axes.map((row, i) => dot(row, d) / dist.position_scale[i]);
    const maha = norm(m);
    const angle = angleDeg(v, unit(dist.view_axis_mean));
    return Math.max(maha / dist.position_edge, angle / dist.view_angle_edge_deg);
  }
  const c = dist.center, up = unit(dist.up), ref = unit(dist.azimuth_ref);
  const rel = sub(p, c);
  const r = norm(rel);
  const height = dot(rel, up);
  const elev = deg(Math.atan2(height, norm(sub(rel, mul(up, height)))));
  const az = deg(Math.atan2(dot(rel, cross(up, ref)), dot(rel, ref)));
  const terms = [Math.abs(r - dist.radius_mean) / dist.radius_edge,
    Math.abs(elev - dist.elevation_mean_deg) / dist.elevation_edge_deg];
  if (!dist.azimuth_full) {
    terms.push(Math.abs(wrapDeg(az - dist.azimuth_center_deg)) / dist.azimuth_halfwidth_deg);
  }
  const toCentre = sub(c, p);
  const look = norm(toCentre) > 1e-12 ? angleDeg(v, unit(toCentre)) : 180;
  terms.push(look / dist.look_angle_edge_deg);
  return Math.max(...terms);
}

// ----------------------------------------------------------------------------- rays

/** World rays of every pixel of cam (row-major), float32: runtime/cameras.py camera_rays. Pixel
 * centres at +0.5; direction R @ ((u - cx) / fx, -(v - cy) / fy, -1), not normalised. */
export function cameraRays(cam, first = 0, count = cam.width * cam.height) {
  const R = cam.camera_to_world, o = col(R, 3);
  const rays_o = new Float32Array(count * 3), rays_d = new Float32Array(count * 3);
  for (let k = 0; k < count; k++) {
    const idx = first + k;
    const x = ((idx % cam.width) + 0.5 - cam.cx) / cam.fx;
    const y = -(Math.floor(idx / cam.width) + 0.5 - cam.cy) / cam.fy;
    for (let i = 0; i < 3; i++) {
      rays_o[3 * k + i] = o[i];
      rays_d[3 * k + i] = R[i][0] * x + R[i][1] * y - R[i][2];
    }
  }
  return { rays_o, rays_d };
}

/** The camera whose pixel centres are cam's factor x factor block centres
 * (runtime/upsampling.py lowres_camera). */
function lowresCamera(cam, f) {
  return { ...cam, fx: cam.fx / f, fy: cam.fy / f, cx: cam.cx / f, cy: cam.cy / f,
    width: Math.ceil(cam.width / f), height: Math.ceil(cam.height / f) };
}

// ----------------------------------------------------------------------------- images

/** float in [0, 1] -> 0..255 as runtime/images.py to_uint8 (round half up, clipped). */
const toByte = (x) => Math.floor(Math.min(Math.max(Number.isNaN(x) ? 0 : x, 0), 1) * 255 + 0.5);

// runtime/images.py DEPTH_MAP_ANCHORS: dark violet (far) to pale yellow (near).
const ANCHORS = [[0.00, [0.05, 0.02, 0.14]], [0.25, [0.33, 0.07, 0.47]],
  [0.50, [0.76, 0.19, 0.36]], [0.75, [0.97, 0.53, 0.16]], [1.00, [0.99, 0.95, 0.62]]];

function colormap(x) {
  x = Math.min(Math.max(Number.isNaN(x) ? 0 : x, 0), 1);
  for (let i = 1; i < ANCHORS.length; i++) {
    const [p1, c1] = ANCHORS[i];
    if (x <= p1) {
      const [p0, c0] = ANCHORS[i - 1], t = (x - p0) / (p1 - p0);
      return [0, 1, 2].map((k) => c0[k] + t * (c1[k] - c0[k]));
    }
  }
  return ANCHORS[ANCHORS.length - 1][1];
}

function percentile(values, q) {
  const s = Float64Array.from(values).sort();
  const pos = (q / 100) * (s.length - 1), i = Math.floor(pos);
  return i + 1 < s.length ? s[i] + (pos - i) * (s[i + 1] - s[i]) : s[i];
}

/** RGBA bytes of colour-mapped inverse depth, near = bright (runtime/images.py colorize_depth). */
export function colorizeDepth(depth, opacity) {
  const n = depth.length, inv = [];
  for (let i = 0; i < n; i++) {
    if (depth[i] > 0 && Number.isFinite(depth[i]) && (!opacity || opacity[i] > 0.5)) {
      inv.push(1 / depth[i]);
    }
  }
  let lo = 0.5, hi = 1.0;    // depth_range of a frame that hits nothing: (1, 2)
  if (inv.length) {
    lo = percentile(inv, 1);
    hi = Math.max(percentile(inv, 99), lo * (1 + 1e-3), 1e-12);
  }
  if (!(hi > lo)) hi = lo + Math.max(Math.abs(lo) * 1e-3, 1e-12);
  const out = new Uint8ClampedArray(n * 4);
  for (let i = 0; i < n; i++) {
    const valid = depth[i] > 0 && Number.isFinite(depth[i]);
    const a = opacity ? Math.min(Math.max(opacity[i], 0), 1) : 1;
    const c = valid ? colormap((1 / depth[i] - lo) / (hi - lo)) : [0, 0, 0];
    for (let k = 0; k < 3; k++) out[4 * i + k] = toByte(c[k] * a);
    out[4 * i + 3] = 255;
  }
  return out;
}

async function inflate(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

/** The channels of a scanline OpenEXR file as nerdf-serve writes it (float or half; no, ZIPS or
 * ZIP compression) -> {width, height, channels: {R: Float32Array, ...}}. */
export async function decodeExr(buffer) {
  const dv = new DataView(buffer), bytes = new Uint8Array(buffer);
  if (dv.getUint32(0, true) !== 20000630) throw new Error("not an OpenEXR file");
  if (dv.getUint32(4, true) & 0x1600) throw new Error("tiled, long-name or deep EXR: not read");
  let p = 8;
  const cstr = () => { const s = p; while (bytes[p]) p++; return new TextDecoder().decode(bytes.subarray(s, p++)); };
  const header = {};
  let channels = [];
  for (;;) {
    const name = cstr();
    if (!name) break;
    const type = cstr(), size = dv.getInt32(p, true);
    p += 4;
    const end = p + size;
    if (type === "chlist") {
      while (bytes[p]) {
        const ch = cstr();
        channels.push({ name: ch, type: dv.getInt32(p, true) });
        p += 16;
      }
    } else if (type === "compression") {
      header.compression = bytes[p];
    } else if (type === "box2i" && name === "dataWindow") {
      header.window = [0, 4, 8, 12].map((o) => dv.getInt32(p + o, true));
    }
    p = end;
  }
  const [x0, y0, x1, y1] = header.window;
  const width = x1 - x0 + 1, height = y1 - y0 + 1;
  const lines = { 0: 1, 2: 1, 3: 16 }[header.compression];
  if (!lines) throw new Error(`EXR compression ${header.compression}: not read`);
  const sizes = channels.map((c) => (c.type === 1 ? 2 : 4));
  const lineBytes = width * sizes.reduce((a, b) => a + b, 0);
  const out = {};
  for (const c of channels) out[c.name] = new Float32Array(width * height);
  const blocks = Math.ceil(height / lines);
  for (let b = 0; b < blocks; b++) {
    const offset = Number(dv.getBigUint64(p + 8 * b, true));
    const y = dv.getInt32(offset, true) - y0, size = dv.getInt32(offset + 4, true);
    const n = Math.min(lines, height - y);
    let data = bytes.subarray(offset + 8, offset + 8 + size);
    if (size < n * lineBytes) {      // compressed: zlib, then OpenEXR's predictor and interleave
      const t = await inflate(data);
      for (let i = 1; i < t.length; i++) t[i] = (t[i - 1] + t[i] - 128) & 0xff;
      const u = new Uint8Array(t.length), half = (t.length + 1) >> 1;
      for (let i = 0, a = 0, c = half; i < t.length; i++) u[i] = (i & 1) ? t[c++] : t[a++];
      data = u;
    }
    const ddv = new DataView(data.buffer, data.byteOffset, data.byteLength);
    let q = 0;
    for (let r = 0; r < n; r++) {
      channels.forEach((c, k) => {
        const dest = out[c.name], row = (y + r) * width;
        for (let i = 0; i < width; i++, q += sizes[k]) {
          dest[row + i] = c.type === 2 ? ddv.getFloat32(q, true)
            : c.type === 1 ? halfToFloat(ddv.getUint16(q, true)) : ddv.getUint32(q, true);
        }
      });
    }
  }
  return { width, height, channels: out };
}

function halfToFloat(h) {
  const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, m = h & 0x3ff;
  if (e === 0) return s * m * 2 ** -24;
  if (e === 31) return m ? NaN : s * Infinity;
  return s * (1 + m / 1024) * 2 ** (e - 15);
}

// ----------------------------------------------------------------------------- renderers

/** Frames from nerdf-serve: POST /render?session=ID, PNG for colour, EXR for the depth view. */
class ServerRenderer {
  constructor(info) {
    this.limits = info.server?.limits || {};
    this.session = "viewer-" + Math.random().toString(36).slice(2, 10);
    this.backend = "nerdf-serve " + (info.server?.providers || []).join(", ");
  }

  async render(cam, depth) {
    const query = `session=${this.session}` + (depth ? "&format=exr" : "");
    const resp = await fetch(`render?${query}`, { method: "POST",
      headers: { "Content-Type": "application/json" }, body: JSON.stringify(cam) });
    if (!resp.ok) {
      const text = await resp.text();
      let message = text;
      try { message = JSON.parse(text).error; } catch (e) { /* not JSON */ }
      throw new Error(`POST /render: ${resp.status}: ${message}`);
    }
    const headers = { evaluated: resp.headers.get("X-Nerdf-Evaluated-Fraction"),
      risk: resp.headers.get("X-Nerdf-Pose-Risk-Level"), ms: resp.headers.get("X-Nerdf-Render-Ms") };
    if (!depth) {
      return { bitmap: await createImageBitmap(await resp.blob()), ...headers };
    }
    const exr = await decodeExr(await resp.arrayBuffer());
    return { rgba: colorizeDepth(exr.channels.Z, exr.channels.A), width: exr.width,
      height: exr.height, ...headers };
  }
}

/** The graph in this page: onnxruntime-web, WASM or WebGPU. */
class ClientRenderer {
  static async create(doc) {
    const ort = await import("./ort.min.mjs");
    ort.env.wasm.wasmPaths = new URL("./", location.href).href;
    const threads = Number(params.get("threads")) ||
      (self.crossOriginIsolated ? Math.min(navigator.hardwareConcurrency || 1, 8) : 1);
    ort.env.wasm.numThreads = threads;
    let wanted = params.get("ep");
    if (!wanted) {
      const adapter = navigator.gpu ? await navigator.gpu.requestAdapter().catch(() => null) : null;
      wanted = adapter ? "webgpu" : "wasm";
    }
    const model = new Uint8Array(await (await fetch("scene.onnx")).arrayBuffer());
    let session, ep = wanted;
    try {
      session = await ort.InferenceSession.create(model, { executionProviders: [wanted] });
    } catch (err) {
      if (wanted === "wasm") throw err;
      console.warn(`${wanted} failed (${err}); using wasm`);
      ep = "wasm";
      session = await ort.InferenceSession.create(model, { executionProviders: ["wasm"] });
    }
    return new ClientRenderer(ort, session, doc, ep, threads);
  }

  constructor(ort, session, doc, ep, threads) {
    this.ort = ort;
    this.sessionOrt = session;
    this.factor = doc.upsample || 1;
    this.limits = {};
    this.backend = `onnxruntime-web ${ort.env.versions?.web || ""} ${ep}` +
      (ep === "wasm" ? `, ${threads} thread${threads > 1 ? "s" : ""}` : "");
  }

  /** rgb [N, 3], depth [N], opacity [N] of cam's pixels, as runtime/model.py render_camera. */
  async outputs(cam) {
    const n = cam.width * cam.height, T = this.ort.Tensor;
    const rgb = new Float32Array(n * 3), depth = new Float32Array(n), opacity = new Float32Array(n);
    if (this.factor > 1) {          // a frame model: the whole low-resolution ray map at once
      const f = this.factor, low = lowresCamera(cam, f);
      const { rays_o, rays_d } = cameraRays(low);
      const shape = [low.height, low.width, 3];
      const out = await this.sessionOrt.run({ rays_o: new T("float32", rays_o, shape),
        rays_d: new T("float32", rays_d, shape) });
      const wide = low.width * f;
      for (let r = 0; r < cam.height; r++) {
        for (let c = 0; c < cam.width; c++) {
          const i = r * cam.width + c, j = r * wide + c;
          for (let k = 0; k < 3; k++) rgb[3 * i + k] = out.rgb.data[3 * j + k];
          depth[i] = out.depth.data[j];
          opacity[i] = out.opacity.data[j];
        }
      }
      return { rgb, depth, opacity };
    }
    for (let first = 0; first < n; first += CHUNK) {
      const m = Math.min(CHUNK, n - first);
      const { rays_o, rays_d } = cameraRays(cam, first, m);
      const out = await this.sessionOrt.run({ rays_o: new T("float32", rays_o, [m, 3]),
        rays_d: new T("float32", rays_d, [m, 3]) });
      rgb.set(out.rgb.data, 3 * first);
      depth.set(out.depth.data, first);
      opacity.set(out.opacity.data, first);
    }
    return { rgb, depth, opacity };
  }

  async render(cam, showDepth) {
    const t0 = performance.now();
    const out = await this.outputs(cam);
    let rgba;
    if (showDepth) {
      rgba = colorizeDepth(out.depth, out.opacity);
    } else {
      const n = cam.width * cam.height;
      rgba = new Uint8ClampedArray(n * 4);
      for (let i = 0; i < n; i++) {
        for (let k = 0; k < 3; k++) rgba[4 * i + k] = toByte(out.rgb[3 * i + k]);
        rgba[4 * i + 3] = 255;
      }
    }
    return { rgba, width: cam.width, height: cam.height, evaluated: "1.0000",
      ms: (performance.now() - t0).toFixed(1), risk: null };
  }
}

// ----------------------------------------------------------------------------- the viewer

class Viewer {
  constructor(doc, renderer) {
    this.doc = doc;
    this.renderer = renderer;
    this.dist = doc.pose_distribution;
    this.canvas = $("view");
    this.ctx = this.canvas.getContext("2d");
    this.depth = params.get("depth") === "1";
    this.playing = false;
    this.pathIndex = 0;
    this.frames = [];            // completion times of recent frames (the frame rate)
    this.last = null;            // {camera, risk, evaluated} of the last frame drawn
    this.drawn = 0;
    this.error = null;
    this.busy = Promise.resolve();
    this.reset();
    this.wake = null;
    this.dirty = true;
    this.bindControls();
  }

  /** The default camera's pose as eye, target and up: the target lies on its view axis, at the
   * orbit centre's depth (orbit rigs) or the focus depth (forward-facing rigs). */
  reset() {
    const c2w = this.doc.camera.camera_to_world;
    const eye = col(c2w, 3), view = unit(mul(col(c2w, 2), -1));
    const d = this.dist;
    this.up = d ? unit(d.up) : col(c2w, 1);
    let depth = this.doc.focus_depth;
    if (d && d.rig === "orbit") depth = Math.max(dot(sub(d.center, eye), view), 1e-3);
    this.eye = eye;
    this.target = add(eye, mul(view, depth));
    this.c2w = c2w;      // the exact default pose until the first move
    this.request();
  }

  risk(eye, target) {
    return this.dist ? poseRisk(this.dist, lookAt(eye, target, this.up)) : 0;
  }

  /** Move to (eye, target), or as far towards it as the safe pose region allows. */
  moveTo(eye, target) {
    const before = this.risk(this.eye, this.target), after = this.risk(eye, target);
    if (!(after <= RISK_INSIDE || after < before)) {
      let lo = 0, hi = 1;            // largest step along the move that stays inside
      for (let i = 0; i < 20; i++) {
        const t = (lo + hi) / 2;
        const e = add(this.eye, mul(sub(eye, this.eye), t));
        const g = add(this.target, mul(sub(target, this.target), t));
        if (this.risk(e, g) <= RISK_INSIDE) lo = t; else hi = t;
      }
      if (lo === 0) return;
      eye = add(this.eye, mul(sub(eye, this.eye), lo));
      target = add(this.target, mul(sub(target, this.target), lo));
    }
    this.eye = eye;
    this.target = target;
    this.c2w = lookAt(eye, target, this.up);
    this.request();
  }

  orbit(dx, dy) {
    const rel = sub(this.eye, this.target);
    let r = rotate(rel, this.up, -dx * 0.005);
    const right = unit(cross(this.up, r));
    const r2 = rotate(r, right, -dy * 0.005);
    if (Math.abs(dot(unit(r2), this.up)) < 0.995) r = r2;       // not over the pole
    this.moveTo(add(this.target, r), this.target);
  }

  pan(dx, dy) {
    const rel = sub(this.eye, this.target), dist = norm(rel);
    const right = unit(cross(this.up, rel)), camUp = unit(cross(rel, right));
    const k = dist / (this.doc.camera.fy * this.canvas.clientHeight / this.doc.camera.height);
    const shift = add(mul(right, -dx * k), mul(camUp, dy * k));
    this.moveTo(add(this.eye, shift), add(this.target, shift));
  }

  dolly(amount) {
    const rel = sub(this.eye, this.target);
    this.moveTo(add(this.target, mul(rel, Math.exp(amount * 0.001))), this.target);
  }

  bindControls() {
    const cv = this.canvas;
    let drag = null;
    cv.addEventListener("contextmenu", (e) => e.preventDefault());
    cv.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
      cv.setPointerCapture(e.pointerId);
      this.stopPath();
    });
    cv.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX;
      drag.y = e.clientY;
      if (drag.pan) this.pan(dx, dy); else this.orbit(dx, dy);
    });
    cv.addEventListener("pointerup", () => { drag = null; });
    cv.addEventListener("wheel", (e) => { e.preventDefault(); this.stopPath(); this.dolly(e.deltaY); },
      { passive: false });
    $("play").addEventListener("click", () => (this.playing ? this.stopPath() : this.playPath()));
    $("depth").addEventListener("click", () => { this.depth = !this.depth; this.request(); });
    $("reset").addEventListener("click", () => { this.stopPath(); this.reset(); });
    $("scale").addEventListener("change", () => this.request());
    addEventListener("resize", () => this.request());
    if (!this.doc.path) $("play").disabled = true;
  }

  playPath() {
    if (!this.doc.path) return;
    this.playing = true;
    this.request();
  }

  stopPath() { this.playing = false; }

  /** The frame size: the window's (times the resolution choice) or w x h from the URL, within
   * the server's --max-side and --max-pixels. */
  frameSize() {
    let w = Number(params.get("w")), h = Number(params.get("h"));
    if (!(w > 0 && h > 0)) {
      const s = Number($("scale").value) * (devicePixelRatio || 1);
      w = Math.round(innerWidth * s);
      h = Math.round(innerHeight * s);
    }
    const lim = this.renderer.limits;
    let k = 1;
    if (lim.max_side) k = Math.min(k, lim.max_side / Math.max(w, h));
    if (lim.max_pixels) k = Math.min(k, Math.sqrt(lim.max_pixels / (w * h)));
    return [Math.max(1, Math.floor(w * k)), Math.max(1, Math.floor(h * k))];
  }

  /** The camera of the next frame in our JSON schema: the current pose, intrinsics of the default
   * camera scaled to the frame's height (square-pixel ratio kept), centred. */
  camera(c2w = this.c2w) {
    const [w, h] = this.frameSize(), dc = this.doc.camera, s = h / dc.height;
    return { camera_to_world: c2w, fx: dc.fx * s, fy: dc.fy * s, cx: w / 2, cy: h / 2,
      width: w, height: h };
  }

  request() {
    this.dirty = true;
    if (this.wake) { this.wake(); this.wake = null; }
  }

  async run() {
    for (;;) {
      if (!this.dirty && !this.playing) await new Promise((resolve) => { this.wake = resolve; });
      this.dirty = false;
      let cam;
      if (this.playing) {
        const path = this.doc.path.c2ws;
        cam = this.camera(path[this.pathIndex % path.length]);
        this.pathIndex++;
      } else {
        cam = this.camera();
      }
      try {
        await this.draw(cam);
      } catch (err) {
        this.showError(err);
        this.playing = false;
        await new Promise((r) => setTimeout(r, 500));
      }
    }
  }

  /** Render cam and draw it; one frame at a time (the render loop and renderPose share it). */
  draw(cam, depth = this.depth) {
    const next = this.busy.then(() => this.drawNow(cam, depth));
    this.busy = next.catch(() => {});
    return next;
  }

  async drawNow(cam, depth) {
    const frame = await this.renderer.render(cam, depth);
    const w = frame.bitmap ? frame.bitmap.width : frame.width;
    const h = frame.bitmap ? frame.bitmap.height : frame.height;
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    if (frame.bitmap) this.ctx.drawImage(frame.bitmap, 0, 0);
    else this.ctx.putImageData(new ImageData(frame.rgba, w, h), 0, 0);
    const now = performance.now();
    this.frames.push(now);
    while (this.frames.length > 1 && now - this.frames[0] > 2000) this.frames.shift();
    const fps = this.frames.length > 1 ?
      (this.frames.length - 1) * 1000 / (now - this.frames[0]) : 0;
    const risk = this.dist ? poseRisk(this.dist, cam.camera_to_world) : null;
    this.last = { camera: cam, evaluated: frame.evaluated, risk, fps, ms: frame.ms };
    this.drawn++;
    $("fps").textContent = fps ? fps.toFixed(1) : "-";
    $("ms").textContent = frame.ms ? Number(frame.ms).toFixed(0) : "-";
    $("evaluated").textContent = frame.evaluated != null ? Number(frame.evaluated).toFixed(2) : "-";
    $("risk").textContent = frame.risk || (risk == null ? "-" : risk <= 1 ? "inside" : "outside");
    $("status").textContent = `${this.renderer.backend} · ${w}x${h}` +
      (this.playing ? ` · path frame ${this.pathIndex}/${this.doc.path.c2ws.length}` : "");
    $("status").classList.remove("error");
    $("play").classList.toggle("on", this.playing);
    $("depth").classList.toggle("on", this.depth);
  }

  showError(err) {
    this.error = String(err.message || err);
    $("status").textContent = this.error;
    $("status").classList.add("error");
  }
}

// ----------------------------------------------------------------------------- start

async function fetchJson(url) {
  const resp = await fetch(url);
  if (!resp.ok) throw new Error(`GET ${url}: ${resp.status}`);
  return resp.json();
}

/** For tests and benchmarks: render one camera (our JSON schema) now and draw it. */
async function renderPose(cam, depth = false) {
  const v = window.nerdfViewer.viewer;
  v.stopPath();
  await v.draw(cam, depth);
  return v.last;
}

async function start() {
  const doc = await fetchJson("viewer.json");
  let renderer;
  if (MODE === "client") {
    renderer = await ClientRenderer.create(doc);
    $("note").textContent = "The graph runs in this page; every frame is evaluated whole " +
      "(no reuse from frame to frame).";
  } else {
    renderer = new ServerRenderer(await fetchJson("info"));
  }
  const viewer = new Viewer(doc, renderer);
  window.nerdfViewer = { viewer, renderPose, poseRisk, cameraRays, decodeExr, lookAt, ready: true,
    backend: renderer.backend };
  viewer.run();
}

window.nerdfViewer = { ready: false };
start().catch((err) => {
  window.nerdfViewer.error = String(err.message || err);
  $("status").textContent = window.nerdfViewer.error;
  $("status").classList.add("error");
});
