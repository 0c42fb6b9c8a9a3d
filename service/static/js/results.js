// A job's results: the height map (cursor readout, line profile and step height), the all-in-focus image, the
// point cloud in 3D, the report's numbers and the downloads.

import { getBlob, getBuffer, getJson } from "./api.js";
import { report } from "./app.js";
import { CloudView } from "./cloud.js";
import { DepthView } from "./depthview.js";
import { readFloatTiff, readPly } from "./formats.js";
import { fmt } from "./plot.js";

const $ = (id) => document.getElementById(id);
let view = null;
let cloud = null;
let urls = [];
let generation = 0; // a show() overtaken by the next one (the operator opened another job) stops drawing

export function hide() {
  for (const shown of [view, cloud]) if (shown) shown.destroy();
  view = null;
  cloud = null;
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
  for (const id of ["report-table", "downloads"]) $(id).replaceChildren();
  $("report-json").textContent = "";
  $("aif-image").removeAttribute("src");
  $("step-readout").textContent = "";
  $("cursor-readout").textContent = "Point at the map to read the height; drag to draw a profile line.";
  for (const canvas of page.querySelectorAll("canvas")) canvas.getContext("2d").reset();
  for (const card of page.querySelectorAll("[data-result]")) card.hidden = true;
  try {
    const job = await getJson(`jobs/${jobId}`);
    if (!current()) return;
    $("res-status").textContent = `${job.kind} · ${job.state}` + (job.error ? `: ${job.error}` : "") +
      (job.finished_at ? ` · finished ${new Date(job.finished_at).toLocaleString()}` : "");
    $("res-status").className = `state-${job.state}`;
    const listing = await getJson(`jobs/${jobId}/results`);
    if (!current()) return;
    downloads(jobId, listing.items);
    const names = new Set(listing.items.map((r) => r.name));
    for (const card of page.querySelectorAll("[data-result]")) {
      card.hidden = card.dataset.result ? !names.has(card.dataset.result) : !names.size;
    }
    const rep = names.has("report.json") ? await getJson(`jobs/${jobId}/results/report.json`) : null;
    if (!current()) return;
    if (rep) showReport(rep);
    const pxUm = rep ? rep.px_um : (await getJson("instrument")).px_um;
    if (names.has("depth.tiff")) {
      const depth = readFloatTiff(await getBuffer(`jobs/${jobId}/results/depth.tiff`));
      if (!current()) return;
      view = new DepthView(page, depth, pxUm);
    }
    if (names.has("all_in_focus.png")) {
      const image = await getBlob(`jobs/${jobId}/results/all_in_focus.png`);
      if (!current()) return;
      $("aif-image").src = objectUrl(image);
    }
    if (names.has("points.ply") && view) {
      const points = readPly(await getBuffer(`jobs/${jobId}/results/points.ply`));
      if (!current()) return;
      cloud = new CloudView($("cloud-canvas"), points, view);
      $("cloud-zscale").onchange = (e) => cloud.setZScale(Number(e.target.value));
    }
    page.dataset.ready = "true";
  } catch (err) {
    if (!current()) return;
    report(err);
    page.dataset.ready = "error";
  }
}

function showReport(rep) {
  const rows = [
    ["Slices", rep.slices],
    ["Z range / µm", rep.z_range_um && rep.z_range_um.map((z) => fmt(z)).join(" … ")],
    ["Pixel size / µm", fmt(rep.px_um, 3)],
  ];
  if (rep.sff) {
    rows.push(["Valid fraction", `${fmt(100 * rep.sff.valid_fraction, 1)} %`],
      ["Height min / median / max / µm", ["min", "median", "max"].map((k) => fmt(rep.sff.depth_um[k])).join(" / ")],
      ["Mean confidence", fmt(rep.sff.mean_confidence, 3)]);
  }
  if (rep.eff) rows.push(["Edge points", rep.eff.edge_points]);
  if (rep.step_height) rows.push(["Step height / µm", fmt(rep.step_height.step_height_um)]);
  for (const [name, seconds] of Object.entries(rep.timings_s || {})) rows.push([`Time: ${name.replaceAll("_", " ")} / s`, fmt(seconds, 3)]);
  $("report-table").replaceChildren(...rows.filter(([, v]) => v !== undefined && v !== null).map(([k, v]) => {
    const tr = document.createElement("tr");
    tr.dataset.key = k;
    for (const text of [k, `${v}`]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    return tr;
  }));
  $("report-json").textContent = JSON.stringify(rep, null, 2);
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
