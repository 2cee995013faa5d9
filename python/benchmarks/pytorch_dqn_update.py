"""The PyTorch peer of ``abs bench learner``: DQN updates per second on the learner's three
networks (the primitive tasks' 4-100-50-8 and 2-100-50-3, the combined task's 6-300-300-24),
formulated as PyTorch users write them — batch 32, Adam at 2.5e-4, Huber loss, a target
network's greedy value in the target — and a greedy step's time, on CPU.

    python python/benchmarks/pytorch_dqn_update.py [--threads 1] [--updates 3000]

Prints one JSON line per network: ``{"net", "updates_per_s", "act_us", "threads"}``. It needs
``torch`` (the environment ``.ci/run`` makes in ``~/.cache/abs-libtorch`` has it). BENCHMARKS.md
compares it with ``abs bench learner`` run alternately in one shell.
"""

import argparse
import json
import time

NETWORKS = ((4, 100, 50, 8), (2, 100, 50, 3), (6, 300, 300, 24))
BATCH = 32


def run(threads=1, updates=3000, warm_up=200):
    """The figures of every network, as dictionaries (the JSON lines)."""
    import torch
    from torch import nn

    torch.set_num_threads(threads)

    def mlp(inputs, first, second, outputs):
        return nn.Sequential(
            nn.Linear(inputs, first), nn.ReLU(), nn.Linear(first, second), nn.ReLU(), nn.Linear(second, outputs)
        )

    rows = []
    for inputs, first, second, outputs in NETWORKS:
        online, target = mlp(inputs, first, second, outputs), mlp(inputs, first, second, outputs)
        target.load_state_dict(online.state_dict())
        adam = torch.optim.Adam(online.parameters(), lr=2.5e-4)
        states, next_states = torch.randn(BATCH, inputs), torch.randn(BATCH, inputs)
        actions = torch.randint(0, outputs, (BATCH,))
        rewards, terminal = torch.randn(BATCH), torch.zeros(BATCH)

        def update():
            with torch.no_grad():
                targets = rewards + 0.99 * (1 - terminal) * target(next_states).max(1).values
            chosen = online(states).gather(1, actions[:, None]).squeeze(1)
            loss = nn.functional.smooth_l1_loss(chosen, targets)
            adam.zero_grad()
            loss.backward()
            adam.step()

        for _ in range(warm_up):
            update()
        start = time.perf_counter()
        for _ in range(updates):
            update()
        seconds = time.perf_counter() - start
        state = torch.randn(1, inputs)
        start = time.perf_counter()
        with torch.no_grad():
            for _ in range(updates):
                online(state).argmax()
        act_seconds = time.perf_counter() - start
        rows.append(
            {
                "net": f"{inputs}-{first}-{second}-{outputs}",
                "updates_per_s": round(updates / seconds),
                "act_us": round(1e6 * act_seconds / updates, 1),
                "threads": torch.get_num_threads(),
            }
        )
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=3000)
    arguments = parser.parse_args()
    if arguments.threads < 1 or arguments.updates < 1:
        parser.error("--threads and --updates must be at least 1")
    for row in run(arguments.threads, arguments.updates):
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
