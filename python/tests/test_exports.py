"""The exports ``abs`` writes itself, in Rust, with no Python in the loop -- ``abs demo convert
--to imitation|minari`` -- each loaded by the real library: imitation's ``serialize.load``
(without the old-format deprecation) and Minari's ``load_dataset`` with
``recover_environment()``. They must hold what the set holds, and what the Python-side writers
(``abs_uav.datasets``) write from the same file."""

import json
import subprocess
import warnings

import numpy as np
import pytest

import abs_uav
from conftest import run_abs


def with_a_lost_ending(document, tmp_path):
    """The set with its last episode ending out of view (as a flight that lost a UGV does)."""
    document = json.loads(json.dumps(document))
    episode = document["episodes"][-1]
    flags = episode.get("in_view") or [True] * len(episode["states"])
    flags[-1] = False
    episode["in_view"] = flags
    path = tmp_path / "lost.json"
    path.write_text(json.dumps(document))
    return path, document


def test_abs_writes_imitations_current_format_that_imitation_loads(abs_bin, demos, tmp_path):
    serialize = pytest.importorskip("imitation.data.serialize")
    types = pytest.importorskip("imitation.data.types")
    _, _, document = demos["combined"]
    path, document = with_a_lost_ending(document, tmp_path)
    out = tmp_path / "imitation"
    run_abs(abs_bin, "demo", "convert", str(path), str(out), "--to", "imitation")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        loaded = serialize.load(out)
    assert len(loaded) == len(document["episodes"])
    assert all(type(t) is types.Trajectory for t in loaded)
    assert [t.obs.tolist() for t in loaded] == [e["states"] for e in document["episodes"]]
    assert [t.acts.tolist() for t in loaded] == [e["actions"] for e in document["episodes"]]
    assert [bool(t.terminal) for t in loaded] == [False] * (len(loaded) - 1) + [True]
    assert all(len(t.infos) == len(t.acts) and t.infos[0] == {} for t in loaded)
    # What the Python writer (imitation's own saver) gives for the same file.
    reference = abs_uav.load_trajectories(path)
    for ours, theirs in zip(loaded, reference):
        assert np.array_equal(ours.obs, theirs.obs) and np.array_equal(ours.acts, theirs.acts)
        assert ours.obs.dtype == theirs.obs.dtype == np.float64
        assert bool(ours.terminal) == bool(theirs.terminal)


def test_abs_writes_a_minari_dataset_that_recovers_the_registered_environment(abs_bin, demos, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    source, seed, document = demos["climb"]
    path, document = with_a_lost_ending(document, tmp_path)
    run_abs(abs_bin, "demo", "convert", str(path), str(root), "--to", "minari")
    run_abs(abs_bin, "demo", "convert", str(source), str(root), "--to", "minari", "--dataset-id", "abs/climb-clean-v1")
    assert set(minari.list_local_datasets()) == {"abs/climb-v0", "abs/climb-clean-v1"}
    dataset = minari.load_dataset("abs/climb-v0")
    assert dataset.total_episodes == len(document["episodes"])
    assert dataset.total_steps == sum(len(e["actions"]) for e in document["episodes"])
    episodes = list(dataset.iterate_episodes())
    assert [e.observations.tolist() for e in episodes] == [e["states"] for e in document["episodes"]]
    assert [e.actions.tolist() for e in episodes] == [e["actions"] for e in document["episodes"]]
    assert [bool(e.terminations[-1]) for e in episodes] == [False] * (len(episodes) - 1) + [True]
    assert [bool(e.truncations[-1]) for e in episodes] == [True] * (len(episodes) - 1) + [False]
    assert not any(e.terminations[:-1].any() or e.truncations[:-1].any() for e in episodes)
    assert all((e.rewards == 0).all() for e in episodes)
    env = dataset.recover_environment()
    assert env.spec.id == "abs/Climb-v0"
    assert dataset.observation_space == env.observation_space
    assert dataset.action_space == env.action_space
    obs, _ = env.reset(seed=abs_uav.demo_world_seed(seed, 0))
    assert obs.tolist() == document["episodes"][0]["states"][0]
    # The same episodes as the Python writer (Minari's own) stores from the file.
    theirs = list(abs_uav.datasets.to_minari(path, "abs/climb-python-v0").iterate_episodes())
    for a, b in zip(episodes, theirs):
        for field in ("observations", "actions", "rewards", "terminations", "truncations"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field


def test_convert_refuses_what_it_cannot_write_and_leaves_what_exists(abs_bin, demos, tmp_path):
    path, _, _ = demos["climb"]

    def refused(*arguments):
        done = subprocess.run([abs_bin, "demo", "convert", str(path), *arguments], capture_output=True, text=True)
        assert done.returncode != 0
        return done.stderr

    assert "--to" in refused(str(tmp_path / "out"))
    assert "--to: json, csv, npz, imitation or minari" in refused(str(tmp_path / "x"), "--to", "hdf5")
    assert "dataset id" in refused(str(tmp_path / "m"), "--to", "minari", "--dataset-id", "../escape")
    assert "--dataset-id is for --to minari" in refused(str(tmp_path / "i"), "--to", "imitation", "--dataset-id", "a-v0")
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    assert "exists already" in refused(str(occupied), "--to", "imitation")
    assert [p.name for p in occupied.iterdir()] == ["keep.txt"]
    # A set without final observations cannot be either format; the error names the episode.
    document = json.loads(path.read_text())
    for episode in document["episodes"]:
        episode["states"] = episode["states"][:-1]
        episode.pop("in_view", None)
        episode.pop("camera", None)
    short = tmp_path / "short.json"
    short.write_text(json.dumps(document))
    done = subprocess.run([abs_bin, "demo", "convert", str(short), str(tmp_path / "s"), "--to", "imitation"],
                          capture_output=True, text=True)
    assert done.returncode != 0 and "episodes[0]" in done.stderr and "final observation" in done.stderr
    assert not (tmp_path / "s").exists()

