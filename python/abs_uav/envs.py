"""The four ABS tasks as Gymnasium environments.

Each environment is one world of the Rust simulator (``abs_core::sim::World``, rapier
physics), stepped through the learner's own environment so that termination is exactly the
learner's: a step that leaves a UGV outside the image enters the absorbing lost state and
*terminates*; reaching the task's horizon *truncates*.

Observation
    The task's Table I state in image pixels, in the task's layout (``fixed-altitude``:
    ``cx, cy, ugv_x, ugv_y``; ``climb``/``descend``: ``ra_i, ra_a``; ``combined``: all six), as
    float64 -- the values a demonstration row records, to the last bit.
Action
    ``Discrete(n)`` over the task's action table (8, 3, 3, 24), numbered as everywhere in ABS.
Reward (the true objective, for RL baselines)
    Minus the task's tracking errors, normalised and each clipped to 1: the distance between
    the UAV's centre and the whole group's true centre in half image heights (fixed-altitude,
    combined) and ``|ra_a - ra_i| / ra_i`` (climb, descend, combined). A step that loses a UGV
    gets the worst in-view reward (``-terms``) for every step left in the horizon, itself
    included -- the undiscounted analogue of the learner's absorbing lost state -- so losing
    the group early never pays.
Info
    ``distance_error`` (px) and ``radius_error`` (px^2) as the evaluation measures them,
    ``in_view``, ``lost``, ``step``, and ``phi_active``: the active entries of the feature
    vector phi(s) (one per block the task owns; the lost bits when lost), so Python IRL code
    can build a reward ``w . phi(s)`` of its own; ``env.unwrapped.features()`` gives phi whole.
Seeds
    ``reset(seed=s)`` flies world seed ``s`` with its top bit cleared (the training half of the
    seed space: test cases are reached only through :func:`abs_uav.evaluate`);
    ``reset()`` draws the next world seed from ``self.np_random``.
"""

from __future__ import annotations

import json
import math
from typing import Any, Dict, List, Optional, Sequence, SupportsFloat, Tuple, Union

import gymnasium
import numpy as np
from numpy.typing import NDArray
from gymnasium import spaces

from . import _native

#: The Gymnasium ids, by task name.
IDS = {
    "fixed-altitude": "abs/FixedAltitude-v0",
    "climb": "abs/Climb-v0",
    "descend": "abs/Descend-v0",
    "combined": "abs/Combined-v0",
}

_SEED_LIMIT = 2**64


def task_spec(task: str) -> Dict[str, Any]:
    """The task's state layout, action names, horizon and reward terms."""
    spec: Dict[str, Any] = json.loads(_native.task_spec(task))
    return spec


def settings_json(name: str, value: Any) -> Optional[str]:
    """A settings mapping as the JSON the native module reads (``None`` stays ``None``)."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError(f"{name}: a mapping of settings, got {type(value).__name__}")
    _finite(value, name)
    try:
        return json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: {error}") from None


def _finite(value: Any, path: str) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _finite(item, f"{path}.{key}")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _finite(item, f"{path}[{index}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{path}: {value} is not a finite number")


def sequence_list(value: Any, field: str = "sequence") -> Optional[List[int]]:
    """Four pattern numbers 1-4 as a list of ints (``None`` stays ``None``)."""
    if value is None:
        return None
    try:
        numbers = [_integer(number, f"{field}[{index}]") for index, number in enumerate(value)]
    except TypeError:
        raise ValueError(f"{field}: four pattern numbers (1-4)") from None
    return numbers


def _integer(value: Any, field: str) -> int:
    array = np.asarray(value)
    if array.shape not in ((), (1,)):
        raise ValueError(f"{field}: one integer, got an array of shape {array.shape}")
    array = array.reshape(())
    kind = array.dtype.kind
    if kind in "iu":
        return int(array.item())
    if kind == "f":
        number = float(array)
        if not math.isfinite(number):
            raise ValueError(f"{field}: {number} is not a finite number")
        if number != int(number):
            raise ValueError(f"{field}: {number} is not an integer")
        return int(number)
    raise ValueError(f"{field}: an integer, got {type(value).__name__}")


def action_index(action: Any, count: int, field: str = "action") -> int:
    """A checked action index: one finite integer in ``0..count``."""
    index = _integer(action, field)
    if not 0 <= index < count:
        raise ValueError(f"{field}: {index} is outside the action table 0..{count}")
    return index


def seed_value(seed: Any) -> int:
    """A checked world seed: an integer in ``0 .. 2**64``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed: an integer, got {type(seed).__name__}")
    value = int(seed)
    if not 0 <= value < _SEED_LIMIT:
        raise ValueError(f"seed: must be 0 to 2**64 - 1, got {value}")
    return value


def observation_space(native: Union[_native.Env, _native.VectorEnv]) -> spaces.Box:
    low, high = native.bounds()
    return spaces.Box(np.array(low), np.array(high), dtype=np.float64)


class AbsEnv(gymnasium.Env[NDArray[np.float64], np.int64]):
    """One ABS task as a Gymnasium environment (see the module's documentation)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        task: str = "combined",
        world: Optional[Dict[str, Any]] = None,
        features: Optional[Dict[str, Any]] = None,
        sequence: Optional[Sequence[int]] = None,
        render_mode: Optional[str] = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.task = task
        self._spec = task_spec(task)
        self._native = _native.Env(
            task, settings_json("world", world), settings_json("features", features), sequence_list(sequence)
        )
        self.observation_space = observation_space(self._native)
        self.action_space: spaces.Discrete[np.int64] = spaces.Discrete(len(self._spec["actions"]))
        self.render_mode = render_mode
        self.horizon = self._spec["horizon"]
        self.state_names = tuple(self._spec["state"])
        self.action_names = tuple(self._spec["actions"])
        self.feature_dimension = self._native.feature_dimension()

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[NDArray[np.float64], Dict[str, Any]]:
        if seed is not None:
            seed = seed_value(seed)
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"sequence"}
        if unknown:
            raise ValueError(f"options: unknown option(s) {sorted(unknown)}; the one option is 'sequence'")
        world_seed = seed if seed is not None else int(self.np_random.integers(0, 2**63))
        sequence = sequence_list(options.get("sequence"), "options.sequence")
        observation = np.array(self._native.reset(world_seed, sequence), dtype=np.float64)
        return observation, self._info()

    def step(self, action: Any) -> Tuple[NDArray[np.float64], SupportsFloat, bool, bool, Dict[str, Any]]:
        index = action_index(action, int(self.action_space.n))
        observation, reward, terminated, truncated, info = self._native.step(index)
        return np.array(observation, dtype=np.float64), float(reward), terminated, truncated, self._info(info)

    def _info(self, info: Optional[_native._StepInfo] = None) -> Dict[str, Any]:
        distance, radius, in_view, lost, step, active = info or self._native.info()
        return {
            "distance_error": distance,
            "radius_error": radius,
            "in_view": in_view,
            "lost": lost,
            "step": step,
            "phi_active": np.array(active, dtype=np.int64),
        }

    def features(self) -> NDArray[np.float64]:
        """phi of the current state (its length is ``feature_dimension``)."""
        return np.array(self._native.features(), dtype=np.float64)

    def render(self) -> Optional[NDArray[np.uint8]]:  # type: ignore[override]
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: make the environment with render_mode='rgb_array'")
            return None
        height, width, pixels = self._native.render()
        return np.frombuffer(pixels, dtype=np.uint8).reshape(height, width, 3).copy()


def register() -> None:
    """Register the four ids (done on ``import abs_uav``; safe to call again)."""
    for task, env_id in IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="abs_uav.envs:AbsEnv",
            kwargs={"task": task},
            max_episode_steps=task_spec(task)["horizon"],
        )
