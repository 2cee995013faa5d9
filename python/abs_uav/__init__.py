"""ABS (Apprenticeship Bootstrapping) from Python.

- ``gymnasium.make("abs/Combined-v0")`` (and ``abs/FixedAltitude-v0``, ``abs/Climb-v0``,
  ``abs/Descend-v0``): the UAV world of each task, registered on import (:mod:`abs_uav.envs`);
- :class:`AbsVectorEnv`: N worlds stepped inside Rust in one call (:mod:`abs_uav.vector`);
- :func:`evaluate`: any agent scored on ABS's test cases, beside the demonstrator;
- :func:`load_policy`: an ABS policy file as a callable;
- :func:`read_demonstrations`, :func:`load_trajectories`: demonstration files as NumPy episodes
  and as imitation's ``Trajectory`` objects;
- :class:`Client`: the experiment service (``abs up``) from Python.
"""

from typing import Any

from . import _native, datasets
from .client import Client, ServiceError
from .demonstrations import Demonstrations, Episode, episode_features, load_trajectories, read_demonstrations
from .envs import IDS, AbsEnv, register, seed_value, task_spec
from .evaluation import evaluate
from .policy import Policy, load_policy

register()


def demo_world_seed(seed: int, index: int) -> int:
    """The world seed of episode ``index`` of the set ``abs demo generate --seed SEED`` writes:
    ``env.reset(seed=demo_world_seed(S, i))`` and that episode's actions fly its states."""
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 2**64:
        raise ValueError(f"index: an episode's index, 0 to 2**64 - 1, got {index!r}")
    return _native.demo_world_seed(seed_value(seed), index)


def __getattr__(name: str) -> Any:
    if name in ("AbsVectorEnv", "make_vec"):
        from . import vector

        return getattr(vector, name)
    raise AttributeError(f"module 'abs_uav' has no attribute {name!r}")


__all__ = [
    "IDS",
    "AbsEnv",
    "AbsVectorEnv",
    "Client",
    "Demonstrations",
    "Episode",
    "Policy",
    "demo_world_seed",
    "episode_features",
    "evaluate",
    "load_policy",
    "load_trajectories",
    "make_vec",
    "read_demonstrations",
    "register",
    "ServiceError",
    "task_spec",
]
