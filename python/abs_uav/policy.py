"""ABS policy files (``policy.safetensors``, as ``abs train`` and the service write them) as
callables from an observation to an action; the network runs in Rust, no torch needed."""

from __future__ import annotations

import os
from typing import Any, Dict, List, Union

import numpy as np
from numpy.typing import NDArray

from . import _native

#: The largest policy file read, bytes.
MAX_POLICY_BYTES = 64 * 1024 * 1024


def _state(observation: Any) -> List[float]:
    array = np.asarray(observation, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"observation: one state row, got an array of shape {array.shape}")
    return [float(value) for value in array]


class Policy:
    """A greedy policy: ``policy(obs)`` is the action with the largest Q-value (the first of
    equal ones, as the learner's), ``policy.q_values(obs)`` the Q-values; ``obs`` is the raw
    state in the task's layout, as :class:`abs_uav.envs.AbsEnv` observes it."""

    def __init__(self, data: bytes) -> None:
        self._native = _native.NativePolicy(bytes(data))
        self.task: str = self._native.task

    @classmethod
    def load(cls, path: Union[str, os.PathLike[str]]) -> "Policy":
        size = os.path.getsize(path)
        if size > MAX_POLICY_BYTES:
            raise ValueError(f"policy: {path} is {size} bytes, more than the {MAX_POLICY_BYTES} a policy file may be")
        with open(path, "rb") as file:
            return cls(file.read())

    @property
    def provenance(self) -> Dict[str, Any]:
        import json

        provenance: Dict[str, Any] = json.loads(self._native.provenance)
        return provenance

    def q_values(self, observation: Any) -> NDArray[np.float32]:
        return np.array(self._native.q_values(_state(observation)), dtype=np.float32)

    def __call__(self, observation: Any) -> int:
        return self._native.act(_state(observation))

    def __repr__(self) -> str:
        return f"Policy(task={self.task!r})"


def load_policy(path: Union[str, os.PathLike[str]]) -> Policy:
    """The policy file at ``path``."""
    return Policy.load(path)
