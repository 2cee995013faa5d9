// The demonstrations page: upload by file picker or drag-and-drop, the API's validation errors
// shown as they come (they name the episode and step at fault), the list refreshed in place.

const form = document.querySelector("#upload");
const errors = document.querySelector("#upload-errors");
const done = document.querySelector("#upload-done");
const drop = document.querySelector("#drop");
const table = document.querySelector("#demonstrations tbody");

const TYPES = { json: "application/json", csv: "text/csv", npz: "application/octet-stream" };

function fmt(summary, unit) {
  return summary ? `${summary.mean.toFixed(1)} ± ${summary.std.toFixed(1)} ${unit}` : "–";
}

function addRow(set) {
  if (document.getElementById(`demonstration-${set.id}`)) return;
  const empty = table.querySelector(".empty");
  if (empty) empty.remove();
  const tr = document.createElement("tr");
  tr.id = `demonstration-${set.id}`;
  const s = set.statistics;
  const values = [set.id, set.name, set.task, set.source, set.episodes, set.steps,
    fmt(s.distance_error, "px"), fmt(s.radius_error, "px²"),
    s.in_view_rate == null ? "–" : `${(s.in_view_rate * 100).toFixed(1)}%`];
  for (const value of values) {
    const td = document.createElement("td");
    td.textContent = value;
    tr.append(td);
  }
  const td = document.createElement("td");
  const link = document.createElement("a");
  link.href = `/demonstrations/${set.id}/replay`;
  link.textContent = "replay";
  td.append(link);
  tr.append(td);
  const downloads = document.createElement("td");
  downloads.className = "downloads";
  ["json", "csv", "npz", "imitation", "minari"].forEach((format, index) => {
    if (index) downloads.append(" · ");
    const a = document.createElement("a");
    a.href = `/api/v1/demonstrations/${set.id}/episodes?format=${format}`;
    a.download = "";
    a.textContent = format;
    downloads.append(a);
  });
  tr.append(downloads);
  table.append(tr);
}

async function upload(file) {
  errors.hidden = true;
  done.textContent = "";
  const extension = file.name.split(".").pop().toLowerCase();
  const type = TYPES[extension];
  if (!type) {
    errors.textContent = `${file.name}: choose a .json, .csv or .npz file`;
    errors.hidden = false;
    return;
  }
  const params = new URLSearchParams();
  const task = form.elements.task.value;
  if (task) params.set("task", task);
  const name = form.elements.name.value.trim() || file.name.replace(/\.[^.]*$/, "");
  params.set("name", name);
  const headers = { "Content-Type": type };
  const token = form.elements.token.value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  const response = await fetch(`/api/v1/demonstrations?${params}`, { method: "POST", headers, body: file });
  const answer = await response.json();
  if (!response.ok) {
    errors.textContent = `${file.name}: ${answer.detail}`;
    errors.hidden = false;
    errors.focus();
    return;
  }
  addRow(answer);
  done.textContent = response.status === 201
    ? `Stored ${answer.name}: ${answer.episodes} episodes, ${answer.steps} steps (id ${answer.id}).`
    : `Already stored as id ${answer.id}.`;
}

form.addEventListener("submit", (event) => {
  event.preventDefault();
  const file = form.elements.file.files[0];
  if (file) upload(file);
});
drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (event) => {
  event.preventDefault();
  drop.classList.remove("over");
  const file = event.dataTransfer.files[0];
  if (file) upload(file);
});
