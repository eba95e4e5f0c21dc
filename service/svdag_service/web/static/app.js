// The dashboard of GET /: upload a mesh (the form's options are read from the API's own
// OpenAPI document), watch this browser's jobs (polled: status, stage, progress, time
// left, a failed job's message), and the stored DAGs with their render.png thumbnail, key
// statistics and links to the file, its statistics and the viewer.
//
// <html data-svdag="ready"> once the first list of DAGs is shown.

import { apiKey, getJSON, objectURL, setApiKey } from "./api.js";

const $ = (id) => document.getElementById(id);
const root = document.documentElement;
const JOBS = "svdag.jobs"; // this browser's jobs: [{id, name}], newest first
const POLL_MS = 500;
const KEPT_JOBS = 20;
const HANDLED = new Set(["mesh", "depth", "bounds"]); // fields with inputs of their own
const numberFormat = new Intl.NumberFormat("en");

let chosen = null; // the mesh File to upload
const polling = new Set();
const thumbnails = new Map(); // id -> object URL

// ------------------------------------------------------------------ helpers

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === "class") node.className = value;
    else if (name === "text") node.textContent = value;
    else node.setAttribute(name, value);
  }
  for (const child of children) node.append(child);
  return node;
}

function bytes(n) {
  if (n === null || n === undefined) return "–";
  const units = ["B", "KB", "MB", "GB", "TB"];
  let value = n;
  let unit = 0;
  while (value >= 1000 && unit < units.length - 1) {
    value /= 1000;
    unit += 1;
  }
  return `${value.toFixed(unit === 0 ? 0 : 1)} ${units[unit]}`;
}

function seconds(s) {
  if (s === null || s === undefined) return "";
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
}

function say(id, text, kind = "") {
  const node = $(id);
  node.textContent = text;
  node.className = `form-message ${kind}`;
}

function storedJobs() {
  try {
    return JSON.parse(localStorage.getItem(JOBS) || "[]");
  } catch {
    return [];
  }
}

function rememberJob(id, name) {
  const jobs = storedJobs().filter((j) => j.id !== id);
  jobs.unshift({ id, name });
  localStorage.setItem(JOBS, JSON.stringify(jobs.slice(0, KEPT_JOBS)));
}

// ------------------------------------------------------------------ the form

/** The build form's extra options, from the API's own description of POST /build. */
async function loadOptions() {
  let doc;
  try {
    doc = await getJSON("/openapi.json");
  } catch {
    return; // (a key-only /openapi.json without a key): depth and bounds still work
  }
  const form = doc.paths?.["/build"]?.post?.requestBody?.content?.["multipart/form-data"]?.schema;
  const props = form?.properties || {};
  const depth = props.depth || {};
  for (const name of ["minimum", "maximum"]) {
    if (depth[name] !== undefined) $("depth")[name === "minimum" ? "min" : "max"] = depth[name];
  }
  if (depth.default !== undefined) $("depth").value = depth.default;
  const extra = $("extra-fields");
  extra.replaceChildren();
  for (const [name, schema] of Object.entries(props)) {
    if (!HANDLED.has(name)) extra.append(optionField(name, schema));
  }
}

function optionField(name, schema) {
  const id = `option-${name}`;
  const label = el("label", { for: id, text: schema.description ? `${name}: ${schema.description}` : name });
  let input;
  if (schema.type === "boolean") {
    input = el("input", { type: "checkbox", id, "data-option": name });
    if (schema.default === true) input.checked = true;
    return el("div", { class: "field" }, el("span", {}, input, " ", label));
  }
  if (Array.isArray(schema.enum)) {
    input = el("select", { id, "data-option": name }, el("option", { value: "", text: "default" }));
    for (const value of schema.enum) input.append(el("option", { value, text: String(value) }));
  } else if (schema.type === "integer" || schema.type === "number") {
    input = el("input", { type: "number", id, "data-option": name, step: schema.type === "integer" ? "1" : "any" });
    if (schema.minimum !== undefined) input.min = schema.minimum;
    if (schema.maximum !== undefined) input.max = schema.maximum;
    if (schema.default !== undefined) input.placeholder = String(schema.default);
  } else {
    input = el("input", { type: "text", id, "data-option": name });
  }
  return el("div", { class: "field" }, label, input);
}

function formData() {
  const data = new FormData();
  data.append("mesh", chosen, chosen.name);
  data.append("depth", $("depth").value);
  const bounds = ["x", "y", "z", "side"].map((a) => $(`bound-${a}`).value.trim());
  if (bounds.some((b) => b !== "")) data.append("bounds", bounds.join(","));
  for (const input of document.querySelectorAll("[data-option]")) {
    const name = input.dataset.option;
    if (input.type === "checkbox") {
      if (input.checked) data.append(name, "true");
    } else if (input.value !== "") {
      data.append(name, input.value);
    }
  }
  return data;
}

function choose(file) {
  chosen = file || null;
  $("file-name").textContent = chosen ? `${chosen.name} (${bytes(chosen.size)})` : "";
}

function installForm() {
  const drop = $("drop");
  const input = $("mesh");
  drop.addEventListener("click", () => input.click());
  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") input.click();
  });
  input.addEventListener("change", () => choose(input.files[0]));
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    choose(e.dataTransfer.files[0]);
  });
  $("upload").addEventListener("submit", (e) => {
    e.preventDefault();
    submit();
  });
}

/** POST /build with the upload's progress (XMLHttpRequest: fetch has none). */
function submit() {
  if (!chosen) {
    say("form-message", "Choose a mesh file first.", "bad");
    return;
  }
  const xhr = new XMLHttpRequest();
  xhr.open("POST", "/build");
  if (apiKey()) xhr.setRequestHeader("Authorization", `Bearer ${apiKey()}`);
  xhr.upload.addEventListener("progress", (e) => {
    if (e.lengthComputable) say("form-message", `Uploading… ${Math.round((100 * e.loaded) / e.total)} %`);
  });
  xhr.addEventListener("load", () => {
    let body = null;
    try {
      body = JSON.parse(xhr.responseText);
    } catch {
      // not JSON
    }
    if (xhr.status === 200 || xhr.status === 202) {
      say("form-message", xhr.status === 200 ? "Already built." : "Accepted: building.", "good");
      rememberJob(body.id, chosen.name);
      showJobs();
    } else {
      say("form-message", (body && body.detail) || `${xhr.status} ${xhr.statusText}`, "bad");
    }
    $("submit").disabled = false;
  });
  xhr.addEventListener("error", () => {
    say("form-message", "The upload failed: the service cannot be reached.", "bad");
    $("submit").disabled = false;
  });
  $("submit").disabled = true;
  say("form-message", "Uploading…");
  xhr.send(formData());
}

// ------------------------------------------------------------------ jobs

function showJobs() {
  const list = $("jobs");
  const jobs = storedJobs();
  if (jobs.length === 0) return;
  list.replaceChildren();
  for (const { id, name } of jobs) {
    const item = el("li", { class: "job", id: `job-${id}`, "data-status": "unknown" },
      el("span", { class: "name", text: name || id.slice(0, 12) }),
      el("span", { class: "meta status", text: "…" }),
      el("progress", { max: "1", value: "0" }));
    list.append(item);
    poll(id);
  }
}

async function poll(id) {
  if (polling.has(id)) return;
  polling.add(id);
  try {
    for (;;) {
      let job;
      try {
        job = await getJSON(`/jobs/${id}`);
      } catch (err) {
        showJob(id, { status: "unknown", error: err.message });
        return;
      }
      showJob(id, job);
      if (!["queued", "running"].includes(job.status)) {
        if (job.status === "done") listDags();
        return;
      }
      await new Promise((resolve) => setTimeout(resolve, POLL_MS));
    }
  } finally {
    polling.delete(id);
  }
}

function showJob(id, job) {
  const item = $(`job-${id}`);
  if (!item) return;
  item.dataset.status = job.status;
  const parts = [job.status];
  if (job.stage && job.status === "running") parts.push(job.stage);
  if (job.progress !== undefined) parts.push(`${Math.round(100 * job.progress)} %`);
  if (job.eta_seconds !== null && job.eta_seconds !== undefined) {
    parts.push(`about ${seconds(job.eta_seconds)} left`);
  }
  if (job.options) parts.push(`depth ${job.options.depth}`);
  item.querySelector(".status").textContent = parts.join(" · ");
  item.querySelector("progress").value = job.progress || 0;
  item.querySelector(".error")?.remove();
  if (job.error) item.append(el("div", { class: "error bad", text: job.error }));
}

// ------------------------------------------------------------------ stored DAGs

async function listDags() {
  let page;
  try {
    page = await getJSON("/dags?limit=48");
  } catch (err) {
    say("dags-message", err.message, "bad");
    root.dataset.svdag = "ready";
    return;
  }
  say("dags-message", page.items.length ? "" : "No DAG stored yet.");
  const grid = $("dags");
  const cards = page.items.map((item) => $(`dag-${item.id}`) || dagCard(item));
  grid.replaceChildren(...cards);
  root.dataset.svdag = "ready";
}

function dagCard(item) {
  const id = item.id;
  const img = el("img", { alt: `render of ${item.filename || id}`, loading: "lazy" });
  const stats = el("dl", { class: "stats" });
  const links = el("div", { class: "links" },
    keyedLink(`/dag/${id}`, "file", `${id}.svdag`),
    keyedLink(`/dag/${id}/stats`, "stats", null),
    el("a", { href: `/view/${id}`, text: "viewer", class: "view" }));
  const card = el("article", { class: "dag", id: `dag-${id}`, "data-id": id }, img,
    el("div", { class: "body" }, el("div", { class: "name", text: item.filename || id.slice(0, 12) }),
      stats, links));
  thumbnail(id, img);
  fillStats(id, stats);
  return card;
}

/** A link that works with a key too: fetched with it, then saved or shown. */
function keyedLink(href, text, download) {
  const a = el("a", { href, text });
  if (download) a.setAttribute("download", download);
  a.addEventListener("click", async (e) => {
    if (!apiKey()) return; // an open API: the plain link works
    e.preventDefault();
    try {
      const url = await objectURL(href);
      const out = el("a", { href: url });
      if (download) out.download = download;
      else out.target = "_blank";
      out.click();
    } catch (err) {
      say("dags-message", err.message, "bad");
    }
  });
  return a;
}

async function thumbnail(id, img) {
  try {
    if (!thumbnails.has(id)) {
      thumbnails.set(id, await objectURL(`/dag/${id}/render.png?width=320&height=240`));
    }
    img.src = thumbnails.get(id);
  } catch (err) {
    img.alt = `no picture: ${err.message}`;
  }
}

async function fillStats(id, dl) {
  let body;
  try {
    body = await getJSON(`/dag/${id}/stats`);
  } catch (err) {
    dl.append(el("dt", { text: "stats" }), el("dd", { text: err.message }));
    return;
  }
  const s = body.stats || {};
  const rays = s.rays;
  const rayText = rays
    ? `${rays.violations === 0 ? "passed" : `${rays.violations} violations`}, ${numberFormat.format(rays.checked)} checked`
    : "–";
  const rows = [
    ["depth", s.depth !== undefined ? `${s.depth} (${numberFormat.format(s.resolution || 2 ** s.depth)}³)` : "–"],
    ["voxels", s.voxels !== undefined ? numberFormat.format(s.voxels) : "–"],
    ["nodes", s.dag_nodes !== undefined ? numberFormat.format(s.dag_nodes) : "–"],
    ["bytes", bytes(body.size)],
    ["bits per voxel", s.bits_per_voxel !== undefined ? s.bits_per_voxel.toFixed(3) : "–"],
    ["reduction", s.reduction !== undefined ? `${s.reduction.toFixed(2)}×` : "–"],
    ["build time", s.timings?.total !== undefined ? seconds(s.timings.total) : "–"],
    ["test rays", rayText],
  ];
  for (const [name, value] of rows) {
    dl.append(el("dt", { text: name }), el("dd", { text: value, "data-stat": name }));
  }
}

// ------------------------------------------------------------------ start

function installKey() {
  const input = $("key");
  input.value = apiKey();
  input.addEventListener("change", () => {
    setApiKey(input.value.trim());
    thumbnails.clear();
    $("dags").replaceChildren();
    listDags();
    showJobs();
    loadOptions();
  });
}

installKey();
installForm();
showJobs();
loadOptions();
listDags();
// For a person's refresh of the list now and then (other browsers' builds).
setInterval(() => {
  if (document.visibilityState === "visible") listDags();
}, 30000);

