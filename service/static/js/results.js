// A job's results: a program run's characteristics and verdict, the height map (cursor readout, line profile and
// step height), the all-in-focus image, the point cloud in 3D, a burst's enhanced image and registered offsets, an
// MLA calibration against the others, the report's numbers and the downloads.

import { getBlob, getBuffer, getJson, postJson } from "./api.js";
import { report, role } from "./app.js";
import { CloudView } from "./cloud.js";
import { DepthView } from "./depthview.js";
import { readFloatTiff, readPly } from "./formats.js";
import { drawOffsets } from "./offsets.js";
import { fmt } from "./plot.js";
import { number, partLine, showCharacteristics, tableRow, unitText } from "./verdicts.js";

const $ = (id) => document.getElementById(id);
let view = null;
let cloud = null;
let urls = [];
let listeners = new AbortController(); // this page's window listeners, dropped with the result
let generation = 0; // a show() overtaken by the next one (the operator opened another job) stops drawing

export function hide() {
  for (const shown of [view, cloud]) if (shown) shown.destroy();
  view = null;
  cloud = null;
  listeners.abort();
  listeners = new AbortController();
  urls.forEach(URL.revokeObjectURL);
  urls = [];
}

function objectUrl(blob) {
  const url = URL.createObjectURL(blob);
  urls.push(url);
  return url;
}

function bytes(n) {
  return n < 1024 ? `${n} B` : n < 1 << 20 ? `${(n / 1024).toFixed(1)} KiB` : `${(n / (1 << 20)).toFixed(1)} MiB`;
}

export async function show([jobId]) {
  hide();
  const mine = ++generation;
  const current = () => mine === generation;
  const page = $("page-results");
  page.dataset.ready = "";
  $("res-job").textContent = jobId || "";
  for (const id of ["report-table", "downloads", "calibration-table"]) $(id).replaceChildren();
  for (const id of ["offsets-table", "calibrations-list"]) $(id).tBodies[0].replaceChildren();
  for (const id of ["report-json", "enhanced-about", "offsets-summary", "calibration-current"]) $(id).textContent = "";
  $("res-part").hidden = true;
  $("res-program").hidden = true;
  for (const id of ["aif-image", "enhanced-image"]) $(id).removeAttribute("src");
  $("step-readout").textContent = "";
  $("step-save").disabled = true;
  $("step-save").onclick = null;
  $("saved-evaluations").hidden = true;
  $("saved-evaluations").tBodies[0].replaceChildren();
  $("cursor-readout").textContent = "Point at the map to read the height; drag to draw a profile line.";
  for (const canvas of page.querySelectorAll("canvas")) canvas.getContext("2d").reset();
  for (const card of page.querySelectorAll("[data-result]")) card.hidden = true;
  try {
    const job = await getJson(`jobs/${jobId}`);
    if (!current()) return;
    $("res-status").textContent = `${job.kind} · ${job.state}` + (job.error ? `: ${job.error}` : "") +
      (job.finished_at ? ` · finished ${new Date(job.finished_at).toLocaleString()}` : "");
    $("res-status").className = `state-${job.state}`;
    const part = partLine(job);
    $("res-part").textContent = part;
    $("res-part").hidden = !part;
    if (job.kind === "program") showCharacteristics(job);
    const listing = await getJson(`jobs/${jobId}/results`);
    if (!current()) return;
    downloads(jobId, listing.items);
    const names = new Set(listing.items.map((r) => r.name));
    for (const card of page.querySelectorAll("[data-result]")) {
      card.hidden = (card.dataset.result ? !names.has(card.dataset.result) : !names.size) ||
        (card.dataset.kind !== undefined && card.dataset.kind !== job.kind);
    }
    const rep = names.has("report.json") ? await getJson(`jobs/${jobId}/results/report.json`) : null;
    if (!current()) return;
    if (rep) showReport(rep);
    if (rep && rep.burst) showBurst(rep.burst);
    if (names.has("grid.json")) {
      const listing = await getJson("calibrations/mla");
      if (!current()) return;
      showCalibration(jobId, listing);
    }
    // A light-field map lies on the refocused object grid, not on the sensor's pixels.
    const lightfield = rep && (rep.lightfield || (rep.burst && rep.burst.lightfield));
    const pxUm = lightfield ? lightfield.px_um : rep && rep.px_um ? rep.px_um : (await getJson("instrument")).px_um;
    if (names.has("depth.tiff")) {
      const depth = readFloatTiff(await getBuffer(`jobs/${jobId}/results/depth.tiff`));
      if (!current()) return;
      // The per-point 1σ (SFF's, µm, NaN where invalid), where the job wrote one: the readout gives height ± it.
      const uncertainty = names.has("uncertainty.tiff")
        ? readFloatTiff(await getBuffer(`jobs/${jobId}/results/uncertainty.tiff`), "uncertainty.tiff") : null;
      if (!current()) return;
      view = new DepthView(page, depth, pxUm, lightfield ? lightfield.origin_um : [0, 0], uncertainty);
      $("step-save").onclick = () => saveStep(jobId).catch(report);
      $("step-save").hidden = role() === "viewer"; // saving is an operator's; a viewer reads what was saved
      await showSaved(jobId);
      if (!current()) return;
    }
    if (names.has("enhanced.png")) {
      const image = await getBlob(`jobs/${jobId}/results/enhanced.png`);
      if (!current()) return;
      $("enhanced-image").src = objectUrl(image);
    }
    if (names.has("all_in_focus.png")) {
      const image = await getBlob(`jobs/${jobId}/results/all_in_focus.png`);
      if (!current()) return;
      $("aif-image").src = objectUrl(image);
    }
    if (names.has("points.ply") && view) {
      const points = readPly(await getBuffer(`jobs/${jobId}/results/points.ply`));
      if (!current()) return;
      cloud = new CloudView($("cloud-canvas"), points, view, $("cloud-bar"));
      $("cloud-zscale").onchange = (e) => cloud.setZScale(Number(e.target.value));
    }
    page.dataset.ready = "true";
  } catch (err) {
    if (!current()) return;
    report(err);
    page.dataset.ready = "error";
  }
}

// The operator's A/B step, kept with the job: the service evaluates it on depth.x3p (a step_height step on the
// two picked strips) and answers with the kept record.
async function saveStep(jobId) {
  const regions = view && view.stepRegions();
  if (!regions) return;
  await postJson(`jobs/${jobId}/evaluations`, {
    evaluation: [{ id: "step", kind: "step_height", ...regions }], note: "step A/B from the dashboard",
  });
  await showSaved(jobId);
}

async function showSaved(jobId) {
  const { items } = await getJson(`jobs/${jobId}/evaluations`);
  const table = $("saved-evaluations");
  table.hidden = !items.length;
  table.tBodies[0].replaceChildren(...items.map((e) => tableRow([`${e.id}`, new Date(e.created_at).toLocaleString(),
    e.created_by, e.note, e.characteristics.map((c) => c.value === null ? `${c.name} not evaluable: ${c.reason}`
      : `${c.name} ${number(c.value)}${c.uncertainty === null ? "" : ` ± ${number(c.uncertainty)}`} ${unitText(c.unit)}`)
      .join("; ")])));
}

function showReport(rep) {
  const lightfield = rep.lightfield || (rep.burst && rep.burst.lightfield);
  const rows = [
    ["Slices", rep.slices],
    ["Z range / µm", rep.z_range_um && rep.z_range_um.map((z) => fmt(z)).join(" … ")],
    ["Stage height / µm", rep.slices === undefined && Number.isFinite(rep.z_um) ? fmt(rep.z_um) : undefined],
    ["Frames", rep.frames],
    ["Pixel size / µm", rep.px_um === undefined ? undefined : fmt(rep.px_um, 3)],
  ];
  if (rep.burst) {
    rows.push(["Scale / method", `${rep.burst.scale}× ${rep.burst.method}`],
      ["Input → enhanced / px", `${rep.burst.input_shape.join(" × ")} → ${rep.burst.enhanced_shape.join(" × ")}`]);
  }
  if (lightfield) {
    rows.push(["Map grid / µm per px", fmt(lightfield.px_um, 3)],
      ["Map origin x, y / µm", lightfield.origin_um.map((v) => fmt(v, 1)).join(", ")],
      ["Refocused planes", lightfield.planes && lightfield.planes.n],
      ["Plane picked by", lightfield.options && lightfield.options.cost]);
  }
  const dense = rep.sff || lightfield;
  if (dense) {
    rows.push(["Valid fraction", `${fmt(100 * dense.valid_fraction, 1)} %`],
      ["Height min / median / max / µm", ["min", "median", "max"].map((k) => fmt(dense.depth_um[k])).join(" / ")],
      ["Mean confidence", fmt(dense.mean_confidence, 3)],
      ["Median uncertainty (1σ) / µm", dense.median_uncertainty_um == null ? undefined : fmt(dense.median_uncertainty_um, 3)]);
  }
  if (rep.mla_calibration) rows.push(["MLA calibration", rep.mla_calibration.version]);
  if (rep.eff) {
    rows.push(["Edge points", rep.eff.edge_points],
      ["Edge median uncertainty (1σ) / µm", rep.eff.median_uncertainty_um == null ? undefined : fmt(rep.eff.median_uncertainty_um, 3)]);
  }
  if (rep.step_height) rows.push(["Step height / µm", fmt(rep.step_height.step_height_um)]);
  for (const [name, seconds] of Object.entries(rep.timings_s || {})) rows.push([`Time: ${name.replaceAll("_", " ")} / s`, fmt(seconds, 3)]);
  keyValues($("report-table"), rows.filter(([, v]) => v !== undefined && v !== null));
  $("report-json").textContent = JSON.stringify(rep, null, 2);
}

function cells(tr, values) {
  for (const value of values) {
    const td = document.createElement("td");
    td.textContent = `${value}`;
    tr.append(td);
  }
  return tr;
}

// A two-column table, each row findable by its key.
function keyValues(table, rows) {
  table.replaceChildren(...rows.map(([k, v]) => {
    const tr = cells(document.createElement("tr"), [k, v]);
    tr.dataset.key = k;
    return tr;
  }));
}

function showBurst(burst) {
  const { offsets_px: offsets, spread_px: spread, rms_px: rms } = burst.registration;
  const [h, w] = burst.enhanced_shape;
  $("enhanced-about").textContent = `(${w} × ${h} px, ${burst.scale}× ${burst.method})`;
  $("offsets-table").tBodies[0].replaceChildren(...offsets.map((o) => {
    const tr = cells(document.createElement("tr"), [o.frame, fmt(1000 * o.t_s, 1), fmt(o.dx_px, 3), fmt(o.dy_px, 3)]);
    tr.dataset.frame = o.frame;
    return tr;
  }));
  $("offsets-summary").textContent = `spread ${fmt(spread, 3)} px, RMS ${fmt(rms, 3)} px over ${offsets.length} frames`;
  const plot = () => drawOffsets($("offsets-plot"), offsets);
  plot();
  window.addEventListener("resize", plot, { signal: listeners.signal });
}

// A calibration job's grid, from the calibration listing (the service's record, which says what is current).
function showCalibration(jobId, listing) {
  const mine = listing.items.find((c) => c.job === jobId);
  const current = listing.items.find((c) => c.version === listing.current);
  $("calibration-current").textContent = !mine ? "This job's calibration is not in the service's listing."
    : mine.version === listing.current ? `${mine.version} is the current calibration.`
      : `${mine.version} is superseded: the current calibration is ${current ? current.version : "none"}.`;
  $("calibration-current").className = mine && mine.version === listing.current ? "ok" : "muted";
  if (mine) {
    const g = mine.grid;
    const rows = [["Version", mine.version], ["Pitch / px", fmt(g.pitch_px, 3)], ["Rotation / °", fmt(g.rotation_deg, 4)],
      ["Packing", g.packing], ["Lenslets (lit)", `${g.lenslets} (${g.lit})`], ["Residual RMS / px", fmt(g.residual_rms_px, 4)],
      ["Gap / µm", fmt(mine.geometry.gap_um, 1)], ["White frames", mine.white_frames]];
    keyValues($("calibration-table"), rows);
  }
  $("calibrations-list").tBodies[0].replaceChildren(...listing.items.map((c) => {
    const tr = cells(document.createElement("tr"), [c.version, c.job, new Date(c.created_at).toLocaleString(),
      fmt(c.grid.pitch_px, 3), c.grid.lenslets, fmt(c.grid.residual_rms_px, 4),
      c.version === listing.current ? "current" : ""]);
    tr.dataset.version = c.version;
    for (const i of [4, 5]) tr.cells[i].className = "wide";
    if (c.job === jobId) tr.classList.add("this-one");
    return tr;
  }));
}

// Downloads need the key in a header, so each link fetches its file and hands the browser a local copy.
function downloads(jobId, items) {
  $("downloads").replaceChildren(...items.map((r) => {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = r.url;
    a.textContent = r.name;
    a.download = r.name;
    a.addEventListener("click", async (event) => {
      event.preventDefault();
      try {
        const local = document.createElement("a");
        local.href = objectUrl(await getBlob(`jobs/${jobId}/results/${r.name}`, { timeoutMs: 600000 }));
        local.download = r.name;
        local.click();
      } catch (err) {
        report(err);
      }
    });
    const about = document.createElement("span");
    about.className = "muted";
    about.textContent = ` ${bytes(r.size_bytes)} · ${r.description} · sha256 ${r.sha256.slice(0, 12)}…`;
    about.title = r.sha256;
    li.append(a, about);
    return li;
  }));
}
