"""The native vector environment: Gymnasium 1.x's API and autoreset, step for step the same as
``SyncVectorEnv`` over single environments, and bad actions refused."""

import gymnasium
import numpy as np
import pytest

import abs_uav

GYMNASIUM_1 = int(gymnasium.__version__.split(".")[0]) >= 1
needs_1x = pytest.mark.skipif(not GYMNASIUM_1, reason="the vector environment follows Gymnasium 1.x")


@pytest.mark.skipif(GYMNASIUM_1, reason="Gymnasium 0.x only")
def test_under_gymnasium_0_the_vector_env_says_it_needs_1():
    with pytest.raises(RuntimeError, match="Gymnasium 1.x"):
        abs_uav.AbsVectorEnv("climb", 2)


@needs_1x
@pytest.mark.parametrize("task", ["climb", "combined"])
def test_the_vector_env_equals_sync_vector_env_over_single_envs_step_for_step(task):
    n = 3
    native = abs_uav.AbsVectorEnv(task, n)
    sync = gymnasium.vector.SyncVectorEnv([lambda: abs_uav.AbsEnv(task) for _ in range(n)])
    a, _ = native.reset(seed=21)
    b, _ = sync.reset(seed=21)
    assert np.array_equal(a, b)
    rng = np.random.default_rng(4)
    ended = 0
    for step in range(400):
        actions = rng.integers(native.single_action_space.n, size=n)
        oa, ra, ta, ua, ia = native.step(actions)
        ob, rb, tb, ub, ib = sync.step(actions)
        assert np.array_equal(oa, ob), step
        assert np.array_equal(ra, rb), step
        assert np.array_equal(ta, tb) and np.array_equal(ua, ub), step
        assert np.array_equal(ia["distance_error"], ib["distance_error"]), step
        assert np.array_equal(ia["phi_active"], ib["phi_active"]), step
        ended += int((ta | ua).sum())
    assert ended >= n, "every world ended an episode and was autoreset at least once"
    assert native.observation_space.shape == (n, len(abs_uav.task_spec(task)["state"]))


@needs_1x
def test_autoreset_is_next_step():
    env = abs_uav.AbsVectorEnv("climb", 2)
    env.reset(seed=0)
    for _ in range(200):
        obs, rewards, terminated, truncated, _ = env.step(np.array([1, 1]))
        ended = terminated | truncated
        if ended.any():
            break
    assert ended.any()
    actions = np.where(ended, 99, 1)  # an ended world's action is ignored: it is reset
    obs, rewards, terminated, truncated, info = env.step(actions)
    assert not terminated[ended].any() and not truncated[ended].any()
    assert (rewards[ended] == 0.0).all()
    assert (obs[ended, 0] == 90.0).all() and (info["in_view"][ended]).all()


@needs_1x
@pytest.mark.parametrize(
    "actions, message",
    [
        (np.array([0, np.nan]), r"actions\[1\].*not a finite number"),
        (np.array([0.5, 1.0]), r"actions\[0\].*not an integer"),
        (np.array([0, 3]), r"actions\[1\].*outside"),
        (np.array([-1, 0]), r"actions\[0\].*outside"),
        (np.array([0, 1, 2]), "shape"),
        (np.array([[0, 1]]), "shape"),
        (np.array(["a", "b"]), "integers"),
    ],
)
def test_bad_actions_raise_value_error_and_step_nothing(actions, message):
    env = abs_uav.AbsVectorEnv("climb", 2)
    first, _ = env.reset(seed=5)
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    again = abs_uav.AbsVectorEnv("climb", 2)
    again.reset(seed=5)
    assert np.array_equal(env.step(np.array([1, 2]))[0], again.step(np.array([1, 2]))[0])


@needs_1x
def test_bad_sizes_raise_value_error():
    with pytest.raises(ValueError, match="num_envs"):
        abs_uav.AbsVectorEnv("climb", 0)
    with pytest.raises(ValueError, match="num_envs"):
        abs_uav.AbsVectorEnv("climb", 10**9)
    with pytest.raises(ValueError, match="seed"):
        abs_uav.AbsVectorEnv("climb", 2).reset(seed=[1])


@needs_1x
def test_the_thread_split_changes_no_result():
    n = 32
    one = abs_uav.AbsVectorEnv("combined", n, threads=1)
    four = abs_uav.AbsVectorEnv("combined", n, threads=4)
    assert (one.threads, four.threads) == (1, 4), "the split is exercised"
    a, _ = one.reset(seed=3)
    b, _ = four.reset(seed=3)
    assert np.array_equal(a, b)
    rng = np.random.default_rng(8)
    for step in range(150):
        actions = rng.integers(24, size=n)
        x, y = one.step(actions), four.step(actions)
        for left, right in zip(x[:4], y[:4]):
            assert np.array_equal(left, right), step
    with pytest.raises(ValueError, match="threads"):
        abs_uav.AbsVectorEnv("climb", 2, threads=0)
