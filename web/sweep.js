// The sweep page: sort the grouped table by any column, cancel, re-run or delete the sweep;
// and the sweep launch form. Every request sends the API token given on the page.

function headers(token) {
  const out = { "Content-Type": "application/json" };
  if (token) out.Authorization = `Bearer ${token}`;
  return out;
}

async function problemText(response) {
  const problem = await response.json().catch(() => ({ title: response.statusText, detail: "" }));
  return `${problem.title}: ${problem.detail}`;
}

function sortable(table) {
  const heads = [...table.querySelectorAll("thead th")];
  heads.forEach((th, column) => {
    const kind = th.dataset.sort;
    if (!kind) return;
    th.classList.add("sort");
    th.addEventListener("click", () => {
      const ascending = th.dataset.order !== "ascending";
      heads.forEach((other) => delete other.dataset.order);
      th.dataset.order = ascending ? "ascending" : "descending";
      const body = table.tBodies[0];
      const rows = [...body.rows].filter((row) => row.classList.contains("group"));
      const key = (row) => row.cells[column]?.dataset.value ?? "";
      rows.sort((a, b) => {
        let order;
        if (kind === "number") {
          const x = parseFloat(key(a));
          const y = parseFloat(key(b));
          // Rows without the figure go last whichever way.
          if (Number.isNaN(x) && Number.isNaN(y)) order = 0;
          else if (Number.isNaN(x)) return 1;
          else if (Number.isNaN(y)) return -1;
          else order = x - y;
        } else {
          order = key(a).localeCompare(key(b));
        }
        return ascending ? order : -order;
      });
      rows.forEach((row) => body.appendChild(row));
    });
  });
}

const sweep = document.querySelector("#sweep");
if (sweep) {
  const id = sweep.dataset.id;
  const token = () => document.querySelector("#token")?.value.trim();
  const reason = document.querySelector("#reason");
  sortable(document.querySelector("#grouped"));
  const act = (selector, method, path, confirmText, after) => {
    document.querySelector(selector)?.addEventListener("click", async () => {
      if (confirmText && !window.confirm(confirmText)) return;
      const response = await fetch(`/api/v1/sweeps/${id}${path}`, { method, headers: headers(token()) });
      if (!response.ok) {
        reason.textContent = await problemText(response);
        return;
      }
      after();
    });
  };
  act("#cancel", "POST", "/cancel", "Cancel every pending or running experiment of this sweep?", () => window.location.reload());
  act("#rerun", "POST", "/rerun", null, () => window.location.reload());
  act("#delete", "DELETE", "", "Delete this sweep and every experiment of it? This cannot be undone.", () => window.location.assign("/"));
}

const form = document.querySelector("#sweep-launch");
if (form) {
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const errors = document.querySelector("#errors");
    errors.hidden = true;
    let spec;
    try {
      spec = JSON.parse(form.elements.spec.value);
    } catch (error) {
      errors.textContent = `The spec is not JSON: ${error.message}`;
      errors.hidden = false;
      errors.focus();
      return;
    }
    const response = await fetch("/api/v1/sweeps", {
      method: "POST",
      headers: headers(form.elements.token.value.trim()),
      body: JSON.stringify(spec),
    });
    if (!response.ok) {
      errors.textContent = await problemText(response);
      errors.hidden = false;
      errors.focus();
      return;
    }
    const created = await response.json();
    window.location.assign(`/sweeps/${created.id}`);
  });
}
