// The overview's live updates: one EventSource on /api/v1/events, rows updated in place.
// No framework; the page works without this script, only without live updates.

const table = document.querySelector("#experiments tbody");
const live = document.querySelector("#live");

function cell(row, name) {
  return row.querySelector(`[data-field="${name}"]`);
}

function rowFor(id, data) {
  let row = document.getElementById(`experiment-${id}`);
  // A page filtered by a tag lists only tagged experiments: a new one has no tags yet.
  if (row || !data || table.closest("table").dataset.tag) return row;
  const empty = document.querySelector("#experiments .empty");
  if (empty) empty.remove();
  row = document.createElement("tr");
  row.id = `experiment-${id}`;
  const fields = [
    ["id", id], ["name", data.name ?? ""], ["method", data.method ?? ""],
    ["task", data.task ?? ""], ["status", "pending"],
    ["iteration", `0 / ${data.iterations ?? 0}`], ["t", "–"], ["eta", "–"], ["tags", ""],
  ];
  for (const [name, value] of fields) {
    const td = document.createElement("td");
    td.dataset.field = name;
    if (name === "id") {
      const link = document.createElement("a");
      link.href = `/experiments/${id}`;
      link.textContent = value;
      td.append(link);
    } else {
      td.textContent = value;
    }
    row.append(td);
  }
  table.prepend(row);
  return row;
}

function setStatus(row, status) {
  const td = cell(row, "status");
  td.textContent = status;
  td.className = status;
}

function apply(event) {
  const message = JSON.parse(event.data);
  const id = message.experiment;
  if (!id) return;
  const data = message.data ?? {};
  const row = rowFor(id, message.kind === "created" ? data : null);
  if (!row) return;
  switch (message.kind) {
    case "running":
      setStatus(row, message.kind);
      break;
    case "succeeded":
    case "failed":
    case "cancelled":
      setStatus(row, message.kind);
      cell(row, "eta").textContent = "–";
      break;
    case "iteration": {
      const planned = data.iterations ?? "";
      cell(row, "iteration").textContent = `${data.index} / ${planned}`;
      cell(row, "t").textContent = Number(data.t).toFixed(3);
      // The iterations left at this one's pace (the loop may stop earlier, once t ≤ ε).
      const left = Math.max(0, (data.iterations ?? 0) - data.index);
      cell(row, "eta").textContent = `${Math.round(left * Number(data.seconds))} s`;
      break;
    }
  }
}

const source = new EventSource("/api/v1/events");
for (const kind of ["created", "running", "iteration", "selected", "evaluated", "succeeded", "failed", "cancelled"]) {
  source.addEventListener(kind, apply);
}
source.addEventListener("open", () => { live.textContent = "live"; live.className = "on"; });
source.addEventListener("error", () => { live.textContent = "reconnecting…"; live.className = "off"; });
