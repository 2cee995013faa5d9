"""Shared fixtures: the ``abs`` binary (``ABS_BIN``, else ``abs`` on PATH) and what it writes."""

import json
import os
import shutil
import subprocess

import pytest


def abs_binary():
    path = os.environ.get("ABS_BIN") or shutil.which("abs")
    return path


@pytest.fixture(scope="session")
def abs_bin():
    path = abs_binary()
    if path is None:
        pytest.skip("no abs binary: set ABS_BIN (cargo test runs these tests with it set)")
    return path


def run_abs(abs_bin, *arguments):
    done = subprocess.run([abs_bin, *arguments], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"abs {' '.join(arguments)}: {done.stderr}"
    return done.stdout


@pytest.fixture(scope="session")
def demos(abs_bin, tmp_path_factory):
    """``abs demo generate`` sets, by task: (path, seed, the set's JSON)."""
    directory = tmp_path_factory.mktemp("demos")
    out = {}
    for task, seed in [("fixed-altitude", 11), ("climb", 5), ("descend", 6), ("combined", 7)]:
        path = directory / f"{task}.json"
        run_abs(abs_bin, "demo", "generate", "--task", task, "--episodes", "2", "--seed", str(seed), "--out", str(path))
        out[task] = (path, seed, json.loads(path.read_text()))
    return out


@pytest.fixture(scope="session")
def climb_policy(abs_bin, demos, tmp_path_factory):
    """A policy file for climb, cloned from the demonstrations by ``abs train --method bc``."""
    directory = tmp_path_factory.mktemp("policy")
    config = directory / "config.json"
    config.write_text(json.dumps({"bc_epochs": 5}))
    path, _, _ = demos["climb"]
    run_abs(
        abs_bin, "train", "--method", "bc", "--task", "climb", "--demos", str(path),
        "--config", str(config), "--seed", "3", "--out", str(directory),
    )
    return directory / "policy.safetensors"
