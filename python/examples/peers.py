"""Live peers: the field's own learners on ABS's combined task, scored beside ABS.

Trains, on this machine and within the budgets below,

- Stable-Baselines3's DQN on the combined task's true reward (an upper reference: it is given
  the objective ABS is never shown),
- imitation's BC, GAIL and AIRL from the combined demonstrations (``data/combined.json``, the
  set composite IRL learns from),

and flies each with :func:`abs_uav.evaluate` on the test cases ``abs reproduce --seed S`` uses
(its five table cases and its fifty tail cases), beside the policies ``abs reproduce`` wrote
(ABS with block and mean fusion, composite IRL) and the demonstrator, all on the same cases.

    python python/examples/peers.py --reproduce reproduce-1 --out peers-1

``--reproduce DIR`` is an ``abs reproduce --seed S --out DIR`` directory; when it does not
exist the script runs that command first (``ABS_BIN``, or ``abs`` on PATH). Needs the
``abs_uav`` wheel and ``imitation==1.0.1`` with its dependencies (Gymnasium 0.29,
Stable-Baselines3 2.2). Writes ``OUT/peers.json`` and ``OUT/peers.md``.

The peers see the observation scaled by its box to [-1, 1] (the raw state is in pixels);
the scaling is part of each peer's policy, applied the same way when it is evaluated.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import gymnasium
import numpy as np

import abs_uav

TASK = "combined"
ENV_ID = abs_uav.IDS[TASK]


def scaler(space):
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    middle = (high + low) / 2.0
    half = (high - low) / 2.0

    def scale(obs):
        return ((np.asarray(obs, dtype=np.float64) - middle) / half).astype(np.float32)

    return scale


class Scaled(gymnasium.ObservationWrapper):
    """The observation scaled by its box to [-1, 1], as float32."""

    def __init__(self, env):
        super().__init__(env)
        self._scale = scaler(env.observation_space)
        shape = env.observation_space.shape
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, shape, np.float32)

    def observation(self, observation):
        return np.clip(self._scale(observation), -1.0, 1.0)


def make_env(seed=None):
    env = Scaled(gymnasium.make(ENV_ID))
    if seed is not None:
        env.reset(seed=seed)
    return env


def sb3_agent(model, space):
    """An SB3 model as obs -> action over the raw state (scaled as in training)."""
    scale = scaler(space)

    def act(obs):
        action, _ = model.predict(np.clip(scale(obs), -1.0, 1.0), deterministic=True)
        return int(action)

    return act


def scaled_trajectories(path, space):
    from imitation.data.types import Trajectory

    scale = scaler(space)
    out = []
    for trajectory in abs_uav.load_trajectories(path, TASK):
        out.append(
            Trajectory(
                obs=np.clip(scale(trajectory.obs), -1.0, 1.0),
                acts=trajectory.acts,
                infos=trajectory.infos,
                terminal=trajectory.terminal,
            )
        )
    return out


def train_dqn(steps, seed):
    from stable_baselines3 import DQN

    env = make_env()
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=5e-4,
        buffer_size=100_000,
        learning_starts=2_000,
        batch_size=64,
        gamma=0.98,
        train_freq=4,
        target_update_interval=1_000,
        exploration_fraction=0.3,
        exploration_final_eps=0.02,
        policy_kwargs=dict(net_arch=[128, 128]),
        seed=seed,
        verbose=0,
    )
    model.learn(total_timesteps=steps)
    return model, steps


def train_bc(trajectories, epochs, seed):
    from imitation.algorithms import bc

    env = make_env()
    rng = np.random.default_rng(seed)
    trainer = bc.BC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        demonstrations=trajectories,
        rng=rng,
    )
    trainer.train(n_epochs=epochs, progress_bar=False)
    return trainer.policy, 0


def train_adversarial(kind, trajectories, steps, seed):
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.algorithms.adversarial.gail import GAIL
    from imitation.rewards.reward_nets import BasicRewardNet, BasicShapedRewardNet
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([make_env for _ in range(8)])
    venv.seed(seed)
    learner = PPO(
        "MlpPolicy",
        venv,
        n_steps=256,
        batch_size=256,
        n_epochs=5,
        learning_rate=3e-4,
        gamma=0.98,
        ent_coef=0.01,
        seed=seed,
        verbose=0,
    )
    # GAIL's discriminator is a plain reward net; AIRL's a shaped one (reward and potential).
    algorithm, net = (GAIL, BasicRewardNet) if kind == "gail" else (AIRL, BasicShapedRewardNet)
    trainer = algorithm(
        demonstrations=trajectories,
        demo_batch_size=1024,
        gen_replay_buffer_capacity=4096,
        n_disc_updates_per_round=4,
        venv=venv,
        gen_algo=learner,
        reward_net=net(venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm),
        allow_variable_horizon=True,
    )
    trainer.train(steps)
    return learner, steps


def spread(values):
    """Median, 90th percentile (nearest rank) and worst of per-case means, as ``abs reproduce``."""
    values = sorted(v for v in values if v is not None)
    if not values:
        return {"median": math.nan, "p90": math.nan, "worst": math.nan}
    n = len(values)
    p90 = values[min(max(math.ceil(0.9 * n), 1), n) - 1]
    median = values[n // 2] if n % 2 else (values[n // 2 - 1] + values[n // 2]) / 2
    return {"median": median, "p90": p90, "worst": values[-1]}


def figures(agent, seed):
    table = abs_uav.evaluate(agent, TASK, cases="reproduce", seed=seed)
    tail = abs_uav.evaluate(agent, TASK, cases="tail", seed=seed)

    def pooled(result, key):
        value = result["pooled"][key]
        return value["mean"] if isinstance(value, dict) else value

    def per_case(result, key):
        return [case[key]["mean"] if case[key] else None for case in result["cases"]]

    row = {}
    for name, result in (("figures", "agent"), ("demonstrator", "demonstrator")):
        row[name] = {
            "distance_error": pooled(table[result], "distance_error"),
            "radius_error": pooled(table[result], "radius_error"),
            "in_view_rate": table[result]["pooled"]["in_view_rate"],
            "tail_distance": spread(per_case(tail[result], "distance_error")),
            "tail_radius": spread(per_case(tail[result], "radius_error")),
            "tail_in_view_rate": tail[result]["pooled"]["in_view_rate"],
        }
    return row


def ensure_reproduce(directory, seed):
    policies = directory / "policies"
    if (policies / "abs-block.safetensors").exists():
        return
    binary = os.environ.get("ABS_BIN", "abs")
    command = [binary, "reproduce", "--seed", str(seed), "--out", str(directory)]
    print("running", " ".join(command), file=sys.stderr)
    subprocess.run(command, check=True)


def fmt(value, digits=2):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:,.{digits}f}"


def cpu_time():
    """This process's CPU seconds, its threads and children included."""
    import resource

    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in usage)


def ratio(row, demonstrator, key):
    if row[key] is None or not demonstrator[key]:
        return "—"
    return f"{row[key] / demonstrator[key]:.2f}×"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reproduce", type=pathlib.Path, default=pathlib.Path("reproduce-1"))
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("peers-1"))
    parser.add_argument("--seed", type=int, default=1, help="the protocol seed (test cases)")
    parser.add_argument("--demos", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parents[2] / "data" / "combined.json")
    parser.add_argument("--dqn-steps", type=int, default=300_000)
    parser.add_argument("--bc-epochs", type=int, default=100)
    parser.add_argument("--adversarial-steps", type=int, default=1_000_000)
    parser.add_argument("--only", default="dqn,bc,gail,airl", help="comma-separated peers to train")
    arguments = parser.parse_args()
    arguments.out.mkdir(parents=True, exist_ok=True)

    ensure_reproduce(arguments.reproduce, arguments.seed)
    space = gymnasium.make(ENV_ID).observation_space
    trajectories = scaled_trajectories(arguments.demos, space)
    demo_steps = sum(len(t.acts) for t in trajectories)

    rows = []
    results = json.loads((arguments.reproduce / "results.json").read_text())
    protocol = results["protocol"]
    horizon = abs_uav.task_spec(TASK)["horizon"]
    for run, label in (("abs-block", "ABS, block fusion"), ("abs", "ABS, mean fusion"), ("irl-combined", "composite IRL")):
        path = arguments.reproduce / "policies" / f"{run}.safetensors"
        record = next(r for r in results["runs"] if r["name"] == run)
        # Iteration 0 is the random policy's; every later one trains the DQN, and every one
        # estimates mu by Monte-Carlo rollouts. Episodes end early when lost: an upper bound.
        iterations = len(record["iterations"])
        steps = ((iterations - 1) * protocol["dqn_episodes"] + iterations * protocol["monte_carlo_episodes"]) * horizon
        row = {"agent": label, "source": f"abs reproduce ({run})", "env_steps": steps, "wall_s": record["seconds"],
               "cpu_s": record["cpu_seconds"], "budget": f"{iterations - 1} IRL iterations × {protocol['dqn_episodes']} DQN episodes"}
        row.update(figures(str(path), arguments.seed))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)

    only = set(arguments.only.split(","))
    budgets = {
        "dqn": f"{arguments.dqn_steps:,} env steps",
        "bc": f"{arguments.bc_epochs} epochs over {demo_steps:,} demonstrated steps",
        "gail": f"{arguments.adversarial_steps:,} env steps (PPO, 8 envs)",
        "airl": f"{arguments.adversarial_steps:,} env steps (PPO, 8 envs)",
    }
    trainers = [
        ("dqn", "SB3 DQN, true reward", lambda: train_dqn(arguments.dqn_steps, arguments.seed)),
        ("bc", "imitation BC", lambda: train_bc(trajectories, arguments.bc_epochs, arguments.seed)),
        ("gail", "imitation GAIL", lambda: train_adversarial("gail", trajectories, arguments.adversarial_steps, arguments.seed)),
        ("airl", "imitation AIRL", lambda: train_adversarial("airl", trajectories, arguments.adversarial_steps, arguments.seed)),
    ]
    for key, label, train in trainers:
        if key not in only:
            continue
        start, cpu = time.perf_counter(), cpu_time()
        model, steps = train()
        wall = time.perf_counter() - start
        row = {"agent": label, "source": key, "env_steps": steps, "wall_s": wall, "cpu_s": cpu_time() - cpu,
               "budget": budgets[key]}
        row.update(figures(sb3_agent(model, space), arguments.seed))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)

    result = {
        "task": TASK,
        "seed": arguments.seed,
        "demonstrations": {"file": str(arguments.demos), "episodes": len(trajectories), "steps": demo_steps},
        "budgets": {"dqn_steps": arguments.dqn_steps, "bc_epochs": arguments.bc_epochs, "adversarial_steps": arguments.adversarial_steps},
        "rows": rows,
    }
    (arguments.out / "peers.json").write_text(json.dumps(result, indent=2))

    demonstrator = rows[0]["demonstrator"]
    lines = [
        f"Combined task, seed {arguments.seed}: the five table cases, then the fifty tail cases (per-case means).",
        "",
        "| agent | budget | env steps | wall / CPU | distance px (× demo) | radius px² (× demo) | in view | tail p90 / worst distance px | tail worst radius px² | tail in view |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    demonstrator_row = {"agent": "demonstrator", "budget": "—", "env_steps": None, "wall_s": None, "figures": demonstrator}
    for row in rows + [demonstrator_row]:
        a = row["figures"]
        steps = row["env_steps"]
        steps = "—" if not steps else (f"≤ {steps:,}" if row.get("source", "").startswith("abs") else f"{steps:,}")
        wall = "—" if row["wall_s"] is None else f"{row['wall_s']:.0f} s / {row['cpu_s']:.0f} s"
        lines.append(
            f"| {row['agent']} | {row['budget']} | {steps} | {wall} | "
            f"{fmt(a['distance_error'])} ({ratio(a, demonstrator, 'distance_error')}) | "
            f"{fmt(a['radius_error'])} ({ratio(a, demonstrator, 'radius_error')}) | "
            f"{fmt(100 * a['in_view_rate'], 1)}% | "
            f"{fmt(a['tail_distance']['p90'], 1)} / {fmt(a['tail_distance']['worst'], 1)} | "
            f"{fmt(a['tail_radius']['worst'], 0)} | {fmt(100 * a['tail_in_view_rate'], 1)}% |"
        )
    (arguments.out / "peers.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
