// The web page of the recon service: pick or upload a cloud, follow the job, look at the result, re-run it.
// Plain browser JavaScript (an ES module, no framework, no build step, nothing from a CDN): every call goes
// to this server's /v1 API, and three.js comes from /vendor/three (see the import map in index.html).
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const $ = (sel) => document.querySelector(sel);
const state = {
  job: null, caps: null, view: { azimuth: 30, elevation: 20 }, poll: null, renderUrl: null, renderSeq: 0,
  // The cloud each job of this page was submitted with ({blob, name}), so that a re-run sends the same
  // bytes; jobs from the history whose file name is a sample re-fetch the sample instead.
  sources: new Map(), samples: new Set(),
};
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

function authHeaders() {
  const key = localStorage.getItem("recon-api-key") || "";
  return key ? { Authorization: "Bearer " + key } : {};
}

async function api(path, options = {}) {
  const res = await fetch(path, { ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
  if (!res.ok) {
    let body = null;
    try { body = await res.json(); } catch (e) { /* not JSON */ }
    const err = new Error(body && body.detail ? body.detail : res.status + " " + res.statusText);
    err.status = res.status;
    err.body = body;
    throw err;
  }
  return res;
}

// ---- parameters forms, from /v1/capabilities ----------------------------------------------------
// The same builder makes the form for new uploads (ids "param-<name>") and the re-run form of a job
// ("rerun-param-<name>", pre-filled with the job's parameters).
function paramInput(name, spec, prefix) {
  const label = document.createElement("label");
  label.textContent = name;
  let input;
  if (spec.type === "choice") {
    input = document.createElement("select");
    for (const v of spec.values) {
      const o = document.createElement("option");
      o.value = o.textContent = v;
      if (v === spec.default) o.selected = true;
      input.appendChild(o);
    }
  } else if (spec.type === "bool") {
    input = document.createElement("input");
    input.type = "checkbox";
    input.checked = !!spec.default;
  } else {
    input = document.createElement("input");
    const auto = String(spec.type || "").startsWith("auto|");
    input.type = auto ? "text" : "number";
    if (!auto) {
      if (spec.min !== undefined) input.min = spec.min;
      if (spec.max !== undefined) input.max = spec.max;
      input.step = spec.type === "float" ? "any" : "1";
    }
    input.placeholder = spec.default === null || spec.default === undefined ? "default" : String(spec.default);
    const range = [spec.min ?? spec.min_exclusive, spec.max].filter((x) => x !== undefined);
    if (range.length) input.title = (auto ? "auto or " : "") + range.join("…");
  }
  input.name = name;
  input.id = prefix + name;
  if (spec.help) label.title = spec.help;
  label.appendChild(input);
  return label;
}

function buildParams(box, prefix) {
  box.textContent = "";
  for (const [name, spec] of Object.entries(state.caps.parameters)) box.appendChild(paramInput(name, spec, prefix));
}

function fillParams(box, values) {
  for (const el of box.querySelectorAll("input, select")) {
    if (!(el.name in values)) continue;
    const v = values[el.name];
    if (el.type === "checkbox") el.checked = !!v;
    else el.value = v === null || v === undefined ? "" : String(v);
  }
}

function appendParams(form, box) {
  for (const el of box.querySelectorAll("input, select")) {
    if (el.type === "checkbox") form.append(el.name, el.checked ? "true" : "false");
    else if (el.value !== "") form.append(el.name, el.value);
  }
}

async function loadCapabilities() {
  state.caps = await (await api("/v1/capabilities")).json();
  buildParams($("#params"), "param-");
  // Small defaults for the web page: quick jobs.
  const res = $("#param-resolution");
  if (res && !res.value) res.placeholder = "auto";
  $("#cloud-file").accept = state.caps.cloud_formats.map((f) => "." + f).join(",");
  return state.caps;
}

async function loadSamples() {
  const sel = $("#sample-select");
  const items = (await (await api("/v1/samples")).json()).items;
  state.samples = new Set(items.map((s) => s.name));
  sel.textContent = "";
  if (!items.length) {
    sel.appendChild(new Option("(no samples on this server)", ""));
    document.querySelector("input[name=source][value=file]").checked = true;
    return;
  }
  for (const s of items) {
    const o = new Option(`${s.name} (${(s.bytes / 1024).toFixed(0)} KiB)`, s.name);
    o.dataset.description = s.description || "";
    sel.appendChild(o);
  }
  const show = () => { $("#sample-description").textContent = sel.selectedOptions[0]?.dataset.description || ""; };
  sel.onchange = show;
  show();
}

// ---- submitting and following a job -----------------------------------------------------------
async function fetchSample(name) {
  return { blob: await (await api("/v1/samples/" + encodeURIComponent(name))).blob(), name };
}

async function submitCloud(source, paramsBox) {
  const form = new FormData();
  form.append("cloud", source.blob, source.name);
  appendParams(form, paramsBox);
  const accepted = await (await api("/v1/reconstructions", { method: "POST", body: form })).json();
  state.sources.set(accepted.id, source);
  follow(accepted.id);
}

async function submit(ev) {
  ev.preventDefault();
  $("#form-error").textContent = "";
  const kind = document.querySelector("input[name=source]:checked").value;
  try {
    let source;
    if (kind === "sample") {
      const name = $("#sample-select").value;
      if (!name) throw new Error("pick a sample or upload a file");
      source = await fetchSample(name);
    } else {
      const file = $("#cloud-file").files[0];
      if (!file) throw new Error("choose a cloud file to upload");
      source = { blob: file, name: file.name };
    }
    $("#submit").disabled = true;
    await submitCloud(source, $("#params"));
  } catch (err) {
    $("#form-error").textContent = err.message;
  } finally {
    $("#submit").disabled = false;
  }
}

function follow(id) {
  clearTimeout(state.poll);
  state.job = { id };
  $("#job-panel").hidden = false;
  $("#result-panel").hidden = true;
  $("#rerun-panel").hidden = true;
  $("#job-id").textContent = id.slice(0, 8);
  $("#job-cloud").textContent = "";
  $("#job-error").textContent = "";
  $("#job-warnings").textContent = "";
  $("#progress-text").textContent = "";
  fillTable("#job-params", {});
  poll(id);
}

async function poll(id) {
  if (!state.job || state.job.id !== id) return;
  let job;
  try {
    job = await (await api("/v1/reconstructions/" + id)).json();
  } catch (err) {
    $("#job-error").textContent = err.message;
    return;
  }
  if (!state.job || state.job.id !== id) return; // another job was picked meanwhile
  const first = !state.job.status;
  state.job = job;
  const st = $("#status");
  st.textContent = job.status;
  st.className = "status " + job.status;
  const running = job.status === "running";
  $("#stage").textContent = job.stage && running ? "— " + job.stage : "";
  $("#progress").value = job.progress;
  $("#progress-text").textContent = running || job.status === "queued" ? `${Math.floor(job.progress * 100)} %` : "";
  $("#cancel").hidden = !(job.status === "queued" || running);
  if (first) showJob(job);
  showWarnings(job);
  if (job.status === "succeeded") {
    showResult(job);
    showRerun(job);
    refreshHistory();
  } else if (job.status === "failed" || job.status === "cancelled") {
    $("#job-error").textContent = job.error || job.status;
    showRerun(job);
    refreshHistory();
  } else {
    state.poll = setTimeout(() => poll(id), 250);
  }
}

function showJob(job) {
  const up = job.upload || {};
  const bits = [up.filename || "upload"];
  if (up.points) bits.push(`${up.points.toLocaleString("en")} points`);
  if (up.bytes) bits.push(`${(up.bytes / 1024).toFixed(0)} KiB`);
  $("#job-cloud").textContent = bits.join(" · ");
  fillTable("#job-params", job.parameters);
  // parameters that differ from the defaults stand out
  const specs = (state.caps && state.caps.parameters) || {};
  for (const tr of $("#job-params tbody").rows) {
    const spec = specs[tr.cells[0].textContent];
    if (spec && spec.default !== job.parameters[tr.cells[0].textContent]) tr.classList.add("changed");
  }
}

function showWarnings(job) {
  const ul = $("#job-warnings");
  ul.textContent = "";
  const warnings = job.warnings || (job.stats && job.stats.warnings) || [];
  for (const w of Array.isArray(warnings) ? warnings : [warnings]) {
    const li = document.createElement("li");
    li.textContent = typeof w === "string" ? w : w.detail || w.message || JSON.stringify(w);
    ul.appendChild(li);
  }
}

async function cancel() {
  if (!state.job) return;
  try {
    await api("/v1/reconstructions/" + state.job.id, { method: "DELETE" });
  } catch (err) {
    $("#job-error").textContent = err.message;
  }
  poll(state.job.id);
}

// ---- re-running a job with other parameters ----------------------------------------------------
function rerunSource(job) {
  if (state.sources.has(job.id)) return { kind: "kept", source: state.sources.get(job.id) };
  const name = job.upload && job.upload.filename;
  if (name && state.samples.has(name)) return { kind: "sample", name };
  return null;
}

function showRerun(job) {
  if (!state.caps) return;
  const panel = $("#rerun-panel");
  const box = $("#rerun-params");
  if (panel.dataset.job !== job.id) {
    buildParams(box, "rerun-param-");
    fillParams(box, job.parameters || {});
    panel.dataset.job = job.id;
  }
  const from = rerunSource(job);
  $("#rerun").disabled = !from;
  $("#rerun-note").textContent = !from ? "This page no longer has the cloud of this job: upload it again."
    : from.kind === "sample" ? `re-sends the sample ${from.name}` : `re-sends ${from.source.name}`;
  $("#rerun-error").textContent = "";
  panel.hidden = false;
}

async function rerun(ev) {
  ev.preventDefault();
  const job = state.job;
  const from = job && rerunSource(job);
  if (!from) return;
  $("#rerun-error").textContent = "";
  $("#rerun").disabled = true;
  try {
    const source = from.kind === "kept" ? from.source : await fetchSample(from.name);
    await submitCloud(source, $("#rerun-params"));
  } catch (err) {
    $("#rerun-error").textContent = err.message;
    $("#rerun").disabled = false;
  }
}

// ---- the result: 3D view, render with drag-to-orbit, stats, timings, downloads ------------------
function fillTable(sel, obj, digits) {
  const body = $(sel + " tbody");
  body.textContent = "";
  for (const [k, v] of Object.entries(obj || {})) {
    const tr = body.insertRow();
    tr.insertCell().textContent = k;
    const td = tr.insertCell();
    td.className = typeof v === "number" ? "num" : "";
    td.textContent = typeof v === "number" && digits !== undefined ? v.toFixed(digits)
      : typeof v === "number" && !Number.isInteger(v) ? String(Number(v.toPrecision(5)))
      : v !== null && typeof v === "object" ? JSON.stringify(v) : String(v);
  }
}

function showResult(job) {
  $("#result-panel").hidden = false;
  fillTable("#stats", job.stats);
  fillTable("#timings", job.timings, 3);
  const dl = $("#downloads");
  dl.textContent = "Download: ";
  for (const [fmt, url] of Object.entries(job.links.mesh)) {
    const a = document.createElement("a");
    a.href = url;
    a.textContent = fmt.toUpperCase();
    a.dataset.format = fmt;
    a.onclick = (ev) => download(ev, url, fmt);
    dl.appendChild(a);
  }
  render();
  viewer.show(job);
  showErrorPicture(job);
}

// Sample clouds have a known exact surface: the service draws the error on the mesh (404 for any
// other cloud, so only a job whose file bears a sample's name asks; the service checks the bytes).
async function showErrorPicture(job) {
  const fig = $("#error-figure");
  fig.hidden = true;
  if (!(state.samples && state.samples.has(job.upload && job.upload.filename))) {
    fig.dataset.state = "none";
    return;
  }
  fig.dataset.state = "loading";
  const r = await fetch(`/v1/reconstructions/${job.id}/error.png`, { headers: authHeaders() });
  if (!r.ok) {
    fig.dataset.state = r.status === 404 ? "none" : "error";
    return;
  }
  const img = $("#error-img");
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(await r.blob());
  await img.decode().catch(() => {});
  fig.hidden = false;
  fig.dataset.state = "shown";
  fig.dataset.job = job.id;
}

async function download(ev, url, fmt) {
  if (!authHeaders().Authorization) return; // plain link works when the service is open
  ev.preventDefault();
  const res = await api(url);
  const name = (res.headers.get("content-disposition") || "").match(/filename="?([^";]+)/);
  const a = document.createElement("a");
  a.href = URL.createObjectURL(await res.blob());
  a.download = name ? name[1] : "mesh." + fmt;
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

async function render() {
  const job = state.job;
  if (!job || job.status !== "succeeded") return;
  const img = $("#render");
  const size = Math.round(Math.min(512, img.parentElement.clientWidth || 512));
  const q = new URLSearchParams({
    width: size, height: size,
    azimuth: state.view.azimuth.toFixed(1), elevation: state.view.elevation.toFixed(1),
    mode: $("#depth-toggle").checked ? "depth" : "shaded",
    surface: $("#surface-select").value, format: "png",
  });
  const seq = ++state.renderSeq;
  $("#render-busy").hidden = false;
  try {
    const blob = await (await api(`/v1/reconstructions/${job.id}/render?${q}`)).blob();
    if (seq !== state.renderSeq) return; // a newer view was asked for meanwhile
    if (state.renderUrl) URL.revokeObjectURL(state.renderUrl);
    state.renderUrl = URL.createObjectURL(blob);
    img.src = state.renderUrl;
  } catch (err) {
    $("#job-error").textContent = "render: " + err.message;
  } finally {
    if (seq === state.renderSeq) $("#render-busy").hidden = true;
  }
  $("#view-angles").textContent = `azimuth ${state.view.azimuth.toFixed(0)}°, elevation ${state.view.elevation.toFixed(0)}°`;
}

function setupOrbit() {
  const frame = document.querySelector(".frame");
  let drag = null;
  frame.addEventListener("pointerdown", (ev) => {
    drag = { x: ev.clientX, y: ev.clientY, az: state.view.azimuth, el: state.view.elevation };
    frame.setPointerCapture(ev.pointerId);
  });
  frame.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    state.view.azimuth = drag.az - (ev.clientX - drag.x) * 0.5;
    state.view.elevation = Math.max(-85, Math.min(85, drag.el + (ev.clientY - drag.y) * 0.5));
    $("#view-angles").textContent = `azimuth ${state.view.azimuth.toFixed(0)}°, elevation ${state.view.elevation.toFixed(0)}°`;
  });
  const end = (ev) => {
    if (!drag) return;
    const moved = Math.abs(ev.clientX - drag.x) + Math.abs(ev.clientY - drag.y) > 2;
    drag = null;
    if (moved) render();
  };
  frame.addEventListener("pointerup", end);
  frame.addEventListener("pointercancel", end);
}

// ---- the interactive 3D view: the job's GLB in three.js, orbit/zoom/pan with OrbitControls ---------
// Drawn on demand (after loading and on every camera change), not in an animation loop. The camera
// starts where the server-side render's does (z up, azimuth 30°, elevation 20°, 40° field of view,
// the bounding sphere framed), so the two pictures side by side agree. #view3d's data-state says
// where it is: empty, loading, ready (data-job = the job shown), error or unavailable (no WebGL).
const BACKGROUND = 0x1b232c;

const viewer = {
  renderer: null, scene: null, camera: null, controls: null, model: null, home: null, seq: 0,

  init() {
    if (this.renderer || this.failed) return !!this.renderer;
    const box = $("#view3d");
    try {
      // preserveDrawingBuffer: the canvas can be read back (screenshots, the browser test).
      this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    } catch (err) {
      this.failed = true;
      box.dataset.state = "unavailable";
      $("#view3d-note").textContent = "No 3D view: this browser has no WebGL (" + err.message + ").";
      return false;
    }
    this.renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    box.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(BACKGROUND);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 100);
    this.camera.up.set(0, 0, 1);
    // a head-light that follows the camera, and a key light fixed in the scene (from above)
    const head = new THREE.DirectionalLight(0xffffff, 1.0);
    head.position.set(0, 0, 1);
    head.target.position.set(0, 0, -1);
    this.camera.add(head, head.target);
    this.scene.add(this.camera);
    this.key = new THREE.DirectionalLight(0xffffff, 2.0);
    this.scene.add(this.key, this.key.target);
    this.scene.add(new THREE.HemisphereLight(0xdde6f0, 0x3a3228, 0.3).translateZ(1));
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.draw());
    new ResizeObserver(() => this.resize()).observe(box);
    this.resize();
    return true;
  },

  resize() {
    const box = $("#view3d");
    const w = Math.round(box.clientWidth);
    if (!this.renderer || w < 1) return;
    this.renderer.setSize(w, w, true);
    this.camera.aspect = 1;
    this.camera.updateProjectionMatrix();
    this.draw();
  },

  draw() {
    if (this.renderer) this.renderer.render(this.scene, this.camera);
  },

  clearPoints() {
    if (!this.points) return;
    this.scene.remove(this.points);
    this.points.geometry.dispose();
    this.points.material.dispose();
    this.points = null;
  },

  // The uploaded cloud over the mesh: /v1/reconstructions/{id}/points holds raw float32 x y z.
  async setPoints(on) {
    const box = $("#view3d");
    if (!on) {
      if (this.points) this.points.visible = false;
      box.dataset.points = "off";
      this.draw();
      return;
    }
    if (!this.model || !this.job) return;
    if (this.points && this.points.userData.job === this.job.id) {
      this.points.visible = true;
      box.dataset.points = "on";
      this.draw();
      return;
    }
    const job = this.job;
    box.dataset.points = "loading";
    try {
      const url = (job.links && job.links.points) || `/v1/reconstructions/${job.id}/points`;
      const xyz = new Float32Array(await (await api(url)).arrayBuffer());
      if (this.job !== job) return;
      this.clearPoints();
      const geom = new THREE.BufferGeometry();
      geom.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
      const size = new THREE.Box3().setFromObject(this.model).getSize(new THREE.Vector3()).length();
      const material = new THREE.PointsMaterial({ color: 0xd9480f, size: size / 400, sizeAttenuation: true });
      this.points = new THREE.Points(geom, material);
      this.points.userData.job = job.id;
      this.scene.add(this.points);
      box.dataset.points = "on";
      box.dataset.pointCount = String(xyz.length / 3);
      this.draw();
    } catch (err) {
      box.dataset.points = "error";
      $("#view3d-note").textContent = "points: " + err.message;
    }
  },

  clear() {
    this.clearPoints();
    if (!this.model) return;
    this.scene.remove(this.model);
    this.model.traverse((o) => {
      if (o.geometry) o.geometry.dispose();
      if (o.material) o.material.dispose();
    });
    this.model = null;
  },

  async show(job) {
    const box = $("#view3d");
    if (box.dataset.job === job.id && box.dataset.state === "ready") return;
    if (!this.init()) return;
    const seq = ++this.seq;
    box.dataset.state = "loading";
    delete box.dataset.job;
    $("#view3d-note").textContent = "loading the mesh…";
    try {
      const url = job.links.mesh.glb || `/v1/reconstructions/${job.id}/mesh?format=glb`;
      const data = await (await api(url)).arrayBuffer();
      const gltf = await new GLTFLoader().parseAsync(data, "");
      if (seq !== this.seq) return; // another job was shown meanwhile
      this.clear();
      this.model = gltf.scene;
      let faces = 0;
      this.model.traverse((o) => {
        if (!o.isMesh) return;
        if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
        faces += (o.geometry.index ? o.geometry.index.count : o.geometry.attributes.position.count) / 3;
        o.material = new THREE.MeshStandardMaterial({
          color: 0xc9d3de, roughness: 0.55, metalness: 0.0, side: THREE.DoubleSide,
          wireframe: $("#wireframe-toggle").checked,
        });
      });
      this.scene.add(this.model);
      this.job = job;
      this.frame();
      box.dataset.state = "ready";
      box.dataset.job = job.id;
      if ($("#points-toggle").checked) this.setPoints(true);
      $("#view3d-note").textContent = `${Math.round(faces).toLocaleString("en")} triangles`;
    } catch (err) {
      if (seq !== this.seq) return;
      box.dataset.state = "error";
      $("#view3d-note").textContent = "3D view: " + err.message;
    }
  },

  // Put the camera where the server-side render's default camera is.
  frame() {
    const bounds = new THREE.Box3().setFromObject(this.model);
    const centre = bounds.getCenter(new THREE.Vector3());
    const radius = Math.max(1e-9, 0.5 * bounds.getSize(new THREE.Vector3()).length());
    const dist = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov) / 2);
    const az = THREE.MathUtils.degToRad(30), el = THREE.MathUtils.degToRad(20);
    const dir = new THREE.Vector3(Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el));
    this.camera.near = dist / 100;
    this.camera.far = dist * 100;
    this.camera.position.copy(centre).addScaledVector(dir, dist);
    this.camera.updateProjectionMatrix();
    this.key.position.copy(centre).add(new THREE.Vector3(-0.5, 0.3, 1).multiplyScalar(dist));
    this.key.target.position.copy(centre);
    this.controls.target.copy(centre);
    this.controls.minDistance = radius * 0.05;
    this.controls.maxDistance = dist * 20;
    this.controls.update();
    this.draw();
  },

  setWireframe(on) {
    if (!this.model) return;
    this.model.traverse((o) => { if (o.isMesh) o.material.wireframe = on; });
    this.draw();
  },
};

async function refreshHistory() {
  try {
    const page = await (await api("/v1/reconstructions?limit=10")).json();
    const ul = $("#history");
    ul.textContent = "";
    for (const j of page.items) {
      const li = document.createElement("li");
      li.textContent = `${j.id.slice(0, 8)} · ${j.upload.filename || "upload"} · ${j.status}`;
      li.onclick = () => follow(j.id);
      ul.appendChild(li);
    }
  } catch (err) { /* history is optional */ }
}

async function init() {
  const key = $("#api-key");
  key.value = localStorage.getItem("recon-api-key") || "";
  key.onchange = () => { localStorage.setItem("recon-api-key", key.value.trim()); start(); };
  $("#job-form").addEventListener("submit", submit);
  $("#rerun-form").addEventListener("submit", rerun);
  $("#cancel").onclick = cancel;
  $("#depth-toggle").onchange = render;
  $("#surface-select").onchange = render;
  $("#wireframe-toggle").onchange = (ev) => viewer.setWireframe(ev.target.checked);
  $("#points-toggle").onchange = (ev) => viewer.setPoints(ev.target.checked);
  $("#view3d-reset").onclick = () => { if (viewer.model) viewer.frame(); };
  setupOrbit();
  start();
}

async function start() {
  $("#form-error").textContent = "";
  try {
    await loadCapabilities();
    await loadSamples();
    refreshHistory();
  } catch (err) {
    $("#form-error").textContent = err.status === 401 ? "This service needs an API key (top right)." : err.message;
  }
}

init();
