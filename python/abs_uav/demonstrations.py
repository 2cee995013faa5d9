"""Demonstration files (JSON, CSV or NPZ, as ``abs demo`` and the service take them) as NumPy
episodes, and as imitation's ``Trajectory`` objects for BC, GAIL, AIRL and MCE-IRL."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any, Dict, List, Optional, Union

import numpy as np
from numpy.typing import NDArray

from . import _native
from .envs import settings_json

#: The largest demonstration file read, bytes.
MAX_FILE_BYTES = 1 << 30


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstrated episode: ``obs`` (rows of the task's layout, px: one per action, or one
    more with the final observation), ``acts`` (action indices), ``in_view`` (per row, when
    the file records it)."""

    obs: NDArray[np.float64]
    acts: NDArray[np.int64]
    in_view: Optional[NDArray[np.bool_]]


@dataclasses.dataclass(frozen=True)
class Demonstrations:
    """A demonstration set: its task, name, source and episodes."""

    task: str
    name: str
    source: str
    episodes: List[Episode]


def read_demonstrations(path: Union[str, os.PathLike[str]], task: Optional[str] = None) -> Demonstrations:
    """The set in ``path`` (its format from the extension; CSV and NPZ need ``task``), checked
    as every reader of ABS checks it."""
    path = pathlib.Path(path)
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ValueError(f"demonstrations: {path} is {size} bytes, more than the {MAX_FILE_BYTES} read here")
    format = path.suffix.lstrip(".")
    name, set_name, source, episodes = _native.read_demonstrations(path.read_bytes(), format, task)
    out = []
    for states, width, actions, in_view in episodes:
        out.append(
            Episode(
                obs=np.frombuffer(states, dtype="<f8").reshape(-1, width).copy(),
                acts=np.frombuffer(actions, dtype="<i8").copy(),
                in_view=None if in_view is None else np.frombuffer(in_view, dtype=np.uint8).astype(bool),
            )
        )
    return Demonstrations(task=name, name=set_name, source=source, episodes=out)


def episode_features(episode: Episode, task: str, features: Optional[Dict[str, Any]] = None
) -> NDArray[np.float64]:
    """phi of every state row of ``episode`` (one row of phi per state), the lost state from the
    first row with a UGV out of view on, as the environments and the learner compute it; the
    default world's image height, and ``features`` the bins (the experiment config's
    ``features``)."""
    if episode.in_view is None:
        lost = np.zeros(len(episode.obs), dtype=np.uint8)
    else:
        lost = np.logical_or.accumulate(~episode.in_view).astype(np.uint8)
    states = np.ascontiguousarray(episode.obs, dtype="<f8")
    data = _native.features_of(task, states.tobytes(), lost.tobytes(), settings_json("features", features))
    return np.frombuffer(data, dtype="<f8").reshape(len(episode.obs), -1).copy()


def load_trajectories(
    path: Union[str, os.PathLike[str]],
    task: Optional[str] = None,
    weights: Any = None,
    features: Optional[Dict[str, Any]] = None,
    generated_seed: Optional[int] = None,
) -> List[Any]:
    """The set in ``path`` as imitation's ``Trajectory`` objects (``imitation.data.types``):
    ``obs`` with each episode's final observation, ``acts``, an empty info per step, and
    ``terminal`` when the episode ended by losing a UGV (the lost state absorbs). With
    ``weights`` (a reward vector w over phi, e.g. an ABS experiment's), ``TrajectoryWithRew``
    objects whose ``rews[t]`` is ``w . phi(obs[t + 1])``: the per-step reward ABS's learner is
    given for that step (its lost state's mass over the rest of the horizon aside). An episode
    saved without its final observation cannot be one (imitation needs it): a ``ValueError``
    says which.

    With ``generated_seed`` (the ``--seed`` of ``abs demo generate`` that made the set, 2018 for
    the bundled ``data/`` sets), ``TrajectoryWithRew`` objects whose ``rews`` are the
    environment's *true* reward (:mod:`abs_uav.envs`): each episode is flown again in its world
    (``demo_world_seed(generated_seed, i)``) and every state checked against the file's; a set
    that this seed did not make raises ``ValueError`` at the first state that differs."""
    from imitation.data.types import Trajectory, TrajectoryWithRew

    features_settings = features
    demonstrations = read_demonstrations(path, task)
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.ndim != 1 or not np.all(np.isfinite(weights)):
            raise ValueError("weights: one finite value per entry of phi")
    if weights is not None and generated_seed is not None:
        raise ValueError("weights, generated_seed: one reward at a time")
    env: Any = None
    if generated_seed is not None:
        import gymnasium

        from .envs import IDS

        env = gymnasium.make(IDS[demonstrations.task], features=features_settings).unwrapped
    trajectories: List[Any] = []
    for index, episode in enumerate(demonstrations.episodes):
        if len(episode.obs) != len(episode.acts) + 1:
            raise ValueError(
                f"episodes[{index}]: {len(episode.obs)} states for {len(episode.acts)} actions; imitation's "
                "Trajectory needs each episode's final observation (write the set with abs demo generate, "
                "or convert it to NPZ with its final observations)"
            )
        lost = episode.in_view is not None and not bool(episode.in_view[-1])
        common = dict(obs=episode.obs, acts=episode.acts, infos=np.array([{} for _ in episode.acts]), terminal=lost)
        if env is not None and generated_seed is not None:
            trajectories.append(TrajectoryWithRew(**common, rews=_true_rewards(env, episode, generated_seed, index)))
            continue
        if weights is None:
            trajectories.append(Trajectory(**common))
            continue
        phi = episode_features(episode, demonstrations.task, features_settings)
        if phi.shape[1] != len(weights):
            raise ValueError(f"weights: {len(weights)} values, but phi has {phi.shape[1]} entries")
        trajectories.append(TrajectoryWithRew(**common, rews=phi[1:] @ weights))
    return trajectories


def _true_rewards(env: Any, episode: Episode, generated_seed: int, index: int) -> NDArray[np.float64]:
    from . import demo_world_seed

    obs, _ = env.reset(seed=demo_world_seed(generated_seed, index))
    rewards = np.empty(len(episode.acts), dtype=np.float64)
    for step, action in enumerate(episode.acts):
        if not np.array_equal(obs, episode.obs[step]):
            raise ValueError(
                f"episodes[{index}], step {step}: the file's state is not the one world "
                f"demo_world_seed({generated_seed}, {index}) gives; was the set made by abs demo generate "
                f"--seed {generated_seed}?"
            )
        obs, rewards[step], _, _, _ = env.step(int(action))
    if not np.array_equal(obs, episode.obs[-1]):
        raise ValueError(f"episodes[{index}]: the final state differs from the replayed world's")
    return rewards
