// New measurement: one form per job kind the API offers, built into the API's own job spec; the API's
// validation messages are shown next to the fields they name.

import { ApiError, getJson, submitJob, upload } from "./api.js";
import { clearFieldErrors, showFieldErrors } from "./app.js";

const $ = (id) => document.getElementById(id);
const form = $("job-form");
let kind = "zsweep";

const field = (name) => form.elements.namedItem(name);
const text = (name) => field(name).value.trim();

function numberIfSet(name) {
  const value = text(name);
  return value === "" ? undefined : Number(value);
}

export async function show() {
  clearFieldErrors(form);
  try {
    const status = await getJson("instrument");
    const select = field("light.channel");
    const channels = Object.keys(status.light || {});
    if (select.options.length !== channels.length) {
      select.replaceChildren(...channels.map((c) => new Option(c, c)));
    }
    const jobs = await getJson("jobs?kind=zsweep&state=succeeded&state=failed&state=cancelled&state=interrupted&limit=50");
    field("job").replaceChildren(...jobs.items.map((j) =>
      new Option(`${j.id} · ${j.state} · ${new Date(j.created_at).toLocaleString()}`, j.id)));
  } catch (err) {
    $("job-error").textContent = err.detail || String(err);
  }
}

function selectKind(next) {
  kind = next;
  for (const tab of document.querySelectorAll(".tabs [data-kind]")) tab.setAttribute("aria-selected", `${tab.dataset.kind === kind}`);
  for (const set of form.querySelectorAll("fieldset[data-for]")) set.hidden = set.dataset.for !== kind;
  clearFieldErrors(form);
}

// "0:102:3" is a range, anything else a list of numbers separated by commas or spaces.
function parseHeights(value) {
  if (value.includes(":")) {
    const [start, stop, step] = value.split(":").map(Number);
    return { start, stop, step };
  }
  return value.split(/[\s,;]+/).filter(Boolean).map(Number);
}

function processing() {
  const out = {};
  for (const name of ["focus_measure", "interpolation"]) if (text(`processing.${name}`)) out[name] = text(`processing.${name}`);
  for (const name of ["window_px", "min_confidence"]) {
    const v = numberIfSet(`processing.${name}`);
    if (v !== undefined) out[name] = v;
  }
  return out;
}

async function buildSpec() {
  const outputs = ["sff", "eff"].filter((o) => field(`outputs.${o}`).checked);
  const spec = { kind, outputs, processing: processing() };
  if (kind === "zsweep") {
    spec.z_um = { start: numberIfSet("z_um.start"), stop: numberIfSet("z_um.stop"), step: numberIfSet("z_um.step") };
    for (const name of ["exposure_us", "gain_db", "settle_s"]) {
      const v = numberIfSet(name);
      if (v !== undefined) spec[name] = v;
    }
    if (text("light.channel")) spec.light = { [text("light.channel")]: numberIfSet("light.pct") ?? 0 };
  } else if (kind === "process") {
    const file = field("file").files[0];
    if (!file) throw new ApiError(422, "file: choose a focus stack", [{ field: "file", message: "choose a focus stack" }]);
    spec.z_um = parseHeights(text("z_um"));
    const px = numberIfSet("px_um");
    if (px !== undefined) spec.px_um = px;
    spec.upload = (await upload(file)).id;
  } else {
    spec.job = text("job");
  }
  return spec;
}

for (const tab of document.querySelectorAll(".tabs [data-kind]")) tab.addEventListener("click", () => selectKind(tab.dataset.kind));

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  clearFieldErrors(form);
  const button = form.querySelector("button[type=submit]");
  button.disabled = true;
  try {
    const job = await submitJob(await buildSpec());
    location.hash = `#/queue/${job.id}`;
  } catch (err) {
    showFieldErrors(form, err, $("job-error"));
  } finally {
    button.disabled = false;
  }
});
