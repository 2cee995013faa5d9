"""A client for the ABS experiment service (``abs up`` / ``abs serve``): upload demonstrations,
launch experiments, comparisons and sweeps, follow their progress, fetch results as pandas DataFrames
and policies as callables.

Hand-written over the standard library (``urllib``), not generated: the API is small, its
errors are RFC 9457 problem documents that this client raises as :class:`ServiceError` with
the document's ``detail``, and every route it calls is listed in :data:`ROUTES`, which a test
checks against the service's own OpenAPI document (``GET /api/v1/openapi.json``). pandas (for
the DataFrames) and tqdm (for the progress bar) are used when installed.

The token is the service's ``ABS_API_TOKEN`` (sent on every call, as the CLI's workers send
theirs); ``ca`` a PEM file to trust for an ``https://`` service with a certificate of its own
(as ``abs up --tls-ca``).
"""

from __future__ import annotations

import json
import os
import pathlib
import ssl
import urllib.error
import urllib.parse
import urllib.request
from typing import IO, Any, Dict, Iterator, List, Optional, Union, cast

from .policy import Policy

#: A JSON object as the service sends and takes it.
JSON = Dict[str, Any]
#: A file's path.
Path = Union[str, "os.PathLike[str]"]

#: Every (method, path) this client calls, as the OpenAPI document names them.
ROUTES = [
    ("get", "/api/v1/tasks"),
    ("post", "/api/v1/demonstrations"),
    ("post", "/api/v1/demonstrations/generate"),
    ("get", "/api/v1/demonstrations"),
    ("get", "/api/v1/demonstrations/{id}/episodes"),
    ("post", "/api/v1/experiments"),
    ("get", "/api/v1/experiments"),
    ("get", "/api/v1/experiments/{id}"),
    ("patch", "/api/v1/experiments/{id}"),
    ("get", "/api/v1/experiments/{id}/events"),
    ("post", "/api/v1/experiments/{id}/cancel"),
    ("post", "/api/v1/experiments/{id}/evaluations"),
    ("get", "/api/v1/experiments/{id}/policy"),
    ("get", "/api/v1/experiments/{id}/export"),
    ("post", "/api/v1/comparisons"),
    ("get", "/api/v1/comparisons/{id}"),
    ("patch", "/api/v1/comparisons/{id}"),
    ("get", "/api/v1/comparisons"),
    ("post", "/api/v1/sweeps"),
    ("get", "/api/v1/sweeps"),
    ("get", "/api/v1/sweeps/{id}"),
    ("patch", "/api/v1/sweeps/{id}"),
    ("delete", "/api/v1/sweeps/{id}"),
    ("post", "/api/v1/sweeps/{id}/cancel"),
    ("post", "/api/v1/sweeps/{id}/rerun"),
    ("get", "/api/v1/sweeps/{id}/export"),
    ("post", "/api/v1/experiments/{id}/extend"),
    ("post", "/api/v1/experiments/{id}/resume"),
    ("get", "/api/v1/compare"),
]

_FINISHED = {"succeeded", "failed", "cancelled"}
_CONTENT_TYPES = {".json": "application/json", ".csv": "text/csv", ".npz": "application/octet-stream"}


class ServiceError(Exception):
    """A refusal of the service: ``status`` and its problem document's ``detail``."""

    def __init__(self, status: int, detail: str, problem: Optional[JSON] = None):
        super().__init__(f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.problem = problem or {}


class Client:
    """The service at ``url`` (e.g. ``http://127.0.0.1:8080``, the address ``abs up`` prints)."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8080",
        token: Optional[str] = None,
        ca: Optional[Path] = None,
        timeout: float = 30.0,
    ):
        parsed = urllib.parse.urlparse(url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ValueError(f"url: an http:// or https:// address, got {url!r}")
        self.url = url.rstrip("/")
        self.token = token if token is not None else os.environ.get("ABS_API_TOKEN")
        self.timeout = timeout
        self._context = ssl.create_default_context(cafile=os.fspath(ca)) if ca else None

    # The transport.

    def _request(self, method: str, path: str, body: Optional[bytes] = None, content_type: Optional[str] = None,
                 query: Optional[JSON] = None, timeout: Optional[float] = None,
                 accept: str = "application/json") -> IO[bytes]:
        url = self.url + path
        if query:
            url += "?" + urllib.parse.urlencode({k: v for k, v in query.items() if v is not None})
        request = urllib.request.Request(url, data=body, method=method.upper())
        request.add_header("Accept", accept)
        if content_type:
            request.add_header("Content-Type", content_type)
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        try:
            response: IO[bytes] = urllib.request.urlopen(request, timeout=timeout or self.timeout, context=self._context)
            return response
        except urllib.error.HTTPError as error:
            text = error.read().decode("utf-8", "replace")
            try:
                problem = json.loads(text)
                detail = problem.get("detail") or problem.get("title") or text
            except ValueError:
                problem, detail = None, text
            raise ServiceError(error.code, detail, problem) from None

    def _json(self, method: str, path: str, payload: Any = None, **kwargs: Any) -> JSON:
        body = None if payload is None else json.dumps(payload, allow_nan=False).encode()
        if body is None and method == "post":
            # An action without a body (cancel, resume, re-run) still says it speaks JSON.
            body = b""
        with self._request(method, path, body, "application/json" if body is not None else None, **kwargs) as response:
            text = response.read()
        return cast(JSON, json.loads(text)) if text else {}

    # Demonstrations and tasks.

    def tasks(self) -> JSON:
        return self._json("get", "/api/v1/tasks")

    def upload_demonstrations(self, path: Path, task: Optional[str] = None,
                              name: Optional[str] = None) -> JSON:
        """Upload a JSON, CSV or NPZ file (CSV and NPZ with ``task``); the stored set's view."""
        path = pathlib.Path(path)
        content_type = _CONTENT_TYPES.get(path.suffix.lower())
        if content_type is None:
            raise ValueError(f"path: a .json, .csv or .npz file, got {path.name!r}")
        query = {"task": task, "name": name or path.stem}
        with self._request("post", "/api/v1/demonstrations", path.read_bytes(), content_type, query=query) as response:
            return cast(JSON, json.loads(response.read()))

    def generate_demonstrations(self, task: str, episodes: int, seed: int = 1, skill: Optional[str] = None,
                                demonstrator: Optional[JSON] = None, name: Optional[str] = None) -> JSON:
        """Have the service fly a synthetic set (as ``abs demo generate`` does) and store it: ``skill``
        ``expert``, ``human`` or ``novice``, ``demonstrator`` settings over the level's; the set's view."""
        body: Dict[str, Any] = {"task": task, "episodes": episodes, "seed": seed}
        for key, value in (("skill", skill), ("demonstrator", demonstrator), ("name", name)):
            if value is not None:
                body[key] = value
        return self._json("post", "/api/v1/demonstrations/generate", body)

    def demonstrations(self) -> List[JSON]:
        return cast(List[JSON], self._json("get", "/api/v1/demonstrations")["items"])

    def download_demonstrations(self, id: str, out: Path, format: str = "json",
                                dataset_id: Optional[str] = None) -> pathlib.Path:
        """``GET /demonstrations/{id}/episodes?format=``: ``json``, ``csv`` or ``npz`` written to the
        file ``out``; ``imitation`` (imitation's Hugging Face ``datasets`` directory) or ``minari`` (a
        Minari dataset, ``dataset_id`` or ``abs/<task>-v0``) unpacked from the service's tar archive
        into the directory ``out`` -- for Minari, a data directory to use as
        ``MINARI_DATASETS_PATH``. Returns what ``serialize.load`` (imitation) or the file path
        (the others) takes: for ``imitation`` the dataset's directory, for ``minari`` ``out``."""
        import tarfile

        if format not in ("json", "csv", "npz", "imitation", "minari"):
            raise ValueError(f"format: json, csv, npz, imitation or minari, got {format!r}")
        out = pathlib.Path(out)
        query = {"format": format, "dataset_id": dataset_id}
        with self._request("get", f"/api/v1/demonstrations/{_id(id)}/episodes", query=query, accept="*/*") as response:
            data = response.read()
        if format in ("json", "csv", "npz"):
            out.write_bytes(data)
            return out
        out.mkdir(parents=True, exist_ok=True)
        import io

        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as archive:
            members = archive.getmembers()
            for member in members:
                target = (out / member.name).resolve()
                if not member.isfile() or out.resolve() not in target.parents:
                    raise ServiceError(200, f"the archive holds an unexpected entry {member.name!r}")
                if format == "minari" and target.exists() and member.name.endswith("namespace_metadata.json"):
                    continue
                if target.exists():
                    raise FileExistsError(f"{target} exists already")
            for member in members:
                target = out / member.name
                if target.exists():
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                source = archive.extractfile(member)
                target.write_bytes(source.read() if source else b"")
        if format == "imitation":
            return out / members[0].name.split("/", 1)[0]
        return out

    # Experiments and comparisons.

    def launch_experiment(self, method: str, task: str, demonstrations: List[str], seed: int = 1,
                          config: Optional[JSON] = None, evaluation: Optional[JSON] = None,
                          name: Optional[str] = None) -> JSON:
        """``POST /experiments``: ``method`` ``abs`` | ``irl`` | ``bc``; unset config fields take the
        paper's defaults for the task."""
        body: Dict[str, Any] = {"method": method, "task": task, "demonstrations": [str(d) for d in demonstrations],
                                "seed": seed}
        for key, value in (("config", config), ("evaluation", evaluation), ("name", name)):
            if value is not None:
                body[key] = value
        return self._json("post", "/api/v1/experiments", body)

    def launch_comparison(self, **body: Any) -> JSON:
        """``POST /comparisons`` with the request's fields (``name``, ``seeds``, ``demonstrations``
        by task, ``bc``, ``primitive_irl``, ``config``, ...)."""
        return self._json("post", "/api/v1/comparisons", body)

    def experiment(self, id: str) -> JSON:
        return self._json("get", f"/api/v1/experiments/{_id(id)}")

    def experiments(self, tag: Optional[str] = None) -> List[JSON]:
        """The experiments (the first page), or only those tagged ``tag``."""
        return cast(List[JSON], self._json("get", "/api/v1/experiments", query={"tag": tag})["items"])

    def comparisons(self, tag: Optional[str] = None) -> List[JSON]:
        """The comparisons (the first page), or only those tagged ``tag``."""
        return cast(List[JSON], self._json("get", "/api/v1/comparisons", query={"tag": tag})["items"])

    def label(self, id: str, tags: Optional[List[str]] = None, note: Optional[str] = None,
              comparison: bool = False) -> JSON:
        """Replace an experiment's (or with ``comparison=True`` a comparison's) tags and/or note;
        returns ``{"id", "tags", "note"}``."""
        body = {key: value for key, value in (("tags", tags), ("note", note)) if value is not None}
        kind = "comparisons" if comparison else "experiments"
        return self._json("patch", f"/api/v1/{kind}/{_id(id)}", body)

    def extend(self, id: str, irl_iterations: int) -> JSON:
        """``POST /experiments/{id}/extend``: continue a finished experiment from its checkpoint
        to ``irl_iterations`` in all."""
        return self._json("post", f"/api/v1/experiments/{_id(id)}/extend", {"irl_iterations": irl_iterations})

    def resume(self, id: str) -> JSON:
        """``POST /experiments/{id}/resume``: restart a failed or cancelled experiment from its last
        recorded iteration."""
        return self._json("post", f"/api/v1/experiments/{_id(id)}/resume")

    def compare(self, a: str, b: str) -> JSON:
        """``GET /compare``: two experiments' resolved configs as a diff (only what differs), their
        curves and their evaluations side by side."""
        return self._json("get", "/api/v1/compare", query={"a": _id(a), "b": _id(b)})

    # Sweeps.

    def launch_sweep(self, seeds: List[int], grid: Optional[JSON] = None, comparison: Optional[JSON] = None,
                     experiment: Optional[JSON] = None, name: Optional[str] = None,
                     random: Optional[JSON] = None) -> JSON:
        """``POST /sweeps``: a base ``comparison`` (as :meth:`launch_comparison` takes it, without
        seeds) or ``experiment`` (as :meth:`launch_experiment`'s body, without its seed), a ``grid``
        of dotted config paths to lists of values, the ``seeds`` every point runs, and optionally
        ``random={"count": n, "seed": s}`` to draw n distinct points of the grid."""
        body: Dict[str, Any] = {"seeds": list(seeds)}
        for key, value in (("grid", grid), ("comparison", comparison), ("experiment", experiment),
                           ("name", name), ("random", random)):
            if value is not None:
                body[key] = value
        return self._json("post", "/api/v1/sweeps", body)

    def sweep(self, id: str) -> JSON:
        """The sweep with its grouped table (``rows``: per grid point, task and role, each figure's
        mean, sd, min, max and the seeds it rests on), its experiments and counts."""
        return self._json("get", f"/api/v1/sweeps/{_id(id)}")

    def sweeps(self, tag: Optional[str] = None) -> List[JSON]:
        """The sweeps (the first page), or only those tagged ``tag``."""
        return cast(List[JSON], self._json("get", "/api/v1/sweeps", query={"tag": tag})["items"])

    def label_sweep(self, id: str, tags: Optional[List[str]] = None, note: Optional[str] = None) -> JSON:
        """Replace a sweep's tags and/or note."""
        body = {key: value for key, value in (("tags", tags), ("note", note)) if value is not None}
        return self._json("patch", f"/api/v1/sweeps/{_id(id)}", body)

    def cancel_sweep(self, id: str) -> JSON:
        return self._json("post", f"/api/v1/sweeps/{_id(id)}/cancel")

    def rerun_sweep(self, id: str) -> JSON:
        """Resume the sweep's failed and cancelled runs; those that succeeded are skipped."""
        return self._json("post", f"/api/v1/sweeps/{_id(id)}/rerun")

    def delete_sweep(self, id: str) -> None:
        """Delete a finished (or cancelled) sweep with all its comparisons and experiments."""
        self._json("delete", f"/api/v1/sweeps/{_id(id)}")

    def wait_sweep(self, id: str, poll: float = 1.0, timeout: Optional[float] = None) -> JSON:
        """Poll the sweep until none of its runs is pending or running; returns its view."""
        import time

        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            view = self.sweep(id)
            counts = view.get("counts") or {}
            if not counts.get("pending") and not counts.get("running"):
                return view
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"sweep {id} still has runs going after {timeout} s")
            time.sleep(poll)

    def comparison(self, id: str) -> JSON:
        return self._json("get", f"/api/v1/comparisons/{_id(id)}")

    def cancel(self, id: str) -> JSON:
        return self._json("post", f"/api/v1/experiments/{_id(id)}/cancel")

    def evaluate(self, id: str, cases: int = 5, seed: int = 1, agent: Optional[str] = None) -> JSON:
        """``POST /experiments/{id}/evaluations``: the selected policy (or ``agent="demonstrator"``)
        on ``cases`` test cases drawn from ``seed``."""
        body: Dict[str, Any] = {"cases": cases, "seed": seed}
        if agent is not None:
            body["agent"] = agent
        return self._json("post", f"/api/v1/experiments/{_id(id)}/evaluations", body)

    def events(self, id: str, timeout: Optional[float] = None) -> Iterator[JSON]:
        """The experiment's events (``GET /experiments/{id}/events``, Server-Sent Events): each
        ``{"id", "kind", "experiment", "data"}``, replayed from the start and then live; ends
        when the experiment has finished."""
        with self._request("get", f"/api/v1/experiments/{_id(id)}/events", accept="text/event-stream",
                           timeout=timeout or max(self.timeout, 300.0)) as response:
            fields: Dict[str, str] = {}
            for raw in response:
                line = raw.decode("utf-8").rstrip("\r\n")
                if line.startswith(":"):
                    continue
                if line:
                    key, _, value = line.partition(":")
                    value = value[1:] if value.startswith(" ") else value
                    fields[key] = fields[key] + "\n" + value if key in fields else value
                    continue
                if "data" not in fields:
                    fields = {}
                    continue
                event = json.loads(fields["data"])
                event["id"] = fields.get("id")
                fields = {}
                yield event
                if event.get("kind") in _FINISHED:
                    return

    def follow(self, id: str, progress: bool = True) -> JSON:
        """Follow an experiment to its end (a tqdm bar over its iterations when tqdm is installed
        and ``progress``); returns its final view."""
        bar = None
        if progress:
            try:
                from tqdm.auto import tqdm

                planned = self.experiment(id)["progress"]["iterations"]
                bar = tqdm(total=planned, desc=f"experiment {id}", unit="iteration")
            except ImportError:
                bar = None
        try:
            for event in self.events(id):
                if bar is not None and event.get("kind") == "iteration":
                    data = event.get("data") or {}
                    index = data.get("index") or data.get("iteration")
                    if isinstance(index, int) and index > bar.n:
                        bar.update(index - bar.n)
                    if "t" in data:
                        bar.set_postfix(t=data["t"])
        finally:
            if bar is not None:
                bar.close()
        return self.experiment(id)

    # Results.

    def export(self, id: str, table: str = "iterations", format: str = "csv", out: Optional[Path] = None) -> Any:
        """``GET /experiments/{id}/export``: the table ``iterations``, ``dqn`` or ``steps`` (docs/service.md,
        "Export", has their columns) as CSV or an Arrow IPC file (``format="arrow"``). Written to ``out``
        when given (its path is returned), else read into a pandas DataFrame."""
        return self._table(f"/api/v1/experiments/{_id(id)}/export", {"table": table, "format": format}, out)

    def export_sweep(self, id: str, format: str = "csv", out: Optional[Path] = None) -> Any:
        """``GET /sweeps/{id}/export``: the grouped table (docs/service.md, "Sweeps", has its columns) as CSV or an Arrow
        IPC file, written to ``out`` when given, else read into a pandas DataFrame."""
        return self._table(f"/api/v1/sweeps/{_id(id)}/export", {"format": format}, out)

    def _table(self, path: str, query: JSON, out: Optional[Path]) -> Any:
        import io

        with self._request("get", path, query=query, accept="*/*") as response:
            data = response.read()
        if out is not None:
            out = pathlib.Path(out)
            out.write_bytes(data)
            return out
        import pandas

        if query.get("format") == "arrow":
            return pandas.read_feather(io.BytesIO(data))
        return pandas.read_csv(io.BytesIO(data), keep_default_na=True)

    def iterations(self, id: str) -> Any:
        """The experiment's iterations as a pandas DataFrame: ``index``, ``t``, ``seconds``,
        ``rollouts``, ``in_view``, ``distance``, ``lost_reward``, ``backend``, ``kernel``, and
        ``w``, ``mu``, ``mu_std``, ``mu_by_kind``, ``dqn`` as objects."""
        import pandas

        return pandas.DataFrame(self.experiment(id).get("iterations") or [])

    def evaluation(self, id: str) -> Any:
        """The final evaluation's per-case figures as a pandas DataFrame (one row per case: its
        world ``seed`` and ``sequence``, the errors' means and spreads, ``in_view_rate``,
        ``lost_steps``, ``steps``)."""
        import pandas

        evaluation = self.experiment(id).get("evaluation") or {}
        return _cases_frame(pandas, evaluation.get("results") or [])

    def policy(self, id: str) -> Policy:
        """The experiment's selected policy, as a callable (:class:`abs_uav.Policy`)."""
        with self._request("get", f"/api/v1/experiments/{_id(id)}/policy", accept="application/octet-stream") as response:
            return Policy(response.read())


def _cases_frame(pandas: Any, results: List[JSON]) -> Any:
    rows = []
    for result in results:
        case = result.get("case") or {}
        row = {"seed": case.get("seed"), "sequence": case.get("sequence")}
        for name in ("distance_error", "radius_error"):
            figure = result.get(name) or {}
            row[f"{name}_mean"] = figure.get("mean")
            row[f"{name}_std"] = figure.get("std")
        for name in ("in_view_rate", "lost_steps", "steps"):
            row[name] = result.get(name)
        rows.append(row)
    return pandas.DataFrame(rows)


def _id(id: Any) -> str:
    text = str(id)
    if not text.isdigit():
        raise ValueError(f"id: a run's decimal id, got {id!r}")
    return text


__all__ = ["Client", "ROUTES", "ServiceError"]
