// The web page of the recon service: pick or upload a cloud, follow the job, look at the result.
// Plain browser JavaScript, no framework and nothing from a CDN; every call goes to this server's /v1 API.
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = { job: null, view: { azimuth: 30, elevation: 20 }, poll: null, renderUrl: null, renderSeq: 0 };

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

// ---- parameters form, from /v1/capabilities -------------------------------------------------
function paramInput(name, spec) {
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
  input.id = "param-" + name;
  if (spec.help) label.title = spec.help;
  label.appendChild(input);
  return label;
}

async function loadCapabilities() {
  const caps = await (await api("/v1/capabilities")).json();
  const box = $("#params");
  box.textContent = "";
  for (const [name, spec] of Object.entries(caps.parameters)) box.appendChild(paramInput(name, spec));
  // Small defaults for the web page: quick jobs.
  const res = $("#param-resolution");
  if (res && !res.value) res.placeholder = "auto";
  $("#cloud-file").accept = caps.cloud_formats.map((f) => "." + f).join(",");
  return caps;
}

async function loadSamples() {
  const sel = $("#sample-select");
  const items = (await (await api("/v1/samples")).json()).items;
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
async function submit(ev) {
  ev.preventDefault();
  $("#form-error").textContent = "";
  const form = new FormData();
  const source = document.querySelector("input[name=source]:checked").value;
  try {
    if (source === "sample") {
      const name = $("#sample-select").value;
      if (!name) throw new Error("pick a sample or upload a file");
      const blob = await (await api("/v1/samples/" + encodeURIComponent(name))).blob();
      form.append("cloud", blob, name);
    } else {
      const file = $("#cloud-file").files[0];
      if (!file) throw new Error("choose a cloud file to upload");
      form.append("cloud", file, file.name);
    }
    for (const el of $("#params").querySelectorAll("input, select")) {
      if (el.type === "checkbox") form.append(el.name, el.checked ? "true" : "false");
      else if (el.value !== "") form.append(el.name, el.value);
    }
    $("#submit").disabled = true;
    const accepted = await (await api("/v1/reconstructions", { method: "POST", body: form })).json();
    follow(accepted.id);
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
  $("#job-id").textContent = id.slice(0, 8);
  $("#job-error").textContent = "";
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
  state.job = job;
  const st = $("#status");
  st.textContent = job.status;
  st.className = "status " + job.status;
  $("#stage").textContent = job.stage && job.status === "running" ? "— " + job.stage : "";
  $("#progress").value = job.progress;
  $("#cancel").hidden = !(job.status === "queued" || job.status === "running");
  if (job.status === "succeeded") {
    showResult(job);
    refreshHistory();
  } else if (job.status === "failed" || job.status === "cancelled") {
    $("#job-error").textContent = job.error || job.status;
    refreshHistory();
  } else {
    state.poll = setTimeout(() => poll(id), 400);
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

// ---- the result: render with drag-to-orbit, stats, timings, downloads ---------------------------
function fillTable(sel, obj, digits) {
  const body = $(sel + " tbody");
  body.textContent = "";
  for (const [k, v] of Object.entries(obj || {})) {
    const tr = body.insertRow();
    tr.insertCell().textContent = k;
    const td = tr.insertCell();
    td.className = typeof v === "number" ? "num" : "";
    td.textContent = typeof v === "number" && digits !== undefined ? v.toFixed(digits)
      : typeof v === "object" ? JSON.stringify(v) : String(v);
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
  $("#cancel").onclick = cancel;
  $("#depth-toggle").onchange = render;
  $("#surface-select").onchange = render;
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
