// A program run's outcome: the characteristics table with its OK / NOK / not-evaluable colouring, the overall
// verdict, and the line that names the program version and the part measured. The job resource carries it all
// (`program`, `verdict`, `characteristics`); the results page and the programs page show it.

const $ = (id) => document.getElementById(id);

export const VERDICT_TEXT = { ok: "OK", nok: "NOK", not_evaluable: "not evaluable" };
const UNITS = { um: "µm" };

export function unitText(unit) {
  return UNITS[unit] || unit;
}

// Six significant digits, as the CLI's table (%g): enough for a µm value to a nanometre.
export function number(value) {
  return value === null || value === undefined ? "—" : `${+value.toPrecision(6)}`;
}

export function verdictBadge(verdict) {
  const span = document.createElement("span");
  span.className = `verdict-cell verdict-${verdict || "none"}`;
  span.textContent = verdict ? VERDICT_TEXT[verdict] : "—";
  return span;
}

// "Part bp-7702 · serial 4711 · order A-1020 · operator kim" for a job that measured a part, else "".
export function partLine(job) {
  const ref = job.program;
  if (!ref) return "";
  const facts = [ref.part_id ? `Part ${ref.part_id}` : "", `serial ${ref.serial}`,
    ...Object.entries(ref.context || {}).map(([k, v]) => `${k} ${v}`)].filter(Boolean);
  return facts.join(" · ");
}

// A table row of one cell per value (text or nodes), with an optional class.
export function tableRow(values, className) {
  const tr = document.createElement("tr");
  if (className) tr.className = className;
  for (const value of values) {
    const td = document.createElement("td");
    td.append(value);
    tr.append(td);
  }
  return tr;
}

export function showCharacteristics(job) {
  const ref = job.program;
  const verdict = $("res-verdict");
  verdict.textContent = job.verdict ? VERDICT_TEXT[job.verdict] : job.state === "succeeded" ? "no verdict" : "not judged";
  verdict.className = `verdict verdict-${job.verdict || "none"}`;
  verdict.dataset.verdict = job.verdict || "";
  const about = $("res-program-about");
  about.replaceChildren();
  if (ref) {
    const link = document.createElement("a");
    link.href = `#/programs/${ref.name}/${ref.version}`;
    link.textContent = `${ref.name} v${ref.version}`;
    about.append("Program ", link, ` · sha256 ${ref.sha256.slice(0, 12)}`);
    about.title = ref.sha256;
  }
  const rows = [];
  for (const c of job.characteristics) {
    const tr = tableRow([c.name, number(c.value), unitText(c.unit), number(c.uncertainty), number(c.nominal),
      number(c.lower), number(c.upper), verdictBadge(c.verdict)], `verdict-${c.verdict || "none"}`);
    tr.dataset.name = c.name;
    tr.dataset.verdict = c.verdict || "";
    rows.push(tr);
    // Why a value is missing (too few valid points, an undefined parameter): never a silent blank.
    if (c.reason) {
      const why = tableRow([`${c.value === null ? "Not evaluable" : "Note"}: ${c.reason}`], `reason verdict-${c.verdict || "none"}`);
      why.cells[0].colSpan = 8;
      why.dataset.reasonFor = c.name;
      rows.push(why);
    }
  }
  $("characteristics").tBodies[0].replaceChildren(...rows);
  $("res-program").hidden = false;
}
