// The impostor in WebGL2: the project's own GLSL (impostor/shaders, GLSL 3.30 made ES 3.00 by a header)
// on the reference views of a photoimpostor glb (extras.photoimpostor, impostor/gltf.py): candidate views
// chosen per frame as impostor/views.py chooses them, each method's options compiled in as the glb's
// shader_defines say. impostor/gl.py shades the pixels its first pass over the proxy covers
// (proxy_gbuffer.glsl: llvmpipe shades each small triangle's pixels many times over); here the proxy's
// depth is laid down first and the method's shader drawn over the proxy (proxy_forward.glsl), which a
// GPU's early depth test runs once per pixel, into an RGBA8 target.
// Frames are in the bundle's centred frame (world minus its centre), as impostor.render draws them.

const HEADER = "#version 300 es\nprecision highp float;\nprecision highp int;\n" +
  "precision highp sampler2D;\nprecision highp sampler2DArray;\n";
// impostor/shaders/outputs.glsl writes six render targets; a canvas frame keeps the colour only
const OUTPUTS = "layout(location = 0) out vec4 out_color;\nfloat out_z;\nfloat out_source;\n" +
  "vec4 out_w0;\nvec4 out_w1;\nvec4 out_normal;\n";
const ANGLE_EPS = 1e-6;  // impostor/views.py _ANGLE_EPS

export const METHODS = ["perpixel", "vdtm"];

function compile(gl, type, source, name) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
    throw new Error(`${name}: shader does not compile: ${gl.getShaderInfoLog(shader)}`);
  }
  return shader;
}

function program(gl, vertex, fragment, name) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vertex, `${name} (vertex)`));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fragment, `${name} (fragment)`));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) {
    throw new Error(`${name}: program does not link: ${gl.getProgramInfoLog(p)}`);
  }
  return p;
}

// --- small float64 linear algebra (row-major 3x3 as 9 numbers) ---
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.sqrt(dot(a, a));
export const center = (R, t) => [0, 1, 2].map((j) => -(R[j] * t[0] + R[3 + j] * t[1] + R[6 + j] * t[2]));
const transposed = (R) => [R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8]];

// capture.geometry.gl_projection, column-major for uniformMatrix4fv
export function glProjection(K, width, height, near, far) {
  const [fx, fy, cx, cy] = K;
  const rows = [
    [2 * fx / width, 0, 2 * cx / width - 1, 0],
    [0, 2 * fy / height, 2 * cy / height - 1, 0],
    [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
    [0, 0, 1, 0]];
  const m = new Float32Array(16);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) m[c * 4 + r] = rows[r][c];
  return m;
}

// impostor.methods.cubic_support: the 4x4 texels from (-1, -1) all lie in the image and have depth
function cubicSupport(depth, w, h) {
  const ok = new Uint8Array(w * h);
  for (let y = 1; y + 2 < h; y++) {
    for (let x = 1; x + 2 < w; x++) {
      let all = 1;
      for (let j = -1; j <= 2 && all; j++) for (let i = -1; i <= 2; i++) if (!(depth[(y + j) * w + x + i] > 0)) { all = 0; break; }
      ok[y * w + x] = all;
    }
  }
  return ok;
}

export class ImpostorRenderer {
  // data: extras.photoimpostor; colors: per view Uint8Array RGBA (w*h*4); depthCodes: per view Uint16Array;
  // proxies: {faces: {positions: Float32Array, indices: Uint32Array}}; shaders: {defines, references,
  // proxy_forward, proxy_vertex, perpixel_fragment, vdtm_fragment} GLSL sources
  constructor(gl, data, colors, depthCodes, proxies, shaders) {
    this.gl = gl;
    this.data = data;
    const views = data.views;
    const w = this.w = views[0].width, h = this.h = views[0].height, n = views.length;
    this.views = views.map((v) => ({
      K: v.K, R: v.cam_from_centred.R, t: v.cam_from_centred.t,
      C: center(v.cam_from_centred.R, v.cam_from_centred.t)}));
    this.retake = views.map(() => new Uint8Array(n));
    for (const [i, j] of data.retakes) this.retake[i][j] = 1;

    const color = new Uint8Array(n * w * h * 4), depth = new Float32Array(n * w * h);
    views.forEach((v, i) => {
      const { near, step } = v.depth_code;
      const codes = depthCodes[i], z = depth.subarray(i * w * h, (i + 1) * w * h);
      for (let p = 0; p < w * h; p++) z[p] = codes[p] > 0 ? near + (codes[p] - 1) * step : 0;  // float64, then float32
      const support = cubicSupport(z, w, h), rgba = colors[i];
      for (let p = 0; p < w * h; p++) {
        color.set(rgba.subarray(p * 4, p * 4 + 3), (i * w * h + p) * 4);
        color[(i * w * h + p) * 4 + 3] = support[p] * 255;
      }
    });
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    this.refColor = this.textureArray(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, color, n);
    this.refDepth = this.textureArray(gl.R32F, gl.RED, gl.FLOAT, depth, n);
    this.refNormal = this.textureArray(gl.RGB32F, gl.RGB, gl.FLOAT, new Float32Array(3), 1, 1, 1);
    const table = new Float32Array(n * 5 * 4);
    this.views.forEach((v, j) => {
      for (let r = 0; r < 3; r++) {
        table.set([v.R[r * 3], v.R[r * 3 + 1], v.R[r * 3 + 2], v.t[r]], (j * 5 + r) * 4);
      }
      table.set(v.K, (j * 5 + 3) * 4);
      table.set([...v.C, 0], (j * 5 + 4) * 4);
    });
    this.viewTable = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.viewTable);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, 5, n, 0, gl.RGBA, gl.FLOAT, table);
    this.nearest(gl.TEXTURE_2D);

    if (!data.shader_defines) {
      throw new Error(`impostor.glb is format version ${data.version}, without shader_defines: export it again ` +
        "(photoimpostor export OUT --format web)");
    }
    const vertex = shaders.proxy_vertex.replace("#version 330", HEADER);
    this.programs = {};
    for (const m of METHODS) {
      const fragment = HEADER + shaders.defines + data.shader_defines[m] + OUTPUTS + shaders.references +
        shaders.proxy_forward + shaders[`${m}_fragment`];
      this.programs[m] = program(gl, vertex, fragment, m);
    }
    this.programs.depth_only = program(gl, vertex, HEADER + "out vec4 c;\nvoid main() { c = vec4(0.0); }\n", "depth_only");

    this.proxies = {};
    for (const [faces, mesh] of Object.entries(proxies)) {
      const vao = gl.createVertexArray();
      gl.bindVertexArray(vao);
      const vbo = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
      gl.bufferData(gl.ARRAY_BUFFER, mesh.positions, gl.STATIC_DRAW);
      const ibo = gl.createBuffer();
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ibo);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.indices, gl.STATIC_DRAW);
      this.proxies[faces] = { vao, vbo, count: mesh.indices.length };
      gl.bindVertexArray(null);
    }
    this.target = null;
  }

  nearest(kind) {
    const gl = this.gl;
    gl.texParameteri(kind, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(kind, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texParameteri(kind, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(kind, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  }

  textureArray(internal, format, type, data, layers, w = this.w, h = this.h) {
    const gl = this.gl, tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, internal, w, h, layers, 0, format, type, data);
    this.nearest(gl.TEXTURE_2D_ARRAY);
    return tex;
  }

  // impostor/views.py candidate_views: the view-sphere triangle for k = 3 on an octahedral bundle, else
  // the k nearest views by angle (retakes skipped) with ULR weights
  candidates(C, k) {
    const d0 = norm(C), d = C.map((x) => x / d0), sphere = this.data.view_sphere;
    if (sphere && k === 3) {
      const dirs = sphere.vertices;  // view i sits at vertex i (capture.layouts.ViewSphere)
      let best = null, margin = -Infinity;
      for (const f of sphere.faces) {  // the leaf face around d (views.py descends a tree to it)
        const [a, b, c] = f.map((i) => dirs[i]);
        const m = Math.min(dot(d, cross(a, b)), dot(d, cross(b, c)), dot(d, cross(c, a)));
        if (m > margin) { margin = m; best = f; }
      }
      const [a, b, c] = best.map((i) => dirs[i]);  // d = s (w0 a + w1 b + w2 c): Cramer's rule
      const det = dot(a, cross(b, c));
      let wts = [dot(d, cross(b, c)) / det, dot(a, cross(d, c)) / det, dot(a, cross(b, d)) / det].map((x) => Math.max(x, 0));
      const s = wts[0] + wts[1] + wts[2];
      const order = [0, 1, 2].sort((i, j) => wts[j] - wts[i] || i - j);
      return { ids: order.map((i) => best[i]), weights: order.map((i) => wts[i] / s) };
    }
    const angles = this.views.map((v) => Math.acos(Math.min(1, Math.max(-1, dot(v.C, d) / norm(v.C)))));
    const sorted = angles.map((a, i) => i).sort((i, j) => angles[i] - angles[j] || i - j);
    const order = [];
    for (const i of sorted) if (!order.some((j) => this.retake[i][j])) order.push(i);
    k = Math.min(k, order.length);
    const ids = order.slice(0, k), a = ids.map((i) => angles[i]);
    const threshold = Math.max(k < order.length ? angles[order[k]] : a[k - 1] * 1.5 + 1e-3, 1e-12);
    let wts = a[0] < ANGLE_EPS ? a.map((x, i) => (i === 0 ? 1 : 0))
      : a.map((x) => Math.max(1 - x / threshold, 0) / Math.max(x, this.data.constants.ANGLE_FLOOR));
    const s = wts.reduce((p, q) => p + q, 0);
    return { ids, weights: wts.map((x) => x / s) };
  }

  ensureTarget(w, h) {
    const gl = this.gl;
    if (this.target && this.target.w === w && this.target.h === h) return this.target;
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, w, h, 0, gl.RGBA, gl.UNSIGNED_BYTE, null);
    this.nearest(gl.TEXTURE_2D);
    const depth = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, w, h);
    const fbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
    this.target = { w, h, tex, fbo };
    return this.target;
  }

  set(p, name, kind, ...value) {
    const loc = this.gl.getUniformLocation(p, name);
    if (loc !== null) this.gl[kind](loc, ...value);
  }

  // One frame of `method` at camera {width, height, K: [fx, fy, cx, cy], R (row-major, cam_from_centred),
  // t} into the RGBA8 target (rows from the image's top, as impostor/gl.py reads them back).
  render(camera, method) {
    const gl = this.gl, options = this.data.render_options[method], radius = this.data.radius;
    const target = this.ensureTarget(camera.width, camera.height);
    const C = center(camera.R, camera.t);
    const dist = norm(C), r = radius * 1.05;  // impostor/gl.py clip_range
    const near = Math.max(dist - r, r * 1e-3), far = dist + r;
    const lods = Object.keys(this.proxies).map(Number);
    const faces = options.proxy_faces ?? Math.max(...lods);
    const proxy = this.proxies[faces];
    const { ids, weights } = this.candidates(C, options.candidates);
    const max = this.data.constants.MAX_CANDIDATES, pad = max - ids.length;

    gl.bindFramebuffer(gl.FRAMEBUFFER, target.fbo);
    gl.viewport(0, 0, camera.width, camera.height);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.BLEND);
    gl.enable(gl.DEPTH_TEST);
    gl.depthMask(true);
    gl.clearColor(0, 0, 0, 0);
    gl.clearDepth(1);
    gl.colorMask(true, true, true, true);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const frame = (p) => {
      this.set(p, "u_R", "uniformMatrix3fv", false, new Float32Array(transposed(camera.R)));  // column-major R
      this.set(p, "u_t", "uniform3fv", new Float32Array(camera.t));
      this.set(p, "u_proj", "uniformMatrix4fv", false, glProjection(camera.K, camera.width, camera.height, near, far));
    };
    // depth first: the method's shader then runs once per pixel
    const depthOnly = this.programs.depth_only;
    gl.useProgram(depthOnly);
    frame(depthOnly);
    gl.colorMask(false, false, false, false);
    gl.depthFunc(gl.LESS);
    gl.bindVertexArray(proxy.vao);
    this.bindPosition(depthOnly, proxy);
    gl.drawElements(gl.TRIANGLES, proxy.count, gl.UNSIGNED_INT, 0);
    gl.colorMask(true, true, true, true);
    gl.depthFunc(gl.LEQUAL);

    const p = this.programs[method];
    gl.useProgram(p);
    frame(p);
    const views = ids.map((i) => this.views[i]);
    this.set(p, "u_K", "uniform4fv", new Float32Array(camera.K));
    this.set(p, "u_camera_center", "uniform3fv", new Float32Array(C));
    this.set(p, "u_ref_size", "uniform2iv", new Int32Array([this.w, this.h]));
    this.set(p, "u_count", "uniform1i", ids.length);
    this.set(p, "u_layer", "uniform1iv", new Int32Array([...ids, ...Array(pad).fill(0)]));
    this.set(p, "u_ref_R", "uniformMatrix3fv", false,
      new Float32Array([...views.flatMap((v) => transposed(v.R)), ...Array(9 * pad).fill(0)]));
    this.set(p, "u_ref_t", "uniform3fv", new Float32Array([...views.flatMap((v) => v.t), ...Array(3 * pad).fill(0)]));
    this.set(p, "u_ref_K", "uniform4fv", new Float32Array([...views.flatMap((v) => v.K), ...Array(pad).fill([1, 1, 0, 0]).flat()]));
    this.set(p, "u_ref_C", "uniform3fv", new Float32Array([...views.flatMap((v) => v.C), ...Array(3 * pad).fill(0)]));
    this.set(p, "u_frame_w", "uniform1fv", new Float32Array([...weights, ...Array(pad).fill(0)]));
    this.set(p, "u_view_count", "uniform1i", this.views.length);
    const units = [["u_ref_color", this.refColor, gl.TEXTURE_2D_ARRAY], ["u_ref_depth", this.refDepth, gl.TEXTURE_2D_ARRAY],
      ["u_view_table", this.viewTable, gl.TEXTURE_2D], ["u_ref_normal", this.refNormal, gl.TEXTURE_2D_ARRAY]];
    units.forEach(([name, tex, kind], unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(kind, tex);
      this.set(p, name, "uniform1i", unit);
    });
    if (method === "vdtm") {
      this.set(p, "u_visibility_eps", "uniform1f", options.visibility_eps * radius);
    } else {
      this.set(p, "u_blend", "uniform1f", options.perpixel.blend * radius);
    }
    this.bindPosition(p, proxy);
    gl.drawElements(gl.TRIANGLES, proxy.count, gl.UNSIGNED_INT, 0);
    gl.depthFunc(gl.LESS);
    gl.bindVertexArray(null);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    return { ids, weights, faces };
  }

  bindPosition(p, proxy) {
    const gl = this.gl, loc = gl.getAttribLocation(p, "in_position");
    gl.bindBuffer(gl.ARRAY_BUFFER, proxy.vbo);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
  }

  // The last frame's pixels, RGBA8, rows from the image's top
  readPixels() {
    const gl = this.gl, { w, h, fbo } = this.target, out = new Uint8Array(w * h * 4);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, out);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    return out;
  }
}
