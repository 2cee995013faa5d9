"""Demonstrations in the dataset formats the field loads: imitation's current format (a
Hugging Face ``datasets`` directory, what ``imitation.data.serialize.load`` reads) and a Minari
dataset whose ``recover_environment()`` is the task's registered environment.

Both are written by the libraries' own savers from the episodes ABS's readers check, so they
need imitation (respectively minari 0.5) installed.
"""

from __future__ import annotations

import os
from typing import Any, List, Optional, Union

from .demonstrations import load_trajectories, read_demonstrations
from .envs import IDS


def save_imitation(
    path: Union[str, os.PathLike[str]], out: Union[str, os.PathLike[str]], task: Optional[str] = None
) -> List[Any]:
    """Write the set in ``path`` to the directory ``out`` in imitation's current format; returns
    the trajectories written."""
    from imitation.data import serialize

    trajectories = load_trajectories(path, task)
    serialize.save(out, trajectories)
    return trajectories


def to_minari(
    path: Union[str, os.PathLike[str]],
    dataset_id: str,
    task: Optional[str] = None,
    author: Optional[str] = None,
) -> Any:
    """The set in ``path`` as a new local Minari dataset ``dataset_id`` (in minari's data
    directory, ``MINARI_DATASETS_PATH``; Arrow storage, minari's ``arrow`` extra), with the
    task's environment (``abs/Climb-v0``, ...) as its environment spec. Demonstration files record no rewards: every step's reward is
    stored as 0 (the dataset's description says so); ``recover_environment()`` gives the
    environment whose true reward an agent can be scored on. An episode ends terminated when
    it ended by losing a UGV, truncated otherwise."""
    import gymnasium
    import minari
    from minari.data_collector import EpisodeBuffer

    demonstrations = read_demonstrations(path, task)
    buffers: List[Any] = []
    for index, episode in enumerate(demonstrations.episodes):
        steps = len(episode.acts)
        if len(episode.obs) != steps + 1:
            raise ValueError(
                f"episodes[{index}]: {len(episode.obs)} states for {steps} actions; a Minari episode needs "
                "its final observation"
            )
        lost = episode.in_view is not None and not bool(episode.in_view[-1])
        terminations = [False] * steps
        truncations = [False] * steps
        if steps:
            terminations[-1] = lost
            truncations[-1] = not lost
        buffers.append(
            EpisodeBuffer(
                id=index,
                observations=list(episode.obs),
                actions=list(episode.acts),
                rewards=[0.0] * steps,
                terminations=terminations,
                truncations=truncations,
            )
        )
    env_id = IDS[demonstrations.task]
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=gymnasium.spec(env_id),
        algorithm_name=f"ABS demonstrations ({demonstrations.source})",
        author=author,
        data_format="arrow",
        description=(
            f"{demonstrations.name}: {len(buffers)} {demonstrations.task} demonstrations exported by abs_uav; "
            "rewards are not recorded in demonstrations and are stored as 0"
        ),
    )


