"""Env steps per second of the native vector environment against ``SyncVectorEnv`` over the
single environment, and against the Rust world's own rate (``abs bench sim``'s loop, run in the
same process), at several N, in one run.

    python python/benchmarks/vector_env.py [--task combined] [--steps 20000] [--sizes 1,8,64] [--threads T]

``--threads`` gives the native environment's thread count (default: every core).

Prints one JSON line per N and the ratios.
"""

import argparse
import json
import time

import gymnasium
import numpy as np

import abs_uav
from abs_uav import _native


def _rate(env, n, steps, rng):
    env.reset(seed=0)
    actions = rng.integers(env.single_action_space.n, size=(steps, n))
    start = time.perf_counter()
    for row in actions:
        env.step(row)
    return steps * n / (time.perf_counter() - start)


def run(sizes=(1, 8, 64), steps=2000, task="combined", threads=None):
    rows = []
    rng = np.random.default_rng(0)
    world = _native.world_steps_per_second(task, max(steps, 1000))
    for n in sizes:
        native = abs_uav.AbsVectorEnv(task, n, threads=threads)
        sync = gymnasium.vector.SyncVectorEnv([lambda: abs_uav.AbsEnv(task) for _ in range(n)])
        per_env = max(steps // n, 16)
        native_rate = _rate(native, n, per_env, rng)
        sync_rate = _rate(sync, n, per_env, rng)
        rows.append(
            {
                "name": f"python/vector/{task}",
                "n": n,
                "threads": native.threads,
                "steps": per_env * n,
                "native_steps_per_s": round(native_rate),
                "sync_steps_per_s": round(sync_rate),
                "world_steps_per_s": round(world),
                "native_over_sync": round(native_rate / sync_rate, 2),
                "native_over_world": round(native_rate / world, 3),
            }
        )
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="combined")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per N")
    parser.add_argument("--sizes", default="1,8,64")
    parser.add_argument("--threads", type=int, default=None, help="the native environment's threads")
    arguments = parser.parse_args()
    sizes = tuple(int(size) for size in arguments.sizes.split(","))
    for row in run(sizes, arguments.steps, arguments.task, arguments.threads):
        print(json.dumps(row))


if __name__ == "__main__":
    main()
