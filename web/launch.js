// The launch form: submits a comparison to the API and shows its problem document inline.

const form = document.querySelector("#launch");
const errors = document.querySelector("#errors");

function numbers(text) {
  return text.split(",").map((s) => s.trim()).filter((s) => s !== "").map(Number);
}

function selected(name) {
  return Array.from(form.querySelectorAll(`select[name="${name}"] option:checked`)).map((o) => o.value);
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  errors.textContent = "";
  errors.hidden = true;
  const config = {};
  for (const field of ["irl_iterations", "dqn_episodes", "candidates", "monte_carlo_episodes"]) {
    const value = form.elements[field].value.trim();
    if (value !== "") config[field] = Number(value);
  }
  const hidden = form.elements.hidden.value.trim();
  if (hidden !== "") config.hidden = numbers(hidden);
  const body = {
    name: form.elements.name.value.trim() || undefined,
    demonstrations: {},
    seeds: numbers(form.elements.seeds.value),
    fusions: Array.from(form.querySelectorAll('input[name="fusion"]:checked')).map((i) => i.value),
    bc: form.elements.bc.checked,
    primitive_irl: form.elements.primitive_irl.checked,
    config,
    evaluation: { cases: Number(form.elements.cases.value) || 5 },
  };
  for (const task of ["combined", "fixed-altitude", "climb", "descend"]) {
    const ids = selected(task);
    if (ids.length) body.demonstrations[task] = ids;
  }
  const headers = { "Content-Type": "application/json" };
  const token = form.elements.token.value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  form.querySelector("button").disabled = true;
  try {
    const response = await fetch("/api/v1/comparisons", { method: "POST", headers, body: JSON.stringify(body) });
    const answer = await response.json();
    if (response.ok) {
      window.location.assign(`/comparisons/${answer.id}`);
      return;
    }
    errors.textContent = `${answer.title}: ${answer.detail}`;
  } catch (error) {
    errors.textContent = `The request failed: ${error}`;
  } finally {
    form.querySelector("button").disabled = false;
  }
  errors.hidden = false;
  errors.focus();
});
