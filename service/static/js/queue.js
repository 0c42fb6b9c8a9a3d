// The queue: running and queued jobs with progress bars driven by their Server-Sent Events, cancel, and the
// history of finished jobs with filters and pages.

import { followJob, getJson, postJson } from "./api.js";
import { applyRole, report } from "./app.js";

const $ = (id) => document.getElementById(id);
const FINAL = new Set(["succeeded", "failed", "cancelled", "interrupted"]);
const REFRESH_MS = 2000;
const LINGER_MS = 15000; // a job that just finished stays in the upper table a while, with its outcome
const PAGE = 10;
const followers = new Map(); // job id -> {abort}
const finishedAt = new Map(); // job id -> time it finished while shown
let visible = false;
let timer = null;
let offset = 0;
let highlight = null;

export async function show(params) {
  visible = true;
  highlight = params[0] || null;
  offset = 0;
  if (highlight) {
    // The job just submitted is shown and followed from the start, even if it is over before the next refresh.
    try {
      const job = await getJson(`jobs/${highlight}`);
      if (!$("active-jobs").querySelector(`tr[data-job="${job.id}"]`)) $("active-jobs").append(activeRow(job));
      follow(job);
    } catch (err) {
      report(err);
    }
  }
  refresh();
}

export function hide() {
  visible = false;
  clearTimeout(timer);
  for (const f of followers.values()) f.abort();
  followers.clear();
}

function percent(fraction) {
  return `${Math.round(100 * fraction)} %`;
}

function cell(content, className) {
  const td = document.createElement("td");
  if (className) td.className = className;
  td.append(content);
  return td;
}

function resultLink(job) {
  const a = document.createElement("a");
  a.href = `#/results/${job.id}`;
  a.textContent = job.id;
  return a;
}

// A program run names its program and the part: "program step-check v2 · 4711".
function kindText(job) {
  return job.program ? `${job.kind} ${job.program.name} v${job.program.version} · ${job.program.serial}` : job.kind;
}

function activeRow(job) {
  const tr = document.createElement("tr");
  tr.dataset.job = job.id;
  if (job.id === highlight) tr.className = "highlight";
  const bar = document.createElement("progress");
  bar.max = 1;
  const label = document.createElement("span");
  label.className = "pct";
  const progress = document.createElement("div");
  progress.className = "progress";
  progress.append(bar, label);
  const cancel = document.createElement("button");
  cancel.type = "button";
  cancel.className = "cancel";
  cancel.textContent = "Cancel";
  cancel.dataset.needs = "operator";
  cancel.addEventListener("click", () => postJson(`jobs/${job.id}/cancel`, null).then(refresh, report));
  tr.append(cell(resultLink(job)), cell(kindText(job), "wide"), cell(job.state, "state"), cell(progress), cell(cancel));
  update(tr, job.state, job.progress, job.error);
  return tr;
}

function update(tr, state, progress, message) {
  const stateCell = tr.querySelector(".state");
  stateCell.textContent = message && FINAL.has(state) && state !== "succeeded" ? `${state}: ${message}` : state;
  stateCell.className = `state state-${state}`;
  tr.querySelector("progress").value = progress.fraction;
  tr.querySelector(".pct").textContent = `${percent(progress.fraction)} ${progress.phase.replaceAll("_", " ")}` +
    (progress.total ? ` ${progress.done}/${progress.total}` : "") +
    (progress.eta_s != null && !FINAL.has(state) ? `, about ${Math.round(progress.eta_s)} s left` : "");
  const cancel = tr.querySelector(".cancel");
  if (FINAL.has(state)) {
    cancel.remove();
    const open = document.createElement("a");
    open.href = `#/results/${tr.dataset.job}`;
    open.textContent = state === "succeeded" ? "Open result" : "Details";
    if (!tr.lastChild.querySelector("a")) tr.lastChild.append(open);
  }
}

// Browsers allow few connections per server, so only the jobs that move are followed: the running ones and the
// one just submitted; queued ones are seen to start by the periodic refresh.
function follow(job) {
  if (FINAL.has(job.state)) finishedAt.set(job.id, Date.now());
  if (followers.has(job.id) || FINAL.has(job.state)) return;
  const follower = followJob(job.id, (event) => {
    const tr = $("active-jobs").querySelector(`tr[data-job="${job.id}"]`);
    if (tr) update(tr, event.state, event.progress, event.message);
    if (FINAL.has(event.state)) finishedAt.set(job.id, Date.now());
  });
  followers.set(job.id, follower);
  follower.done.catch((err) => { if (err.name !== "AbortError") report(err); })
    .finally(() => { followers.delete(job.id); if (visible) refresh(); });
}

async function refresh() {
  clearTimeout(timer);
  if (!visible) return;
  try {
    const active = await getJson("jobs?state=running&state=queued&limit=200");
    const body = $("active-jobs");
    const keep = new Set([...active.items.map((j) => j.id), ...followers.keys()]);
    for (const [id, at] of finishedAt) {
      if (Date.now() - at < LINGER_MS) keep.add(id); else finishedAt.delete(id);
    }
    for (const tr of [...body.rows]) if (!keep.has(tr.dataset.job)) tr.remove();
    // Oldest first: the job on the hardware on top, then the queue in the order it will run.
    for (const job of [...active.items].reverse()) {
      if (!body.querySelector(`tr[data-job="${job.id}"]`)) body.append(activeRow(job));
      if (job.state === "running" || job.id === highlight) follow(job);
    }
    applyRole(body);
    $("active-empty").hidden = body.rows.length > 0;
    await history();
  } catch (err) {
    report(err);
  }
  timer = setTimeout(refresh, REFRESH_MS);
}

async function history() {
  const filter = $("history-filter");
  const state = filter.elements.state.value;
  const kind = filter.elements.kind.value;
  const states = state ? [state] : [...FINAL];
  const query = new URLSearchParams(states.map((s) => ["state", s]));
  if (kind) query.set("kind", kind);
  query.set("limit", PAGE);
  query.set("offset", offset);
  const page = await getJson(`jobs?${query}`);
  $("history-jobs").replaceChildren(...page.items.map((job) => {
    const tr = document.createElement("tr");
    tr.dataset.job = job.id;
    const when = job.finished_at ? new Date(job.finished_at).toLocaleString() : "";
    const open = document.createElement("a");
    open.href = `#/results/${job.id}`;
    open.textContent = job.state === "succeeded" ? "Open result" : "Details";
    tr.append(cell(resultLink(job)), cell(kindText(job), "wide"), cell(job.state, `state state-${job.state}`),
      cell(when, "wide"), cell(job.error || "", "reason"), cell(open));
    return tr;
  }));
  $("history-page").textContent = page.total ? `${offset + 1}–${offset + page.items.length} of ${page.total}` : "no jobs";
  $("history-prev").disabled = offset === 0;
  $("history-next").disabled = !page.next;
}

$("history-filter").addEventListener("change", () => { offset = 0; refresh(); });
$("history-prev").addEventListener("click", () => { offset = Math.max(0, offset - PAGE); refresh(); });
$("history-next").addEventListener("click", () => { offset += PAGE; refresh(); });
