// An experiment's page: iterations appended as they are recorded (SSE), the charts redrawn by
// the server on each one, the status and kernel (and a job waiting for a worker on it) kept
// current, and the cancel and delete buttons.

import { deleteButton } from "./remove.js";

const root = document.querySelector("#experiment");
const id = root.dataset.id;
const rows = document.querySelector("#iterations tbody");
const live = document.querySelector("#live");
const status = document.querySelector("#status");

function refreshCharts(version) {
  for (const img of document.querySelectorAll("img.chart")) {
    img.src = `${img.dataset.src}?v=${version}`;
  }
}

function setStatus(text) {
  status.textContent = text;
  status.className = text;
  const cancel = document.querySelector("#cancel");
  if (cancel && !["pending", "running"].includes(text)) cancel.disabled = true;
  const remove = document.querySelector("#delete");
  if (remove && !["pending", "running"].includes(text) && root.dataset.comparison === "") remove.disabled = false;
}

async function refreshPolicy() {
  const response = await fetch(`/api/v1/experiments/${id}`);
  if (!response.ok) return;
  const experiment = await response.json();
  setStatus(experiment.status);
  document.querySelector("#reason").textContent = experiment.reason ?? "";
  if (experiment.kernel) document.querySelector("#kernel").textContent = experiment.kernel;
  document.querySelector("#waiting").textContent = experiment.waiting ?? "";
  if (experiment.policy) {
    const link = document.querySelector("#policy");
    link.href = experiment.policy.url;
    link.textContent = `policy of iteration ${experiment.policy.iteration} (safetensors)`;
    link.hidden = false;
  }
  const summary = experiment.evaluation?.summary;
  if (summary) {
    // Errors over the in-view steps (null where no step had every UGV in view).
    const fmt = (value, unit) => value == null ? "–" : `${value.mean.toFixed(1)} ± ${value.std.toFixed(1)} ${unit}`;
    document.querySelector("#evaluation").textContent =
      `distance error ${fmt(summary.distance_error, "px")}, ` +
      `radius error ${fmt(summary.radius_error, "px²")} (over the steps with every UGV in view); ` +
      `all UGVs in view ${(summary.in_view_rate * 100).toFixed(1)}% of steps, ` +
      `${summary.lost_steps} of ${summary.steps} steps lost`;
  }
}

function addIteration(data) {
  if (document.getElementById(`iteration-${data.index}`)) return;
  const empty = rows.querySelector(".empty");
  if (empty) empty.remove();
  const tr = document.createElement("tr");
  tr.id = `iteration-${data.index}`;
  const inView = data.in_view == null ? "–" : (data.in_view ? "yes" : "lost");
  const distance = data.distance == null ? "–" : Number(data.distance).toFixed(4);
  for (const value of [data.index, Number(data.t).toFixed(4), distance, inView, Number(data.seconds).toFixed(2), Number(data.mean_return).toFixed(3)]) {
    const td = document.createElement("td");
    td.textContent = value;
    tr.append(td);
  }
  rows.append(tr);
  if (data.convergence) document.querySelector("#convergence").textContent = convergenceText(data.convergence);
}

// The convergence figures in words, as the server first writes them.
function convergenceText(c) {
  if (!c || !c.iterations) return "no iteration learned yet";
  const num = (v) => v == null ? "–" : Number(v).toFixed(3);
  const ratio = c.distance_ratio == null ? "–" : Number(c.distance_ratio).toFixed(2);
  return `${c.in_view} of ${c.iterations} iterations kept the UGVs in view (${Math.round(c.in_view_share * 100)}%); ` +
    `${c.collapses} collapse(s) (an iteration that lost them after one that kept them); ` +
    `the learner was paid a positive reward for the lost state on ${c.lost_rewarded} and more than for the worst state in view on ${c.losing_paid}; ` +
    `t best ${num(c.t_best)}, final ${num(c.t_final)}; distance to μ_E best ${num(c.distance_best)}, final ${num(c.distance_final)} (${ratio}× the best)`;
}

const source = new EventSource(`/api/v1/experiments/${id}/events`);
source.addEventListener("iteration", (event) => {
  addIteration(JSON.parse(event.data).data);
  refreshCharts(event.lastEventId);
});
for (const kind of ["running", "failed", "cancelled"]) {
  source.addEventListener(kind, () => setStatus(kind));
}
for (const kind of ["selected", "evaluated", "succeeded", "failed"]) {
  source.addEventListener(kind, (event) => { refreshPolicy(); refreshCharts(event.lastEventId); });
}
// A job waiting for a worker on the experiment's kernel sends no event: look again now and then
// while the experiment is under way.
setInterval(() => {
  if (["pending", "running"].includes(status.textContent)) refreshPolicy();
}, 5000);
source.addEventListener("open", () => { live.textContent = "live"; live.className = "on"; });
source.addEventListener("error", () => { live.textContent = "reconnecting…"; live.className = "off"; });

document.querySelector("#cancel")?.addEventListener("click", async () => {
  const headers = { "Content-Type": "application/json" };
  const token = document.querySelector("#token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  const response = await fetch(`/api/v1/experiments/${id}/cancel`, { method: "POST", headers, body: "{}" });
  const answer = await response.json();
  if (response.ok) setStatus(answer.status);
  else document.querySelector("#reason").textContent = `${answer.title}: ${answer.detail}`;
});

deleteButton(`/api/v1/experiments/${id}`, `experiment ${id}`);
