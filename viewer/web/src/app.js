// The page: impostor.glb loaded by three.js's GLTFLoader; the textured mesh drawn by three.js, the
// impostor (perpixel, vdtm) by ImpostorRenderer on the same WebGL2 context; orbit controls and a
// method switch. With ?test=CAMERA.json the page draws that camera once, writes the frame's pixels
// (base64 RGBA, rows from the top) into #frame and "ready" into #status, for the browser test.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { ImpostorRenderer, METHODS, center } from "./impostor.js";

const status = document.getElementById("status");
const report = (text) => { status.textContent = text; };
const params = new URLSearchParams(location.search);
const SHADERS = ["references", "proxy_forward", "proxy_vertex", "perpixel_fragment", "vdtm_fragment"];

async function decodeImage(bytes, type) {  // exact 8-bit values: no colour management, no premultiplication
  const bitmap = await createImageBitmap(new Blob([bytes], { type }),
    { premultiplyAlpha: "none", colorSpaceConversion: "none" });
  const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
  const context = canvas.getContext("2d", { colorSpace: "srgb" });
  context.drawImage(bitmap, 0, 0);
  return context.getImageData(0, 0, bitmap.width, bitmap.height).data;
}

async function impostorInputs(parser, data) {
  const json = parser.json;
  const image = async (index) => decodeImage(await parser.getDependency("bufferView", json.images[index].bufferView),
    json.images[index].mimeType);
  const colors = [], depthCodes = [];
  for (const v of data.views) {
    colors.push(new Uint8Array((await image(v.color_image)).buffer));
    const rg = await image(v.depth_image), codes = new Uint16Array(v.width * v.height);
    for (let p = 0; p < codes.length; p++) codes[p] = rg[p * 4] * 256 + rg[p * 4 + 1];
    depthCodes.push(codes);
  }
  const accessor = async (index, Type, size) => {
    const a = json.accessors[index], view = json.bufferViews[a.bufferView];
    const buffer = await parser.getDependency("buffer", view.buffer);
    return new Type(buffer, (view.byteOffset || 0) + (a.byteOffset || 0), a.count * size);
  };
  const proxies = {};
  for (const p of data.proxies) {
    const primitive = json.meshes[p.mesh].primitives[0];
    proxies[p.faces] = { positions: await accessor(primitive.attributes.POSITION, Float32Array, 3),
      indices: await accessor(primitive.indices, Uint32Array, 1) };
  }
  return { colors, depthCodes, proxies };
}

// our camera (cam_from_centred R, t; K) from three.js's (glTF frame, looking along -z, y up)
function impostorCamera(camera, width, height, data) {
  camera.updateMatrixWorld();
  const V = camera.matrixWorldInverse.elements;  // column-major
  const F = data.world_to_gltf;  // row-major 4x4; its rotation maps the centred frame to glTF's
  const flip = [1, -1, -1], R = [], t = [];
  for (let r = 0; r < 3; r++) {
    for (let c = 0; c < 3; c++) {
      let s = 0;
      for (let k = 0; k < 3; k++) s += V[k * 4 + r] * F[k * 4 + c];
      R.push(flip[r] * s);
    }
    t.push(flip[r] * V[12 + r]);
  }
  const fy = height / 2 / Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2);
  return { width, height, K: [fy, fy, width / 2, height / 2], R, t };
}

const BLIT_VERTEX = "#version 300 es\nout vec2 uv;\nvoid main() { vec2 p = vec2(gl_VertexID & 1, gl_VertexID >> 1) * 4.0 - 1.0;" +
  " uv = vec2(p.x, -p.y) * 0.5 + 0.5; gl_Position = vec4(p, 0.0, 1.0); }\n";
const BLIT_FRAGMENT = "#version 300 es\nprecision highp float;\nuniform sampler2D frame;\nin vec2 uv;\nout vec4 color;\n" +
  "void main() { vec4 c = texture(frame, uv); color = vec4(mix(vec3(0.125, 0.129, 0.141), c.rgb, c.a), 1.0); }\n";

async function main() {
  const test = params.get("test");
  if (test) document.body.classList.add("test");
  const [shaders, gltf] = await Promise.all([
    Promise.all(SHADERS.map((n) => fetch(`shaders/${n}.glsl`).then((r) => r.text()))),
    new GLTFLoader().loadAsync("impostor.glb")]);
  report("decoding the reference views…");
  const data = gltf.parser.json.extras.photoimpostor;
  const sources = Object.fromEntries(SHADERS.map((n, i) => [n, shaders[i]]));
  sources.defines = data.constants.glsl_defines;

  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  document.body.prepend(renderer.domElement);
  const gl = renderer.getContext();
  const inputs = await impostorInputs(gltf.parser, data);
  gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
  gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
  report("uploading…");
  const impostor = new ImpostorRenderer(gl, data, inputs.colors, inputs.depthCodes, inputs.proxies, sources);
  renderer.resetState();

  if (test) {
    const camera = await (await fetch(test)).json();
    renderer.setSize(camera.width, camera.height);
    const drawn = impostor.render(camera, camera.method);
    document.getElementById("frame").dataset.views = JSON.stringify(drawn);
    const pixels = impostor.readPixels();
    const error = gl.getError();
    let text = "";
    for (let i = 0; i < pixels.length; i += 0x8000) text += String.fromCharCode(...pixels.subarray(i, i + 0x8000));
    const frame = document.getElementById("frame");
    frame.textContent = btoa(text);
    report(error === gl.NO_ERROR ? "ready" : `error: WebGL error ${error}`);
    return;
  }

  const scene = new THREE.Scene();
  scene.add(gltf.scene);  // scene 0: the textured mesh and the reference cameras
  const camera = new THREE.PerspectiveCamera(40, 1, data.radius * 0.01, data.radius * 100);
  const first = data.views[0];
  const F = data.world_to_gltf, C = center(first.cam_from_centred.R, first.cam_from_centred.t);
  camera.position.set(...[0, 1, 2].map((r) => F[r * 4] * C[0] + F[r * 4 + 1] * C[1] + F[r * 4 + 2] * C[2]));
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.set(0, 0, 0);
  controls.update();

  const blit = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, BLIT_VERTEX], [gl.FRAGMENT_SHADER, BLIT_FRAGMENT]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    gl.attachShader(blit, s);
  }
  gl.linkProgram(blit);

  let method = data.method && METHODS.includes(data.method) ? data.method : "perpixel";
  const choices = [...METHODS, "texmesh"];
  const panel = document.getElementById("methods");
  for (const m of choices) {
    const label = document.createElement("label");
    label.innerHTML = `<input type="radio" name="method" value="${m}"${m === method ? " checked" : ""}> ${m}`;
    label.querySelector("input").addEventListener("change", () => { method = m; });
    panel.append(label);
  }
  const resize = () => {
    renderer.setSize(innerWidth, innerHeight);
    camera.aspect = innerWidth / innerHeight;
    camera.updateProjectionMatrix();
  };
  addEventListener("resize", resize);
  resize();
  let frames = 0, since = performance.now();
  renderer.setAnimationLoop(() => {
    controls.update();
    if (method === "texmesh") {
      renderer.setClearColor(0x202124);
      renderer.render(scene, camera);
    } else {
      const w = renderer.domElement.width, h = renderer.domElement.height;
      impostor.render(impostorCamera(camera, w, h, data), method);
      gl.viewport(0, 0, w, h);
      gl.disable(gl.DEPTH_TEST);
      gl.useProgram(blit);
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, impostor.target.tex);
      gl.uniform1i(gl.getUniformLocation(blit, "frame"), 0);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      renderer.resetState();
    }
    frames++;
    const now = performance.now();
    if (now - since > 1000) {
      report(`${method}: ${((now - since) / frames).toFixed(1)} ms/frame · ${data.views.length} reference views · drag to orbit, scroll to zoom`);
      frames = 0;
      since = now;
    }
  });
}

main().catch((error) => {
  report(`error: ${error.message}`);
  console.error(error);
});
