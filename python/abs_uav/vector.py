"""N ABS worlds as one Gymnasium 1.x ``VectorEnv``, stepped inside Rust in one call.

The worlds step in the native module with the interpreter's lock released, split over
``threads`` threads (default: every core; a thread gets at least 8 worlds, so small N step on
one) -- each world's episode is its own, so the split changes no result; observations, rewards and flags come back as NumPy arrays. Autoreset is Gymnasium
1.x's default, next-step: the ``step`` after a world's episode ends resets that world (its
action ignored) and reports reward 0, not terminated, not truncated. Seeding is
``SyncVectorEnv``'s over :class:`abs_uav.envs.AbsEnv`: ``reset(seed=s)`` seeds world ``i``
with ``s + i``, and every later reset of world ``i`` draws its world seed from world ``i``'s
own generator, so this environment and ``SyncVectorEnv`` over N single environments fly the
same episodes step for step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

import gymnasium
import numpy as np
from numpy.typing import NDArray
from gymnasium import spaces
from gymnasium.utils import seeding

from . import _native
from .envs import (
    observation_space,
    seed_value,
    sequence_list,
    settings_json,
    task_spec,
)

try:  # Gymnasium >= 1.1 names the autoreset mode.
    from gymnasium.vector import AutoresetMode

    _NEXT_STEP: Any = AutoresetMode.NEXT_STEP
except ImportError:  # Gymnasium 1.0: next-step autoreset is the only mode.
    _NEXT_STEP = "NextStep"

_MAJOR = int(gymnasium.__version__.split(".")[0])


if TYPE_CHECKING:
    _Base = gymnasium.vector.VectorEnv[NDArray[np.float64], NDArray[np.int64], NDArray[Any]]
else:  # Gymnasium 0.29's VectorEnv takes no type parameters (the class refuses it there).
    _Base = gymnasium.vector.VectorEnv


class AbsVectorEnv(_Base):
    """``num_envs`` worlds of one task, stepped natively (see the module's documentation)."""

    metadata = {"autoreset_mode": _NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        task: str,
        num_envs: int,
        world: Optional[Dict[str, Any]] = None,
        features: Optional[Dict[str, Any]] = None,
        sequence: Optional[Sequence[int]] = None,
        threads: Optional[int] = None,
    ) -> None:
        if _MAJOR < 1:
            raise RuntimeError(
                f"AbsVectorEnv follows Gymnasium 1.x's vector API; gymnasium {gymnasium.__version__} is installed"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
            raise ValueError(f"num_envs: an integer, got {type(num_envs).__name__}")
        if not 1 <= num_envs <= 4096:
            raise ValueError(f"num_envs: must be 1 to 4096, got {num_envs}")
        self.task = task
        spec = task_spec(task)
        self._native = _native.VectorEnv(
            task,
            int(num_envs),
            settings_json("world", world),
            settings_json("features", features),
            sequence_list(sequence),
            None if threads is None else int(threads),
        )
        self.num_envs = int(num_envs)
        #: The threads the worlds are stepped on (``threads``, or every core, at least 8 worlds
        #: a thread).
        self.threads: int = self._native.threads
        self._width = len(spec["state"])
        self._terms = spec["reward_terms"]
        self._actions = len(spec["actions"])
        self.single_observation_space = observation_space(self._native)
        self.single_action_space = spaces.Discrete(self._actions)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._generators: List[Optional[np.random.Generator]] = [None] * self.num_envs
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._started = False

    def _generator(self, index: int) -> np.random.Generator:
        generator = self._generators[index]
        if generator is None:
            generator, _ = seeding.np_random(None)
            self._generators[index] = generator
        return generator

    def _draw(self, index: int) -> int:
        return int(self._generator(index).integers(0, 2**63))

    def reset(
        self, *, seed: Optional[Any] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[NDArray[np.float64], Dict[str, Any]]:
        if options:
            raise ValueError("options: AbsVectorEnv takes no reset options")
        seeds: List[Any]
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [seed_value(seed) + index for index in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: one per environment ({self.num_envs}), got {len(seeds)}")
        world_seeds = []
        for index, value in enumerate(seeds):
            if value is None:
                world_seeds.append(self._draw(index))
            else:
                value = seed_value(value)
                self._generators[index], _ = seeding.np_random(value)
                world_seeds.append(value)
        output = self._native.reset(world_seeds)
        self._ended[:] = False
        self._started = True
        observations, _, _, _, infos = self._unpack(output)
        return observations, infos

    def step(
        self, actions: Any
    ) -> Tuple[NDArray[np.float64], NDArray[Any], NDArray[Any], NDArray[Any], Dict[str, Any]]:
        if not self._started:
            raise RuntimeError("step before reset: call reset() first")
        checked = self._checked(actions)
        seeds = [self._draw(index) if ended else 0 for index, ended in enumerate(self._ended)]
        output = self._native.step(checked.tobytes(), seeds)
        observations, rewards, terminated, truncated, infos = self._unpack(output)
        self._ended = terminated | truncated
        return observations, rewards, terminated, truncated, infos

    def _checked(self, actions: Any) -> NDArray[np.int64]:
        array = np.asarray(actions)
        if array.shape != (self.num_envs,):
            raise ValueError(f"actions: one per environment, shape ({self.num_envs},), got {array.shape}")
        kind = array.dtype.kind
        if kind == "f":
            bad = ~np.isfinite(array)
            if bad.any():
                index = int(np.flatnonzero(bad)[0])
                raise ValueError(f"actions[{index}]: {array[index]} is not a finite number")
            fractional = array != np.floor(array)
            if fractional.any():
                index = int(np.flatnonzero(fractional)[0])
                raise ValueError(f"actions[{index}]: {array[index]} is not an integer")
        elif kind not in "iu":
            raise ValueError(f"actions: integers, got dtype {array.dtype}")
        in_table = (array >= 0) & (array < self._actions)
        bad = ~in_table & ~self._ended
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise ValueError(f"actions[{index}]: {array[index]} is outside the action table 0..{self._actions}")
        return np.where(in_table, array, 0).astype("<i8")

    def _unpack(
        self, output: _native._VectorStep
    ) -> Tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], Dict[str, Any]]:
        obs, rewards, terminated, truncated, distance, radius, in_view, active = output
        n = self.num_envs
        observations = np.frombuffer(obs, dtype="<f8").reshape(n, self._width).copy()
        infos = {
            "distance_error": np.frombuffer(distance, dtype="<f8").copy(),
            "radius_error": np.frombuffer(radius, dtype="<f8").copy(),
            "in_view": np.frombuffer(in_view, dtype=np.uint8).astype(bool),
            "phi_active": np.frombuffer(active, dtype="<i8").reshape(n, self._terms).copy(),
        }
        mask = np.ones(n, dtype=bool)
        for key in list(infos):
            infos["_" + key] = mask
        return (
            observations,
            np.frombuffer(rewards, dtype="<f8").copy(),
            np.frombuffer(terminated, dtype=np.uint8).astype(bool),
            np.frombuffer(truncated, dtype=np.uint8).astype(bool),
            infos,
        )


def make_vec(task: str, num_envs: int, **kwargs: Any) -> AbsVectorEnv:
    """The native vector environment of ``task`` (the same as ``AbsVectorEnv(task, num_envs)``)."""
    return AbsVectorEnv(task, num_envs, **kwargs)


__all__ = ["AbsVectorEnv", "make_vec"]
