// Sign-in, navigation, the role's controls, the emergency stop and the instrument status every page shares.

import { ApiError, getJson, postJson, setKey, storedKey } from "./api.js";
import * as instrument from "./instrument.js";
import * as measure from "./measure.js";
import * as programs from "./programs.js";
import * as queue from "./queue.js";
import * as results from "./results.js";

const ROLES = ["viewer", "operator", "admin"];
const PAGES = { instrument, new: measure, queue, programs, results };
const STATUS_PERIOD_MS = 1000;
export const ESTOP_REASON = "emergency stop pressed on the dashboard";

const $ = (id) => document.getElementById(id);
let me = null;
let current = null;
let statusTimer = null;

export function role() {
  return me ? me.role : null;
}

// Controls marked data-needs="operator" (or "admin") are disabled for lower roles; the service enforces the
// same rule, this only spares the operator a refusal.
export function applyRole(root = document) {
  const level = me ? ROLES.indexOf(me.role) : -1;
  for (const el of root.querySelectorAll("[data-needs]")) {
    const allowed = level >= ROLES.indexOf(el.dataset.needs);
    el.disabled = !allowed;
    if (!allowed) el.title = `needs the ${el.dataset.needs} role`;
  }
}

export function notify(text, kind = "") {
  const box = $("message");
  box.textContent = text;
  box.className = `banner ${kind}`;
  box.hidden = !text;
}

export function report(err) {
  notify(err instanceof ApiError ? err.detail : String(err), "error");
}

// Put each of the API's field errors next to its field: the shown element with data-field equal to the field
// or, failing that, to its nearest parent (`light.A` -> `light`); what finds no place goes to `fallback`.
export function showFieldErrors(root, err, fallback) {
  clearFieldErrors(root);
  const shown = (el) => !el.closest("[hidden]");
  const find = (selector, field) => {
    for (let parts = field.split("."); parts.length; parts.pop()) {
      const hit = [...root.querySelectorAll(selector(parts.join(".")))].find(shown);
      if (hit) return hit;
    }
    return null;
  };
  const unplaced = [];
  for (const e of err.errors || []) {
    const slot = find((f) => `.field-error[data-field="${CSS.escape(f)}"]`, e.field);
    const input = find((f) => `[name="${CSS.escape(f)}"]`, e.field);
    if (input) input.classList.add("invalid");
    if (slot) slot.textContent = (slot.textContent ? `${slot.textContent}; ` : "") + e.message;
    else unplaced.push(`${e.field}: ${e.message}`);
  }
  if (fallback) fallback.textContent = (err.errors || []).length ? unplaced.join("; ") : err.detail || String(err);
}

export function clearFieldErrors(form) {
  for (const slot of form.querySelectorAll(".field-error")) slot.textContent = "";
  for (const input of form.querySelectorAll(".invalid")) input.classList.remove("invalid");
}

async function signIn(key) {
  setKey(key);
  try {
    me = await getJson("keys/me");
  } catch (err) {
    setKey("");
    me = null;
    throw err;
  }
  $("who").innerHTML = "";
  $("who").append(`key ${me.id}${me.label ? ` (${me.label})` : ""} · ${me.role}`);
  const out = document.createElement("button");
  out.type = "button";
  out.id = "signout";
  out.textContent = "Sign out";
  out.addEventListener("click", signOut);
  $("who").append(out);
  $("nav").hidden = false;
  applyRole();
  pollStatus();
}

function signOut() {
  setKey("");
  me = null;
  clearTimeout(statusTimer);
  $("who").textContent = "";
  $("nav").hidden = true;
  applyRole();
  location.hash = "#/signin";
  route();
}

async function pollStatus() {
  clearTimeout(statusTimer);
  if (!me) return;
  try {
    const status = await getJson("instrument", { timeoutMs: 10000 });
    $("stop-banner").hidden = !status.emergency_stopped;
    $("stop-reason").textContent = status.emergency_stopped
      ? `Software stop latched: ${status.emergency_reason || "no reason given"}. Hardware jobs wait until it is released.`
      : "";
    if (current && current.onStatus) current.onStatus(status);
  } catch (err) {
    if (err.status === 401) { signOut(); notify(err.detail, "error"); return; }
    notify(`Instrument status: ${err.detail}`, "error");
  }
  statusTimer = setTimeout(pollStatus, STATUS_PERIOD_MS);
}

export function refreshStatus() {
  pollStatus();
}

async function emergencyStop() {
  try {
    await postJson("instrument/stop", { reason: ESTOP_REASON }, { timeoutMs: 5000 });
    notify("Software stop pressed: stage stopped, light off, the running job is aborted.", "error");
  } catch (err) {
    report(err);
  }
  pollStatus();
}

async function releaseStop() {
  try {
    await postJson("instrument/reset", {});
    notify("Software stop released.");
  } catch (err) {
    report(err);
  }
  pollStatus();
}

function route() {
  const [name, ...params] = location.hash.replace(/^#\/?/, "").split("/");
  const page = me ? (PAGES[name] ? name : "instrument") : "signin";
  if (current && current.hide) current.hide();
  for (const section of document.querySelectorAll("main > section")) section.hidden = section.id !== `page-${page}`;
  for (const link of document.querySelectorAll("#nav a")) link.classList.toggle("active", link.hash === `#/${page}`);
  current = PAGES[page] || null;
  if (current) current.show(params);
  if (page === "signin") $("signin-key").focus();
}

$("signin-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  $("signin-error").textContent = "";
  try {
    await signIn($("signin-key").value.trim());
    $("signin-key").value = "";
    notify("");
    if (!location.hash || location.hash === "#/signin") location.hash = "#/instrument";
    else route();
  } catch (err) {
    $("signin-error").textContent = err.detail || String(err);
  }
});
$("estop").addEventListener("click", emergencyStop);
$("stop-reset").addEventListener("click", releaseStop);
window.addEventListener("hashchange", route);

applyRole();
if (storedKey()) {
  signIn(storedKey()).then(route, () => route());
} else {
  route();
}
