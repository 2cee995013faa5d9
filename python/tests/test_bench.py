"""The vector environment's benchmark runs (seconds-long here; see BENCHMARKS.md for the
figures of a full run)."""

import importlib.util
import pathlib

import gymnasium
import pytest

pytestmark = pytest.mark.skipif(
    int(gymnasium.__version__.split(".")[0]) < 1, reason="the vector environment follows Gymnasium 1.x"
)


def test_the_vector_env_benchmark_runs_quick():
    path = pathlib.Path(__file__).parent.parent / "benchmarks" / "vector_env.py"
    spec = importlib.util.spec_from_file_location("vector_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.run(sizes=(1, 8), steps=64, task="combined")
    assert {row["n"] for row in rows} == {1, 8}
    for row in rows:
        assert row["native_steps_per_s"] > 0 and row["sync_steps_per_s"] > 0
        assert row["world_steps_per_s"] > 0


def test_the_pytorch_peer_benchmark_runs_quick():
    pytest.importorskip("torch")
    path = pathlib.Path(__file__).parent.parent / "benchmarks" / "pytorch_dqn_update.py"
    spec = importlib.util.spec_from_file_location("pytorch_dqn_update", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.run(threads=1, updates=5, warm_up=2)
    assert [row["net"] for row in rows] == ["4-100-50-8", "2-100-50-3", "6-300-300-24"]
    for row in rows:
        assert row["updates_per_s"] > 0 and row["act_us"] > 0 and row["threads"] == 1
