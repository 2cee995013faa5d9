// A comparison's page: its experiments' progress from /api/v1/events, and Tables II and III
// and the table across seeds fetched again from the API whenever one of them finishes; the
// delete button.

import { deleteButton } from "./remove.js";

const root = document.querySelector("#comparison");
const id = root.dataset.id;
const members = new Set(root.dataset.experiments.split(",").filter((s) => s !== ""));
const live = document.querySelector("#live");

function cell(experiment, field) {
  return document.querySelector(`#experiment-${experiment} [data-field="${field}"]`);
}

// Mean ± sd; "–" where no step was measured (null).
function fmt(value) {
  if (value == null) return "–";
  return `${value.mean.toFixed(1)} ± ${value.std.toFixed(1)}`;
}

// A figure over seeds: mean ± sd (median).
function fmtSeeds(value) {
  if (value == null) return "–";
  return `${value.mean.toFixed(1)} ± ${value.std.toFixed(1)} (${value.median.toFixed(1)})`;
}

function ratio(value) {
  return value == null ? "–" : `${value.toFixed(2)}×`;
}

function lostRate(row) {
  return row.steps ? row.lost_steps / row.steps : 0;
}

function label(row) {
  if (row.agent === "abs") return `ABS (${row.fusion} fusion)`;
  if (row.agent === "irl") return row.task === "combined" ? "composite IRL" : "IRL";
  if (row.agent === "bc") return "BC";
  return row.agent;
}

function appendRow(body, values) {
  const tr = document.createElement("tr");
  for (const value of values) {
    const td = document.createElement("td");
    td.textContent = value;
    tr.append(td);
  }
  body.append(tr);
}

function renderTable(target, rows) {
  target.replaceChildren();
  if (!rows.length) {
    const p = document.createElement("p");
    p.textContent = "Waiting for evaluations…";
    target.append(p);
    return;
  }
  const table = document.createElement("table");
  table.innerHTML = "<thead><tr><th>task</th><th>agent</th><th>distance error (px)</th><th>radius error (px²)</th><th>lost steps</th></tr></thead>";
  const body = document.createElement("tbody");
  for (const row of rows) {
    appendRow(body, [
      row.task, label(row),
      fmt(row.distance_error) + (row.significant_distance ? " *" : ""),
      fmt(row.radius_error) + (row.significant_radius ? " *" : ""),
      `${(lostRate(row) * 100).toFixed(2)}% (${row.lost_steps})` + (row.significant_lost ? " *" : ""),
    ]);
  }
  table.append(body);
  target.append(table);
}

// Mean ± sd (median) over seeds of each seed's mean error, and per seed the ratios to the
// demonstrator (distance / radius) and the share of lost steps, † where it is over 1%.
function renderAcross(target, rows) {
  target.replaceChildren();
  const seeds = rows.length ? rows[0].per_seed.map((s) => s.seed) : [];
  if (seeds.length < 2) {
    const p = document.createElement("p");
    p.textContent = seeds.length ? "One seed: see the tables above." : "Waiting for evaluations…";
    target.append(p);
    return;
  }
  const table = document.createElement("table");
  const head = ["task", "agent", "distance error (px)", "radius error (px²)", "all in view", "lost on > 1%", ...seeds.map((s) => `seed ${s}`)];
  const headRow = document.createElement("tr");
  for (const name of head) {
    const th = document.createElement("th");
    th.textContent = name;
    headRow.append(th);
  }
  const thead = document.createElement("thead");
  thead.append(headRow);
  table.append(thead);
  const body = document.createElement("tbody");
  for (const row of rows) {
    const inView = row.in_view_rate == null ? "–" : `${(row.in_view_rate.mean * 100).toFixed(1)}%`;
    const values = [row.task, label(row), fmtSeeds(row.distance_error), fmtSeeds(row.radius_error), inView, `${row.marked_seeds.length} of ${row.per_seed.length}`];
    for (const seed of seeds) {
      const figures = row.per_seed.find((s) => s.seed === seed);
      values.push(figures ? `${ratio(figures.distance_ratio)} / ${ratio(figures.radius_ratio)}, ${(figures.lost_rate * 100).toFixed(2)}%${figures.marked ? " †" : ""}` : "–");
    }
    appendRow(body, values);
  }
  table.append(body);
  target.append(table);
}

async function refreshTables() {
  const response = await fetch(`/api/v1/comparisons/${id}`);
  if (!response.ok) return;
  const comparison = await response.json();
  document.querySelector("#comparison-status").textContent = comparison.status;
  renderTable(document.querySelector("#table2"), comparison.table2);
  renderTable(document.querySelector("#table3"), comparison.table3);
  renderAcross(document.querySelector("#across"), comparison.across_seeds ?? []);
  for (const img of document.querySelectorAll("img.chart")) {
    img.src = `${img.dataset.src}?v=${Date.now()}`;
  }
}

function apply(event) {
  const message = JSON.parse(event.data);
  const data = message.data ?? {};
  if (message.kind === "evaluated" && data.comparison === Number(id)) {
    refreshTables();
    return;
  }
  const experiment = message.experiment;
  if (!experiment || !members.has(experiment)) return;
  switch (message.kind) {
    case "running":
    case "failed":
    case "cancelled":
      cell(experiment, "status").textContent = message.kind;
      cell(experiment, "status").className = message.kind;
      break;
    case "succeeded":
      cell(experiment, "status").textContent = "succeeded";
      cell(experiment, "status").className = "succeeded";
      refreshTables();
      break;
    case "iteration":
      cell(experiment, "iteration").textContent = `${data.index} / ${data.iterations}`;
      cell(experiment, "t").textContent = Number(data.t).toFixed(3);
      if (data.convergence?.iterations) {
        cell(experiment, "in-view").textContent = `${data.convergence.in_view} / ${data.convergence.iterations}`;
        cell(experiment, "collapses").textContent = `${data.convergence.collapses}`;
      }
      break;
  }
}

const source = new EventSource("/api/v1/events");
for (const kind of ["running", "iteration", "evaluated", "succeeded", "failed", "cancelled"]) {
  source.addEventListener(kind, apply);
}
source.addEventListener("open", () => { live.textContent = "live"; live.className = "on"; refreshTables(); });
source.addEventListener("error", () => { live.textContent = "reconnecting…"; live.className = "off"; });

deleteButton(`/api/v1/comparisons/${id}`, `comparison ${id} and its experiments`);
