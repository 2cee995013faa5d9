"""The evaluation as a function: a policy file flown through Python scores exactly as ``abs
evaluate`` scores it, the demonstrator too, and any Python agent is scored the same way."""

import json

import gymnasium
import numpy as np
import pytest

import abs_uav
from conftest import run_abs


def abs_evaluate(abs_bin, *arguments):
    return json.loads(run_abs(abs_bin, "evaluate", "--json", *arguments))


FIELDS = ["distance_error", "radius_error", "in_view_rate", "lost_steps", "steps", "errors"]


@pytest.mark.parametrize("errors", ["in-view", "all-steps"])
def test_a_policy_file_flown_through_python_is_abs_evaluate_to_the_last_digit(abs_bin, climb_policy, errors):
    for seed in (1, 2):
        expected = abs_evaluate(abs_bin, "--policy", str(climb_policy), "--task", "climb", "--seed", str(seed), "--errors", errors)
        got = abs_uav.evaluate(str(climb_policy), "climb", cases=[seed], errors=errors)
        case = got["agent"]["cases"][0]
        assert {field: case[field] for field in FIELDS} == expected
        demonstrator = abs_evaluate(abs_bin, "--agent", "demonstrator", "--task", "climb", "--seed", str(seed), "--errors", errors)
        case = got["demonstrator"]["cases"][0]
        assert {field: case[field] for field in FIELDS} == demonstrator


def test_the_policy_as_a_python_callable_flies_as_the_native_path(climb_policy):
    policy = abs_uav.load_policy(climb_policy)
    assert policy.task == "climb"
    native = abs_uav.evaluate(policy, "climb", cases="reproduce", seed=4, demonstrator=False)
    python = abs_uav.evaluate(lambda obs: policy(obs), "climb", cases="reproduce", seed=4, demonstrator=False)
    assert native == python
    assert len(native["agent"]["cases"]) == 5
    q = policy.q_values(np.array([90.0, 93.0]))
    assert q.shape == (3,) and policy(np.array([90.0, 93.0])) == int(np.argmax(q))


def test_a_combined_case_with_a_sequence_is_abs_evaluates(abs_bin):
    expected = abs_evaluate(abs_bin, "--agent", "demonstrator", "--task", "combined", "--sequence", "2,1,4,3", "--seed", "8")
    got = abs_uav.evaluate(lambda obs: 0, "combined", cases=[{"seed": 8, "sequence": [2, 1, 4, 3]}])
    assert {field: got["demonstrator"]["cases"][0][field] for field in FIELDS} == expected
    assert got["agent"]["cases"][0]["sequence"] == [2, 1, 4, 3]


def test_pooled_figures_pool_the_cases_steps():
    result = abs_uav.evaluate(lambda obs: 1, "descend", cases=3, seed=2)
    cases = result["agent"]["cases"]
    pooled = result["agent"]["pooled"]
    assert pooled["steps"] == sum(case["steps"] for case in cases) == 3 * 132
    assert pooled["lost_steps"] == sum(case["lost_steps"] for case in cases)


def test_bad_agents_and_cases_raise_value_error():
    with pytest.raises(ValueError, match="outside the action table"):
        abs_uav.evaluate(lambda obs: 7, "climb", cases=1)
    with pytest.raises(ValueError, match="not a finite number"):
        abs_uav.evaluate(lambda obs: float("nan"), "climb", cases=1)
    with pytest.raises(ZeroDivisionError):
        abs_uav.evaluate(lambda obs: 1 // 0, "climb", cases=1)
    with pytest.raises(ValueError, match="cases"):
        abs_uav.evaluate(lambda obs: 0, "climb", cases=0)
    with pytest.raises(ValueError, match="cases"):
        abs_uav.evaluate(lambda obs: 0, "climb", cases=10**6)
    with pytest.raises(ValueError, match="cases"):
        abs_uav.evaluate(lambda obs: 0, "climb", cases="all")
    with pytest.raises(ValueError, match=r"cases\[0\].sequence"):
        abs_uav.evaluate(lambda obs: 0, "climb", cases=[{"seed": 1, "sequence": [1, 2, 3, 4]}])
    with pytest.raises(ValueError, match="errors"):
        abs_uav.evaluate(lambda obs: 0, "climb", cases=1, errors="some")
    with pytest.raises(ValueError, match="agent"):
        abs_uav.evaluate(42, "climb", cases=1)
    with pytest.raises(ValueError, match="policy"):
        abs_uav.Policy(b"not a policy")


def test_the_native_module_reads_a_case_list_as_every_front_end_does():
    # Below the Python checks: core's CaseSpec reads each case (serde, naming the field) and
    # TestCase's checks refuse what the task and world do not allow.
    def refused(cases, task="combined"):
        with pytest.raises(ValueError) as error:
            abs_uav._native.evaluate(lambda state: 0, task, json.dumps({"kind": "list", "cases": cases}))
        return str(error.value)

    assert "cases[1]" in refused([{"seed": 1}, {"seed": 2, "sequnce": [1, 2, 3, 4]}])
    assert "unknown field" in refused([{"seed": 2, "sequnce": [1, 2, 3, 4]}])
    assert "cases[0].seed" in refused([{"seed": -3}])
    assert "cases[0].sequence[2]" in refused([{"seed": 1, "sequence": [1, 2, 9, 4]}])
    assert "combined task only" in refused([{"seed": 1, "sequence": [1, 2, 3, 4]}], task="climb")
    flown = json.loads(abs_uav._native.evaluate(lambda state: 0, "climb", json.dumps({"kind": "list", "cases": [{"seed": "5"}]}), demonstrator=False))
    assert len(flown["agent"]["cases"]) == 1


def test_a_policy_of_another_task_is_refused(climb_policy):
    with pytest.raises(ValueError, match="flies climb"):
        abs_uav.evaluate(str(climb_policy), "descend", cases=1)


def test_stable_baselines3_dqn_trains_on_climb_and_goes_through_evaluate():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gymnasium.make("abs/Climb-v0")
    model = sb3.DQN("MlpPolicy", env, learning_starts=200, buffer_size=5_000, seed=0, verbose=0)
    model.learn(total_timesteps=2_000)
    result = abs_uav.evaluate(model, "climb", cases="reproduce", seed=1)
    pooled = result["agent"]["pooled"]
    assert pooled["steps"] == 5 * 120
    assert result["demonstrator"]["pooled"]["steps"] == 5 * 120


def test_an_ensemble_policy_of_the_combined_default_flies_as_abs_evaluate(abs_bin, demos, tmp_path):
    """``abs train`` on combined deploys the default ``ensemble``: one file of three networks
    whose summed Q-values act, read and flown through Python exactly as ``abs evaluate`` does."""
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"irl_iterations": 3, "dqn_episodes": 3, "monte_carlo_episodes": 2, "hidden": [16]}))
    path, _, _ = demos["combined"]
    run_abs(abs_bin, "train", "--method", "irl", "--task", "combined", "--demos", str(path),
            "--config", str(config), "--seed", "2", "--out", str(tmp_path))
    file = tmp_path / "policy.safetensors"
    policy = abs_uav.load_policy(file)
    assert policy.task == "combined"
    assert policy.provenance["selection"] == "ensemble" and len(policy.provenance["members"]) == 3
    q = policy.q_values(np.array([320.0, 180.0, 300.0, 170.0, 90.0, 80.0]))
    assert q.shape == (24,) and policy(np.array([320.0, 180.0, 300.0, 170.0, 90.0, 80.0])) == int(np.argmax(q))
    expected = abs_evaluate(abs_bin, "--policy", str(file), "--task", "combined", "--sequence", "1,2,3,4", "--seed", "5")
    got = abs_uav.evaluate(policy, "combined", cases=[{"seed": 5, "sequence": [1, 2, 3, 4]}], demonstrator=False)
    case = got["agent"]["cases"][0]
    assert {field: case[field] for field in FIELDS} == expected
