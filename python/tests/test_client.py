"""The service client against a real ``abs up`` (a coordinator on SQLite and a local worker over
gRPC), with an API token set: every route it calls is in the service's OpenAPI document, and a
tiny experiment goes from an upload to a policy scored by ``evaluate``."""

import os
import subprocess
import time

import pytest

import abs_uav
from abs_uav.client import ROUTES, Client, ServiceError

TOKEN = "a-test-token"


@pytest.fixture(scope="module")
def service(abs_bin, tmp_path_factory):
    directory = tmp_path_factory.mktemp("service")
    log = directory / "stdout.log"
    environment = {k: v for k, v in os.environ.items() if k not in ("ABS_API_TOKEN", "ABS_WORKER_TOKEN")}
    environment["ABS_API_TOKEN"] = TOKEN
    with open(log, "w") as out:
        process = subprocess.Popen(
            [abs_bin, "up", "--workers", "1", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0",
             "--data-dir", str(directory / "data")],
            stdout=out, stderr=subprocess.DEVNULL, env=environment,
        )
    try:
        url = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline and process.poll() is None:
            for line in log.read_text().splitlines():
                if line.startswith("Dashboard: "):
                    url = line.split(" ", 1)[1].strip().rstrip("/")
            time.sleep(0.1)
        assert url, f"abs up printed no dashboard: {log.read_text()}"
        yield url
    finally:
        process.terminate()
        process.wait(timeout=60)


def test_every_route_the_client_calls_is_in_the_openapi_document(service):
    import json
    import urllib.request

    with urllib.request.urlopen(service + "/api/v1/openapi.json") as response:
        document = json.loads(response.read())
    for method, path in ROUTES:
        assert path in document["paths"], path
        assert method in document["paths"][path], (method, path)


def test_an_experiment_from_upload_to_a_policy_scored_by_evaluate(service, demos, tmp_path):
    client = Client(service, token=TOKEN)
    path, _, _ = demos["climb"]
    uploaded = client.upload_demonstrations(path, name="climb-from-python")
    assert uploaded["task"] == "climb"
    assert any(d["id"] == uploaded["id"] for d in client.demonstrations())
    launched = client.launch_experiment(
        "irl", "climb", [uploaded["id"]], seed=3,
        config={"irl_iterations": 1, "dqn_episodes": 3, "monte_carlo_episodes": 2, "hidden": [16]},
        evaluation={"cases": 1},
    )
    final = client.follow(launched["id"], progress=True)
    assert final["status"] == "succeeded", final
    iterations = client.iterations(launched["id"])
    assert list(iterations["index"]) == list(range(len(iterations))) and len(iterations) >= 2
    assert {"t", "w", "mu", "seconds", "kernel"} <= set(iterations.columns)
    cases = client.evaluation(launched["id"])
    assert len(cases) == 1 and cases["steps"].iloc[0] == 120
    policy = client.policy(launched["id"])
    assert policy.task == "climb"
    result = abs_uav.evaluate(policy, "climb", cases=1)
    assert result["agent"]["pooled"]["steps"] == 120
    kinds = [event["kind"] for event in client.events(launched["id"])]
    assert kinds[0] == "created" and kinds[-1] == "succeeded" and "iteration" in kinds
    check_exports(client, launched["id"], tmp_path)
    labelled = client.label(launched["id"], tags=["from-python", "climb"], note="a tiny run")
    assert labelled["tags"] == ["climb", "from-python"]
    assert [e["id"] for e in client.experiments(tag="from-python")] == [launched["id"]]
    assert client.experiment(launched["id"])["note"] == "a tiny run"
    with pytest.raises(ServiceError) as refused:
        client.label(launched["id"], tags=["no spaces"])
    assert refused.value.status == 422 and "tags[0]" in refused.value.detail


def check_exports(client, id, tmp_path):
    """Every export table, as CSV read by pandas and as Arrow read by pyarrow, equals the JSON API."""
    import numpy as np
    import pyarrow.feather

    view = client.experiment(id)
    iterations = view["iterations"]
    for format in ("csv", "arrow"):
        frame = client.export(id, "iterations", format)
        assert list(frame["iteration"]) == [it["index"] for it in iterations]
        dimension = max(len(it["mu"]) for it in iterations)
        assert dimension > 0 and f"w_{dimension - 1}" in frame.columns and f"mu_std_{dimension - 1}" in frame.columns
        for it, (_, row) in zip(iterations, frame.iterrows()):
            for name in ("w", "mu", "mu_std"):
                values = [row[f"{name}_{j}"] for j in range(dimension)]
                # An iteration without a vector (iteration 0 has no w) leaves its columns empty.
                assert values == it[name] if it[name] else all(np.isnan(v) for v in values), (name, it["index"])
            assert (it["t"] is None and np.isnan(row["t"])) or row["t"] == it["t"]
            assert (row["kernel"] if isinstance(row["kernel"], str) else None) == it["kernel"]
            assert row["seconds"] == it["seconds"]
            assert bool(row["selected"]) == (it["index"] == view["selected"])
        dqn = client.export(id, "dqn", format)
        returns = [r for it in iterations for r in it["dqn"]["returns"]]
        assert list(dqn["return"]) == returns
        assert list(dqn["epsilon"]) == [e for it in iterations for e in it["dqn"]["epsilons"]]
        steps = client.export(id, "steps", format)
        results = view["evaluation"]["results"]
        assert len(steps) == sum(r["steps"] for r in results)
        first = results[0]
        assert int(steps["seed"].iloc[0]) == int(first["case"]["seed"])
        counted = steps[(steps["case"] == 0) & steps["in_view"].astype(bool)]
        assert np.isclose(counted["distance_error"].mean(), first["distance_error"]["mean"], rtol=1e-12)
        assert np.isclose(counted["radius_error"].mean(), first["radius_error"]["mean"], rtol=1e-12)
    raw = client.export(id, "steps", "arrow", out=tmp_path / "steps.arrow")
    table = pyarrow.feather.read_table(raw)
    assert str(table.schema.field("seed").type) == "uint64" and str(table.schema.field("in_view").type) == "bool"
    with pytest.raises(ServiceError) as refused:
        client.export(id, "everything")
    assert refused.value.status == 400 and "iterations, dqn, steps" in refused.value.detail
    with pytest.raises(ServiceError) as refused:
        client.export(id, "dqn", "xlsx")
    assert refused.value.status == 400 and "csv or arrow" in refused.value.detail


def test_without_the_token_a_launch_is_refused_and_nothing_is_stored(service):
    before = len(Client(service, token=TOKEN).experiments())
    anonymous = Client(service, token="")
    with pytest.raises(ServiceError) as refused:
        anonymous.launch_experiment("bc", "climb", ["2"])
    assert refused.value.status == 401
    assert len(Client(service, token=TOKEN).experiments()) == before


def test_bad_calls_raise_clear_errors(service):
    client = Client(service, token=TOKEN)
    with pytest.raises(ServiceError) as missing:
        client.experiment("999999")
    assert missing.value.status == 404 and missing.value.detail
    with pytest.raises(ServiceError) as bad:
        client.launch_experiment("irl", "climb", ["2"], config={"dqn_episodes": -1})
    assert bad.value.status in (400, 422) and "dqn_episodes" in bad.value.detail
    with pytest.raises(ValueError, match="id"):
        client.experiment("../tasks")
    with pytest.raises(ValueError, match="url"):
        Client("ftp://example")
    with pytest.raises(ValueError, match="path"):
        client.upload_demonstrations("demos.txt")


def test_a_stored_set_downloads_in_imitations_format_and_as_a_minari_dataset(service, demos, tmp_path, monkeypatch):
    client = Client(service, token=TOKEN)
    path, seed, document = demos["climb"]
    uploaded = client.upload_demonstrations(path, name="climb-for-export")
    states = [e["states"] for e in document["episodes"]]
    json_copy = client.download_demonstrations(uploaded["id"], tmp_path / "set.json")
    assert [e.obs.tolist() for e in abs_uav.read_demonstrations(json_copy).episodes] == states
    csv_copy = client.download_demonstrations(uploaded["id"], tmp_path / "set.csv", format="csv")
    assert len(abs_uav.read_demonstrations(csv_copy, "climb").episodes) == len(states)
    if _has("imitation"):
        from imitation.data import serialize

        directory = client.download_demonstrations(uploaded["id"], tmp_path / "imitation", format="imitation")
        assert [t.obs.tolist() for t in serialize.load(directory)] == states
    if _has("minari"):
        import minari

        root = tmp_path / "minari"
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
        client.download_demonstrations(uploaded["id"], root, format="minari", dataset_id="abs/served-v2")
        dataset = minari.load_dataset("abs/served-v2")
        assert [e.observations.tolist() for e in dataset.iterate_episodes()] == states
        assert dataset.recover_environment().spec.id == "abs/Climb-v0"
        with pytest.raises(FileExistsError):
            client.download_demonstrations(uploaded["id"], root, format="minari", dataset_id="abs/served-v2")
    with pytest.raises(ServiceError) as refused:
        client._json("get", f"/api/v1/demonstrations/{uploaded['id']}/episodes", query={"format": "hdf5"})
    assert refused.value.status == 400 and "format" in refused.value.detail
    with pytest.raises(ServiceError) as refused:
        client._json("get", f"/api/v1/demonstrations/{uploaded['id']}/episodes",
                     query={"format": "minari", "dataset_id": "../../etc-v0"})
    assert refused.value.status == 400 and "dataset id" in refused.value.detail


def _has(module):
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_a_sweep_over_one_experiment_from_launch_to_its_grouped_export(service, demos):
    import numpy as np

    client = Client(service, token=TOKEN)
    path, _, _ = demos["climb"]
    uploaded = client.upload_demonstrations(path, name="climb-for-a-sweep")
    tiny = {"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16]}
    with pytest.raises(ServiceError) as refused:
        client.launch_sweep([1], experiment={"method": "irl", "task": "climb", "demonstrations": [uploaded["id"]]},
                            grid={"dqn_episodes": list(range(1, 65)), "candidates": [1, 2, 3, 4, 5]}, name="bomb")
    assert refused.value.status == 422 and "64 × 5 × 1 seeds = 320 runs" in refused.value.detail, refused.value.detail
    assert not client.sweeps(tag=None) or all(s["name"] != "bomb" for s in client.sweeps())
    launched = client.launch_sweep(
        [1, 2], name="python-sweep", grid={"dqn_episodes": [2, 3]},
        experiment={"method": "irl", "task": "climb", "demonstrations": [uploaded["id"]], "config": tiny,
                    "evaluation": {"cases": 1}},
    )
    assert (launched["points"], launched["experiments"]) == (2, 4)
    client.label_sweep(launched["id"], tags=["python-study"])
    assert [s["id"] for s in client.sweeps(tag="python-study")] == [launched["id"]]
    view = client.wait_sweep(launched["id"], timeout=300)
    assert view["counts"]["succeeded"] == 4, view
    rows = [r for r in view["rows"] if r["role"] == "irl"]
    assert [r["values"]["dqn_episodes"] for r in rows] == [2, 3]
    for format in ("csv", "arrow"):
        frame = client.export_sweep(launched["id"], format)
        irl = frame[frame["role"] == "irl"].reset_index(drop=True)
        assert list(irl["dqn_episodes"]) == [2, 3]
        for row, (_, exported) in zip(rows, irl.iterrows()):
            assert exported["distance_n"] == row["distance"]["n"] == 2
            assert np.isclose(exported["distance_mean"], row["distance"]["mean"], rtol=1e-12)
            assert np.isclose(exported["distance_ratio_mean"], row["distance_ratio"]["mean"], rtol=1e-12)
    runs = sorted(view["experiments"], key=lambda e: (e["point"], e["seed"]))
    compared = client.compare(runs[0]["id"], runs[2]["id"])
    assert "dqn_episodes" in [d["path"] for d in compared["diff"]], compared["diff"]
    extended = client.extend(runs[0]["id"], 2)
    assert (extended["action"], extended["from_iterations"], extended["to_iterations"]) == ("extend", 1, 2)
    deadline = time.monotonic() + 120
    while (client.experiment(runs[0]["id"])["status"] != "succeeded"
           or len(client.experiment(runs[0]["id"])["iterations"]) < 3) and time.monotonic() < deadline:
        time.sleep(0.2)
    after = client.experiment(runs[0]["id"])
    assert after["config"]["irl_iterations"] == 2 and len(after["iterations"]) == 3, after["status"]
    with pytest.raises(ServiceError) as refused:
        client.resume(runs[1]["id"])
    assert refused.value.status == 409
    assert client.rerun_sweep(launched["id"])["skipped_succeeded"] == 4
    client.delete_sweep(launched["id"])
    with pytest.raises(ServiceError) as gone:
        client.sweep(launched["id"])
    assert gone.value.status == 404


def test_a_budget_sweep_on_sets_the_service_flies(service):
    client = Client(service, token=TOKEN)
    with pytest.raises(ServiceError) as refused:
        client.generate_demonstrations("climb", 2, skill="ace")
    assert refused.value.status in (400, 422) and "skill" in refused.value.detail, refused.value.detail
    made = client.generate_demonstrations("climb", 5, seed=3, skill="novice")
    assert (made["episodes"], made["name"]) == (5, "climb-synthetic-novice-seed3")
    tiny = {"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16]}
    launched = client.launch_sweep(
        [1], name="python-budget", grid={"demonstration_episodes": [1, 3]},
        experiment={"method": "irl", "task": "climb", "demonstrations": [made["id"]], "config": tiny,
                    "evaluation": {"cases": 1}},
    )
    view = client.wait_sweep(launched["id"], timeout=300)
    assert view["counts"]["succeeded"] == 2, view
    for run in view["experiments"]:
        experiment = client.experiment(run["id"])
        kept = experiment["demonstration_episodes"][made["id"]]
        assert len(kept) == experiment["config"]["demonstration_episodes"], experiment
    frame = client.export_sweep(launched["id"], "csv")
    assert sorted(frame[frame["role"] == "irl"]["demonstration_episodes"]) == [1, 3]
