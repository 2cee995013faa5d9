"""The Gymnasium environments: the checker, the spaces, determinism against the Rust world,
the reward and info as documented, and bad input."""

import math
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import abs_uav
from abs_uav.envs import IDS

TASKS = list(IDS)


@pytest.mark.parametrize("task", TASKS)
def test_check_env_passes(task):
    env = gymnasium.make(IDS[task], render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize("task", TASKS)
def test_spaces_are_the_tasks_and_every_observation_lies_in_its_box(task):
    env = gymnasium.make(IDS[task])
    spec = abs_uav.task_spec(task)
    assert env.action_space == gymnasium.spaces.Discrete(len(spec["actions"]))
    assert env.observation_space.shape == (len(spec["state"]),)
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    for episode in range(6):
        obs, _ = env.reset(seed=episode)
        assert env.observation_space.contains(obs), obs
        while True:
            obs, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            assert env.observation_space.contains(obs), (obs, info)
            if terminated or truncated:
                ends["terminated" if terminated else "truncated"] += 1
                break
    assert sum(ends.values()) == 6


@pytest.mark.parametrize("task", TASKS)
def test_the_rust_worlds_demonstrations_replay_to_the_same_states(task, demos):
    """Reset on each episode's world seed and fly its actions: every state is the file's, bit
    for bit; the episode truncates at the horizon exactly when the file ends."""
    _, seed, document = demos[task]
    env = gymnasium.make(IDS[task]).unwrapped
    episodes = document["episodes"]
    assert len(episodes) == 2
    for index, episode in enumerate(episodes):
        obs, _ = env.reset(seed=abs_uav.demo_world_seed(seed, index))
        states, actions = episode["states"], episode["actions"]
        assert obs.tolist() == states[0]
        for step, action in enumerate(actions):
            obs, _, terminated, truncated, _ = env.step(action)
            assert obs.tolist() == states[step + 1], f"episode {index} step {step}"
            last = step == len(actions) - 1
            assert truncated == (last and not terminated)


def test_reset_with_a_seed_is_deterministic_and_unseeded_resets_follow_np_random():
    env = gymnasium.make("abs/Combined-v0").unwrapped
    first, _ = env.reset(seed=42)
    again, _ = env.reset(seed=42)
    assert np.array_equal(first, again)
    a = [env.reset()[0] for _ in range(3)]
    env.reset(seed=42)
    b = [env.reset()[0] for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], a[1])


def test_a_fixed_sequence_is_flown_from_make_or_from_reset_options():
    fixed = gymnasium.make("abs/Combined-v0", sequence=[1, 2, 3, 4]).unwrapped
    other = gymnasium.make("abs/Combined-v0").unwrapped
    a, _ = fixed.reset(seed=9)
    b, _ = other.reset(seed=9, options={"sequence": [1, 2, 3, 4]})
    assert np.array_equal(a, b)
    steps = 0
    while True:
        x, y = fixed.step(steps % 24), other.step(steps % 24)
        assert np.array_equal(x[0], y[0]) and x[2:4] == y[2:4]
        steps += 1
        if x[2] or x[3]:
            break
    assert steps > 1
    with pytest.raises(ValueError, match="sequence"):
        gymnasium.make("abs/Climb-v0", sequence=[1, 2, 3, 4])


@pytest.mark.parametrize("task", TASKS)
def test_reward_and_info_are_as_documented(task):
    env = gymnasium.make(IDS[task]).unwrapped
    spec = abs_uav.task_spec(task)
    terms = spec["reward_terms"]
    half_height = 180.0
    obs, info = env.reset(seed=3)
    assert info["phi_active"].shape == (terms,)
    rng = np.random.default_rng(1)
    lost_seen = False
    for episode in range(4):
        env.reset(seed=100 + episode)
        while True:
            obs, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            phi = env.features()
            assert phi.shape == (env.feature_dimension,)
            assert np.flatnonzero(phi).tolist() == info["phi_active"].tolist()
            if terminated:
                lost_seen = True
                assert info["lost"] and not info["in_view"]
                left = env.horizon - info["step"] + 1
                assert reward == -terms * left
                break
            assert info["in_view"] and not info["lost"]
            ra_i = obs[spec["state"].index("ra_i")] if "ra_i" in spec["state"] else None
            cost = 0.0
            if task in ("fixed-altitude", "combined"):
                cost += min(1.0, info["distance_error"] / half_height)
            if task in ("climb", "descend", "combined"):
                cost += min(1.0, math.sqrt(info["radius_error"]) / ra_i)
            assert reward == pytest.approx(-cost, abs=1e-12)
            if truncated:
                assert info["step"] == env.horizon
                break
    if task in ("fixed-altitude", "combined"):
        assert lost_seen, "random flights lose the group on these tasks"


def test_render_draws_the_camera_image():
    env = gymnasium.make("abs/Combined-v0", render_mode="rgb_array")
    env.reset(seed=1)
    image = env.render()
    assert image.shape == (360, 640, 3) and image.dtype == np.uint8
    # The cyan cross of the UAV's centre sits at (cx, cy) = the image centre at a reset.
    assert image[180, 320].tolist() == [80, 230, 230]
    assert len(np.unique(image.reshape(-1, 3), axis=0)) >= 5


@pytest.mark.parametrize(
    "action, message",
    [
        (float("nan"), "not a finite number"),
        (float("inf"), "not a finite number"),
        (2.5, "not an integer"),
        (3, "outside the action table"),
        (-1, "outside the action table"),
        (np.array([0, 1]), "shape"),
        ("up", "an integer"),
        (None, "an integer"),
    ],
)
def test_bad_actions_raise_value_error_naming_the_action(action, message):
    env = gymnasium.make("abs/Climb-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)
    # Nothing was stepped: the episode goes on from the reset.
    assert env.step(1)[4]["step"] == 1


def test_bad_settings_and_seeds_raise_value_error_naming_the_field():
    with pytest.raises(ValueError, match="world.camera.width"):
        abs_uav.AbsEnv("climb", world={"camera": {"width": float("nan")}})
    with pytest.raises(ValueError, match="world.camera.width"):
        abs_uav.AbsEnv("climb", world={"camera": {"width": 1e9}})
    with pytest.raises(ValueError, match="world.*nosuch"):
        abs_uav.AbsEnv("climb", world={"nosuch": 1})
    with pytest.raises(ValueError, match="features.distance_bins"):
        abs_uav.AbsEnv("combined", features={"distance_bins": 0})
    with pytest.raises(ValueError, match="task"):
        abs_uav.AbsEnv("hover")
    with pytest.raises(ValueError, match="sequence"):
        abs_uav.AbsEnv("combined", sequence=[1, 2, 3])
    with pytest.raises(ValueError, match="sequence"):
        abs_uav.AbsEnv("combined", sequence=[1, 2, 3, 9])
    env = abs_uav.AbsEnv("combined")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=2**64)
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=1, options={"speed": 2})
    with pytest.raises(RuntimeError, match="reset"):
        abs_uav.AbsEnv("climb").step(0)


def test_stepping_past_the_end_asks_for_a_reset():
    env = abs_uav.AbsEnv("climb")
    env.reset(seed=0)
    for _ in range(env.horizon):
        *_, terminated, truncated, _ = env.step(1)
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step(1)


@pytest.mark.parametrize("task", TASKS)
def test_demonstration_files_read_as_the_rust_side_wrote_them(task, demos, abs_bin, tmp_path):
    path, _, document = demos[task]
    read = abs_uav.read_demonstrations(path)
    assert read.task == task and len(read.episodes) == len(document["episodes"])
    for episode, expected in zip(read.episodes, document["episodes"]):
        assert episode.obs.tolist() == expected["states"]
        assert episode.acts.tolist() == expected["actions"]
    # The same set as CSV reads the same (the task named, as the format does not carry it).
    from conftest import run_abs

    csv = tmp_path / f"{task}.csv"
    run_abs(abs_bin, "demo", "convert", str(path), str(csv))
    again = abs_uav.read_demonstrations(csv, task=task)
    assert [e.acts.tolist() for e in again.episodes] == [e.acts.tolist() for e in read.episodes]
    with pytest.raises(ValueError, match="task"):
        abs_uav.read_demonstrations(csv)


def test_a_bad_demonstration_file_is_a_value_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"task": "climb", "episodes": [{"states": [[1, 2]], "actions": [7]}]}')
    with pytest.raises(ValueError, match="demonstrations"):
        abs_uav.read_demonstrations(bad)
    text = tmp_path / "bad.txt"
    text.write_text("x")
    with pytest.raises(ValueError, match="format"):
        abs_uav.read_demonstrations(text)


def test_demonstrations_load_as_imitation_trajectories_that_its_bc_trains_on(demos):
    types = pytest.importorskip("imitation.data.types")
    path, _, document = demos["climb"]
    trajectories = abs_uav.load_trajectories(path)
    assert all(isinstance(t, types.Trajectory) for t in trajectories)
    assert [t.obs.tolist() for t in trajectories] == [e["states"] for e in document["episodes"]]
    assert [t.acts.tolist() for t in trajectories] == [e["actions"] for e in document["episodes"]]
    assert not any(t.terminal for t in trajectories)
    from imitation.algorithms import bc
    from imitation.data import rollout

    env = gymnasium.make("abs/Climb-v0")
    transitions = rollout.flatten_trajectories(trajectories)
    trainer = bc.BC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        demonstrations=transitions,
        rng=np.random.default_rng(0),
    )
    trainer.train(n_epochs=1)
    result = abs_uav.evaluate(lambda obs: int(trainer.policy.predict(obs, deterministic=True)[0]), "climb", cases=1)
    assert result["agent"]["pooled"]["steps"] == 120


def test_a_set_saved_in_imitations_current_format_loads_without_the_npz_deprecation(demos, tmp_path):
    serialize = pytest.importorskip("imitation.data.serialize")
    import warnings

    path, _, document = demos["combined"]
    out = tmp_path / "imitation"
    abs_uav.datasets.save_imitation(path, out)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        loaded = serialize.load(out)
    assert [t.obs.tolist() for t in loaded] == [e["states"] for e in document["episodes"]]
    assert [t.acts.tolist() for t in loaded] == [e["actions"] for e in document["episodes"]]


def test_a_set_as_a_minari_dataset_recovers_the_registered_environment(demos, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    path, seed, document = demos["climb"]
    dataset = abs_uav.datasets.to_minari(path, "abs/climb-demo-v0")
    dataset = minari.load_dataset("abs/climb-demo-v0")
    episodes = list(dataset.iterate_episodes())
    assert [e.observations.tolist() for e in episodes] == [e["states"] for e in document["episodes"]]
    assert [e.actions.tolist() for e in episodes] == [e["actions"] for e in document["episodes"]]
    assert all(e.truncations[-1] and not e.terminations.any() for e in episodes)
    env = dataset.recover_environment()
    assert env.spec.id == "abs/Climb-v0"
    obs, _ = env.reset(seed=abs_uav.demo_world_seed(seed, 0))
    assert obs.tolist() == document["episodes"][0]["states"][0]


def test_trajectories_with_rewards_carry_the_learners_w_phi_of_each_next_state(demos):
    types = pytest.importorskip("imitation.data.types")
    path, seed, document = demos["combined"]
    env = gymnasium.make("abs/Combined-v0").unwrapped
    weights = np.sin(np.arange(env.feature_dimension) * 0.37)
    trajectories = abs_uav.load_trajectories(path, weights=weights)
    assert all(isinstance(t, types.TrajectoryWithRew) for t in trajectories)
    for index, trajectory in enumerate(trajectories):
        env.reset(seed=abs_uav.demo_world_seed(seed, index))
        for step, action in enumerate(trajectory.acts):
            env.step(int(action))
            assert trajectory.rews[step] == env.features() @ weights, (index, step)
    with pytest.raises(ValueError, match="weights"):
        abs_uav.load_trajectories(path, weights=weights[:-1])
    with pytest.raises(ValueError, match="weights"):
        abs_uav.load_trajectories(path, weights=np.full(env.feature_dimension, np.nan))


def test_episode_features_are_the_environments_phi(demos):
    path, seed, _ = demos["fixed-altitude"]
    read = abs_uav.read_demonstrations(path)
    env = gymnasium.make("abs/FixedAltitude-v0").unwrapped
    phi = abs_uav.episode_features(read.episodes[0], "fixed-altitude")
    env.reset(seed=abs_uav.demo_world_seed(seed, 0))
    assert np.array_equal(phi[0], env.features())
    for step, action in enumerate(read.episodes[0].acts[:50]):
        env.step(int(action))
        assert np.array_equal(phi[step + 1], env.features()), step


def test_demo_world_seed_refuses_what_is_no_seed():
    with pytest.raises(ValueError, match="seed"):
        abs_uav.demo_world_seed(-1, 0)
    with pytest.raises(ValueError, match="index"):
        abs_uav.demo_world_seed(1, -1)
    assert abs_uav.demo_world_seed(5, 0) < 2**63


def test_a_panic_in_the_native_module_is_a_runtime_error_and_the_interpreter_goes_on():
    with pytest.raises(RuntimeError, match="internal error: boom"):
        abs_uav._native._panic_at_the_boundary("boom")
    env = abs_uav.AbsEnv("climb")
    assert env.reset(seed=1)[0].shape == (2,)


def test_a_generated_set_carries_the_true_reward_when_its_seed_is_given(demos):
    types = pytest.importorskip("imitation.data.types")
    path, seed, document = demos["combined"]
    trajectories = abs_uav.load_trajectories(path, generated_seed=seed)
    assert all(isinstance(t, types.TrajectoryWithRew) for t in trajectories)
    env = gymnasium.make("abs/Combined-v0")
    for index, trajectory in enumerate(trajectories):
        env.reset(seed=abs_uav.demo_world_seed(seed, index))
        rewards = [env.step(int(action))[1] for action in trajectory.acts]
        assert trajectory.rews.tolist() == rewards
        assert (trajectory.rews <= 0).all() and (trajectory.rews >= -2 * len(trajectory.acts)).all()
    with pytest.raises(ValueError, match=r"episodes\[0\], step 0: .*--seed 8"):
        abs_uav.load_trajectories(path, generated_seed=seed + 1)
    with pytest.raises(ValueError, match="one reward at a time"):
        abs_uav.load_trajectories(path, weights=[1.0], generated_seed=seed)


def _longest_stall_while(call, seconds=0.6):
    """Run ``call`` over and over on another thread for about ``seconds``, the main thread
    counting meanwhile: the longest the main thread went without a turn while a call was under
    way, and the shortest one call took. A call that held the interpreter's lock would stall the
    main thread for its whole length. (What a call returns is freed after its end is taken.)"""
    import threading
    import time

    windows = []
    failures = []
    stop = threading.Event()

    def worker():
        try:
            while not stop.is_set():
                start = time.perf_counter()
                result = call()
                windows.append((start, time.perf_counter()))
                del result
        except BaseException as error:  # handed to the main thread
            failures.append(error)

    thread = threading.Thread(target=worker)
    thread.start()
    end = time.perf_counter() + seconds
    last = time.perf_counter()
    gaps = []
    while thread.is_alive() and (time.perf_counter() < end or not windows):
        now = time.perf_counter()
        if now - last > 0.001:
            gaps.append((last, now))
        last = now
    stop.set()
    thread.join()
    if failures:
        raise failures[0]
    stall = max(
        (min(b, d) - max(a, c) for a, b in gaps for c, d in windows if min(b, d) > max(a, c)),
        default=0.0,
    )
    return stall, min(d - c for c, d in windows)


def test_long_native_calls_release_the_interpreter():
    # A thread waiting for the lock gets it after the switch interval (5 ms by default), which
    # bounds the stall a releasing call can cause at its ends; at 0.5 ms a call of 5 ms or more
    # tells a released lock (stalls of about a millisecond) from a held one (the whole call),
    # however fast the machine runs the call.
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        _native_calls_release_the_interpreter()
    finally:
        sys.setswitchinterval(interval)


def _native_calls_release_the_interpreter():
    # The measure itself: a builtin that keeps the lock stalls the main thread throughout.
    stall, call = _longest_stall_while(lambda: sum(range(2_000_000)), seconds=0.3)
    assert stall > call / 2, f"a call holding the lock stalled the main thread only {stall:.3f} s"
    # phi of 300,000 combined rows, and a vector environment of 4,096 worlds: each call long
    # enough that holding the lock through it would show.
    width = len(abs_uav.task_spec("combined")["state"])
    rows = 300_000
    states = np.tile(np.array([320.0, 180.0, 320.0, 180.0, 90.0, 90.0])[:width], rows).astype("<f8").tobytes()
    lost = bytes(rows)
    stall, call = _longest_stall_while(lambda: abs_uav._native.features_of("combined", states, lost, None))
    assert call > 0.005, f"the call took {call:.3f} s: too short to tell"
    assert stall < call / 2, f"the main thread stalled {stall:.3f} s during a {call:.3f} s call"
    stall, call = _longest_stall_while(lambda: abs_uav._native.VectorEnv("combined", 4096, None, None, None, 1))
    assert call > 0.005, f"the call took {call:.3f} s: too short to tell"
    assert stall < call / 2, f"the main thread stalled {stall:.3f} s during a {call:.3f} s call"


def test_features_of_bounds_its_output_and_names_a_bad_row():
    dimension = abs_uav.task_spec("climb")["default_feature_dimension"]
    rows = (256 << 20) // (8 * dimension) + 1
    with pytest.raises(ValueError, match="fewer rows"):
        abs_uav._native.features_of("climb", bytes(16 * rows), bytes(rows), None)
    bad = np.array([[100.0, 50.0], [np.nan, 50.0]], dtype="<f8").tobytes()
    with pytest.raises(ValueError, match=r"states\[1\]\[0\]: not a finite number"):
        abs_uav._native.features_of("climb", bad, bytes(2), None)


def test_every_native_entry_point_turns_bad_input_into_a_value_error():
    with pytest.raises(ValueError):
        abs_uav._native.features_of("nope", b"", b"", None)
    with pytest.raises(ValueError):
        abs_uav._native.VectorEnv("climb", 0, None, None, None, None)
    with pytest.raises(ValueError):
        abs_uav._native.NativePolicy(b"not a policy")
