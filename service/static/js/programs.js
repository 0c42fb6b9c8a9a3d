// Measurement programs: the list (name, current version, hash, what each acquires), one program's version (its
// acquisition, evaluation steps, tolerances, versions and recent runs) and the run form (serial, part id, context).
// An operator runs, a viewer only reads; the service decides, and its refusal is shown as it is.

import { getJson, idempotencyKey, postJson } from "./api.js";
import { applyRole, clearFieldErrors, report, showFieldErrors } from "./app.js";
import { number, tableRow, unitText, verdictBadge } from "./verdicts.js";

const $ = (id) => document.getElementById(id);
const RECENT_RUNS = 10;
let shown = null; // the program version on show: {name, version, sha256}
let generation = 0;

function link(hash, text) {
  const a = document.createElement("a");
  a.href = hash;
  a.textContent = text;
  return a;
}

function heights(z) {
  if (Array.isArray(z)) return `${z.length} heights ${number(Math.min(...z))} … ${number(Math.max(...z))} µm`;
  if (z && typeof z === "object") {
    const slices = Math.floor((z.stop - z.start) / z.step + 1e-9) + 1;
    return `${number(z.start)} … ${number(z.stop)} µm, step ${number(z.step)} µm (${slices} slices)`;
  }
  return z === null || z === undefined ? "where the stage is" : `at ${number(z)} µm`;
}

// One line on what a program acquires: "zsweep −6 … 36 µm, step 2 µm (22 slices)", "burst of 8 frames at 0 µm".
export function acquires(acquisition) {
  const a = acquisition;
  if (a.kind === "zsweep") return `zsweep ${heights(a.z_um)}`;
  if (a.kind === "burst") return `burst of ${a.frames} frames ${heights(a.z_um)}, ${a.scale}× ${a.method}`;
  return `${a.kind} ${heights(a.z_um)}`;
}

// Nested settings as "key value" lines: {light: {A: 60}} -> [["light.A", "60"]].
function flatten(value, prefix = "") {
  if (value === null || value === undefined) return [];
  if (Array.isArray(value)) {
    return [[prefix, value.map((v) => (typeof v === "object" ? JSON.stringify(v) : `${v}`)).join(", ") || "none"]];
  }
  if (typeof value === "object") {
    return Object.entries(value).flatMap(([k, v]) => flatten(v, prefix ? `${prefix}.${k}` : k));
  }
  return [[prefix, `${value}`]];
}

function region(r) {
  const unit = unitText(r.unit);
  if (r.shape === "rectangle") return `rectangle ${number(r.width)} × ${number(r.height)} ${unit} at (${number(r.x)}, ${number(r.y)})`;
  if (r.shape === "circle") return `circle of radius ${number(r.radius)} ${unit} at (${number(r.cx)}, ${number(r.cy)})`;
  return `polygon of ${r.points.length} vertices (${unit})`;
}

// What a step looks at and how: its regions in words first, then its other settings.
function stepSettings(step) {
  const regions = [];
  const others = [];
  for (const [key, value] of Object.entries(step)) {
    if (key === "id" || key === "kind" || value === null) continue;
    if (value && typeof value === "object" && value.shape) regions.push(`${key}: ${region(value)}`);
    else others.push(...flatten(value, key).map(([k, v]) => `${k} ${v}`));
  }
  return [...regions, ...others].join("; ");
}

export async function show([name, version]) {
  const mine = ++generation;
  const page = $("page-programs");
  page.dataset.ready = "";
  clearFieldErrors($("run-form"));
  try {
    if (name) await showProgram(name, version ? Number(version) : null, () => mine === generation);
    else await showList(() => mine === generation);
    if (mine === generation) page.dataset.ready = "true";
  } catch (err) {
    if (mine !== generation) return;
    report(err);
    page.dataset.ready = "error";
  }
}

async function showList(current) {
  const listing = await getJson("programs");
  if (!current()) return;
  $("prog-title").textContent = "";
  $("programs-list").hidden = false;
  $("program-view").hidden = true;
  $("programs-rows").replaceChildren(...listing.items.map((p) => {
    const tr = tableRow([link(`#/programs/${p.name}`, p.name), `${p.version}`, p.sha256.slice(0, 12),
      acquires(p.definition.acquisition), p.definition.description, link(`#/programs/${p.name}`, "Open")]);
    tr.cells[2].title = p.sha256;
    tr.cells[4].className = "wide";
    tr.dataset.program = p.name;
    return tr;
  }));
  $("programs-empty").hidden = listing.items.length > 0;
}

async function showProgram(name, version, current) {
  const [program, versions, runs] = await Promise.all([
    getJson(version ? `programs/${name}/versions/${version}` : `programs/${name}`),
    getJson(`programs/${name}/versions`),
    getJson(`jobs?program=${encodeURIComponent(name)}&limit=${RECENT_RUNS}`)]);
  if (!current()) return;
  const latest = versions.items.at(-1);
  shown = { name, version: program.version, sha256: program.sha256 };
  $("programs-list").hidden = true;
  $("program-view").hidden = false;
  $("prog-title").textContent = `${name} v${program.version}`;
  const d = program.definition;
  $("prog-about").textContent = `${d.description ? `${d.description}. ` : ""}Version ${program.version}` +
    (program.version === latest.version ? " (current)" : ` (the current one is ${latest.version})`) +
    ` · sha256 ${program.sha256} · from ${program.source}`;
  $("run-version").textContent = `(version ${program.version})`;

  $("prog-acquisition").replaceChildren(...[["What", acquires(d.acquisition)],
    ...flatten(d.acquisition).filter(([k]) => k !== "kind")]
    .map(([k, v]) => { const tr = tableRow([k, v]); tr.dataset.key = k; return tr; }));
  $("prog-steps").tBodies[0].replaceChildren(...d.evaluation.map((step) => {
    const tr = tableRow([step.id, step.kind, stepSettings(step)]);
    tr.cells[2].className = "steps-detail";
    tr.dataset.step = step.id;
    return tr;
  }));
  $("prog-tolerances").tBodies[0].replaceChildren(...Object.entries(d.tolerances).map(([characteristic, t]) => {
    const tr = tableRow([characteristic, number(t.nominal), number(t.lower), number(t.upper), unitText(t.unit)]);
    tr.dataset.characteristic = characteristic;
    return tr;
  }));
  $("prog-versions").tBodies[0].replaceChildren(...versions.items.map((v) => {
    const tr = tableRow([`${v.version}`, new Date(v.created_at).toLocaleString(), v.source, v.sha256.slice(0, 12),
      v.version === program.version ? "shown" : link(`#/programs/${name}/${v.version}`, "View")]);
    tr.cells[2].className = "wide";
    tr.cells[3].title = v.sha256;
    tr.dataset.version = v.version;
    if (v.version === program.version) tr.classList.add("this-one");
    return tr;
  }));
  $("prog-runs").tBodies[0].replaceChildren(...runs.items.map((job) => {
    const tr = tableRow([link(`#/results/${job.id}`, job.id), job.program ? job.program.serial : "", job.state,
      verdictBadge(job.verdict), link(`#/results/${job.id}`, "Open")]);
    tr.cells[2].className = `state-${job.state}`;
    tr.dataset.job = job.id;
    return tr;
  }));
  if (!$("context-rows").children.length) addContextRow();
  applyRole($("page-programs"));
}

function addContextRow(key = "", value = "") {
  const line = document.createElement("div");
  line.className = "context-row";
  for (const [label, name, text] of [["Key", "context-key", key], ["Value", "context-value", value]]) {
    const l = document.createElement("label");
    l.textContent = label;
    const input = document.createElement("input");
    input.type = "text";
    input.className = name;
    input.value = text;
    l.append(input);
    line.append(l);
  }
  const remove = document.createElement("button");
  remove.type = "button";
  remove.textContent = "Remove";
  remove.addEventListener("click", () => line.remove());
  line.append(remove);
  $("context-rows").append(line);
}

// The run as POST /programs/{name}/runs takes it; the version shown is pinned by its hash, so what the operator
// read is what runs. Empty optional fields are left out; the service names what is wrong with the rest.
function runBody() {
  const form = $("run-form");
  const body = { serial: form.elements.serial.value.trim(), version: shown.version, sha256: shown.sha256 };
  const part = form.elements.part_id.value.trim();
  if (part) body.part_id = part;
  const context = {};
  for (const line of $("context-rows").children) {
    const key = line.querySelector(".context-key").value.trim();
    if (key) context[key] = line.querySelector(".context-value").value;
  }
  if (Object.keys(context).length) body.context = context;
  return body;
}

$("context-add").addEventListener("click", () => addContextRow());
$("run-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const form = event.target;
  clearFieldErrors(form);
  const button = $("run-start");
  button.disabled = true;
  try {
    const job = await postJson(`programs/${shown.name}/runs`, runBody(),
      { extraHeaders: { "Idempotency-Key": idempotencyKey() } });
    location.hash = `#/queue/${job.id}`;
  } catch (err) {
    showFieldErrors(form, err, $("run-error"));
  } finally {
    applyRole(form);
  }
});
