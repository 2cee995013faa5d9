"""The native module (``python/src``, Rust): the ABS world, its evaluation and policy files.

The package wraps these in Gymnasium's classes; code outside the package should use those.
Settings cross as JSON text, number arrays as little-endian ``bytes`` (numpy reads them
without a copy). Every function raises ``ValueError`` naming the field it refuses, and
``RuntimeError`` for a fault inside (never a crash of the interpreter).
"""

import builtins
from collections.abc import Callable, Sequence
from typing import final

__all__ = [
    "Env",
    "NativePolicy",
    "VectorEnv",
    "_panic_at_the_boundary",
    "demo_world_seed",
    "evaluate",
    "features_of",
    "read_demonstrations",
    "task_spec",
    "world_steps_per_second",
]

# The shapes below are names for type checkers only (the module has no such objects).

#: ``(distance_error, radius_error, in_view, lost, step, active φ entries)``.
_StepInfo = tuple[float, float, bool, bool, int, list[int]]
#: ``(observations, rewards, terminated, truncated, distance_error, radius_error, in_view,
#: active φ entries)`` of every world: float64, float64, bytes of 0/1, bytes of 0/1, float64,
#: float64, bytes of 0/1, int64 (``-1`` past a world's active entries).
_VectorStep = tuple[
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
    builtins.bytes,
]
#: One episode of a demonstration file: ``(states as float64 rows, row width, actions as
#: int64, in_view as bytes of 0/1 or None)``.
_Episode = tuple[builtins.bytes, int, builtins.bytes, builtins.bytes | None]

def task_spec(task: str) -> str:
    """A task's description as JSON: state layout, action names, horizon, reward terms and
    the default feature dimension."""

def demo_world_seed(seed: int, index: int) -> int:
    """The world seed of episode ``index`` of a set ``abs demo generate --seed SEED`` writes."""

@final
class Env:
    """One world as a Gymnasium environment steps it."""

    def __new__(
        cls,
        task: str,
        world: str | None = None,
        features: str | None = None,
        sequence: Sequence[int] | None = None,
    ) -> Env: ...
    def bounds(self) -> tuple[list[float], list[float]]:
        """The observation bounds ``(low, high)``, px."""

    def feature_dimension(self) -> int:
        """The length of φ."""

    def reset(self, seed: int, sequence: Sequence[int] | None = None) -> list[float]:
        """Start an episode; returns the observation."""

    def step(self, action: int) -> tuple[list[float], float, bool, bool, _StepInfo]:
        """Take an action: ``(observation, reward, terminated, truncated, info)``."""

    def info(self) -> _StepInfo:
        """The current step's ``info``."""

    def features(self) -> list[float]:
        """φ of the current state."""

    def render(self) -> tuple[int, int, builtins.bytes]:
        """The camera image: ``(height, width, RGB bytes)``."""

@final
class VectorEnv:
    """N worlds stepped in one call, with Gymnasium 1.x's next-step autoreset."""

    def __new__(
        cls,
        task: str,
        count: int,
        world: str | None = None,
        features: str | None = None,
        sequence: Sequence[int] | None = None,
        threads: int | None = None,
    ) -> VectorEnv: ...
    @property
    def threads(self) -> int:
        """The threads the worlds are stepped on."""

    def bounds(self) -> tuple[list[float], list[float]]:
        """The observation bounds ``(low, high)`` of one world, px."""

    def reset(self, seeds: Sequence[int]) -> _VectorStep:
        """Reset every world, world ``i`` on ``seeds[i]``."""

    def step(self, actions: builtins.bytes, seeds: Sequence[int]) -> _VectorStep:
        """Step every world on its little-endian int64 action; a world that ended at the last
        step is reset on its seed instead."""

@final
class NativePolicy:
    """A policy file, ready to act on raw task states."""

    def __new__(cls, bytes: builtins.bytes) -> NativePolicy: ...
    @property
    def task(self) -> str:
        """The task the policy flies."""

    @property
    def provenance(self) -> str:
        """The provenance the file carries, as JSON."""

    def q_values(self, state: Sequence[float]) -> list[float]:
        """Q-values of a raw state in the task's layout."""

    def act(self, state: Sequence[float]) -> int:
        """The greedy action for a raw state."""

def evaluate(
    agent: NativePolicy | Callable[[list[float]], int],
    task: str,
    cases: str,
    errors: str = "in-view",
    world: str | None = None,
    demonstrator: bool = True,
) -> str:
    """Fly ``agent`` and the demonstrator on the cases ``cases`` (JSON) names; JSON of both."""

def world_steps_per_second(task: str, steps: int) -> float:
    """The Rust world's own steps per second on ``task`` (random actions, one thread)."""

def read_demonstrations(
    bytes: builtins.bytes, format: str, task: str | None = None
) -> tuple[str, str, str, list[_Episode]]:
    """A demonstration file's bytes in ``format`` as ``(task, name, source, episodes)``."""

def features_of(
    task: str, states: builtins.bytes, lost: builtins.bytes, features: str | None = None
) -> builtins.bytes:
    """φ of every float64 row of ``states`` (``lost[i]`` puts row i in the lost state)."""

def _panic_at_the_boundary(message: str) -> None:
    """Panic inside the boundary's guard (the tests' check that a panic raises RuntimeError)."""
