"""The evaluation as a function: any agent flown on the test cases ``abs evaluate`` and
``abs reproduce`` use, scored by the same code, beside the demonstrator on the same cases."""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Dict, List, Optional, Union

import numpy as np

from . import _native
from .envs import action_index, seed_value, sequence_list, settings_json, task_spec
from .policy import Policy


def _cases(cases: Any, seed: int) -> str:
    if isinstance(cases, str):
        if cases not in ("reproduce", "tail"):
            raise ValueError(f"cases: 'reproduce', 'tail', a count or a list of cases, got {cases!r}")
        return json.dumps({"kind": cases, "seed": seed_value(seed)})
    if isinstance(cases, (int, np.integer)) and not isinstance(cases, bool):
        return json.dumps({"kind": "count", "seed": seed_value(seed), "count": int(cases)})
    try:
        items = list(cases)
    except TypeError:
        raise ValueError(f"cases: 'reproduce', 'tail', a count or a list of cases, got {type(cases).__name__}") from None
    listed: List[Dict[str, Any]] = []
    for index, case in enumerate(items):
        if isinstance(case, dict):
            unknown = set(case) - {"seed", "sequence"}
            if unknown:
                raise ValueError(f"cases[{index}]: unknown field(s) {sorted(unknown)}")
            if "seed" not in case:
                raise ValueError(f"cases[{index}].seed: missing")
            entry: Dict[str, Any] = {"seed": seed_value(case["seed"])}
            if case.get("sequence") is not None:
                entry["sequence"] = sequence_list(case["sequence"], f"cases[{index}].sequence")
        else:
            entry = {"seed": seed_value(case)}
        listed.append(entry)
    return json.dumps({"kind": "list", "cases": listed})


def _agent(agent: Any, task: str) -> Union[_native.NativePolicy, Callable[[List[float]], int]]:
    if isinstance(agent, Policy):
        return agent._native
    if isinstance(agent, (str, os.PathLike)):
        return Policy.load(agent)._native
    count = len(task_spec(task)["actions"])
    if hasattr(agent, "predict") and not callable(agent):
        model = agent

        def predicted(state: List[float]) -> int:
            action, _ = model.predict(np.array(state, dtype=np.float64), deterministic=True)
            return action_index(action, count)

        return predicted
    if not callable(agent):
        raise ValueError(f"agent: a callable from observation to action, a Policy or a policy file, got {type(agent).__name__}")

    def act(state: List[float]) -> int:
        return action_index(agent(np.array(state, dtype=np.float64)), count)

    return act


def evaluate(
    agent: Union[Callable[[Any], Any], Policy, str, os.PathLike[str], Any],
    task: str,
    cases: Any = "reproduce",
    seed: int = 1,
    errors: str = "in-view",
    world: Optional[Dict[str, Any]] = None,
    demonstrator: bool = True,
) -> Dict[str, Any]:
    """Fly ``agent`` on test cases of ``task`` and score it as ``abs evaluate`` does.

    ``agent``: a callable from an observation (the task's raw state, as
    :class:`abs_uav.envs.AbsEnv` gives it) to an action; an object with Stable-Baselines3's
    ``predict``; a :class:`Policy`; or a path to a policy file (flown natively).

    ``cases``: ``"reproduce"`` -- the five cases ``abs reproduce --seeds S`` flies for seed
    ``seed`` (its tables); ``"tail"`` -- its fifty tail cases; a count ``N`` -- N cases drawn from
    ``seed``; or a list of cases, each a seed or ``{"seed": S, "sequence": [..]}``, flown as
    ``abs evaluate --seed S [--sequence ..]`` flies it.

    Returns ``{"task", "errors", "agent": {"cases": [...], "pooled": {...}}, "demonstrator":
    {...}}``: per case its world ``seed``, ``sequence``, ``distance_error`` and
    ``radius_error`` (``{"mean", "std"}`` or ``None``), ``in_view_rate``, ``lost_steps``,
    ``steps`` and ``errors`` -- ``abs evaluate --json``'s fields -- and pooled over the cases'
    steps; the demonstrator's on the same cases unless ``demonstrator=False``.
    """
    spec = _cases(cases, seed)
    native_agent = _agent(agent, task)
    text = _native.evaluate(native_agent, task, spec, errors, settings_json("world", world), bool(demonstrator))
    result: Dict[str, Any] = json.loads(text)
    return result
