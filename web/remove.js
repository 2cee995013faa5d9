// Delete an experiment or a comparison from its page: asks first, sends the API token given
// on the page, and goes back to the overview; the API's problem is shown in #reason.

export function deleteButton(url, what) {
  const button = document.querySelector("#delete");
  if (!button) return;
  button.addEventListener("click", async () => {
    if (!window.confirm(`Delete ${what} and everything it owns (iterations, policies, evaluations, events)? This cannot be undone.`)) return;
    const headers = {};
    const token = document.querySelector("#token")?.value.trim();
    if (token) headers.Authorization = `Bearer ${token}`;
    const response = await fetch(url, { method: "DELETE", headers });
    if (response.ok) {
      window.location.assign("/");
      return;
    }
    const problem = await response.json().catch(() => ({ title: response.statusText, detail: "" }));
    document.querySelector("#reason").textContent = `${problem.title}: ${problem.detail}`;
  });
}
