#!/usr/bin/env python3
"""Soak test of the control plane (not run in CI; it stops by itself).

Two coordinators (`abs serve`) share one fresh Postgres database; workers are each given both
addresses. For `--minutes`, experiments keep running while a chaos loop SIGKILLs and restarts
workers and the second coordinator, and pauses workers (SIGSTOP) for longer than a lease. Then
the chaos stops, everything is restarted, every experiment is waited for, and the invariants are
checked on the database itself:

- every job is terminal; no experiment is left unfinished;
- every experiment succeeded, with its iterations recorded once each, 0..n in order, n as
  configured (or fewer only when t fell below ε);
- no job has more than one succeeded attempt, and every succeeded job has exactly one;
- attempt numbers run 1, 2, ... on every job.

It prints one JSON object with what it did and what it found, and exits non-zero when an
invariant does not hold.

    cargo build --release --bin abs
    python3 scripts/soak.py --minutes 10
"""

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def psql(database, sql):
    out = subprocess.run(
        ["psql", "-h", "127.0.0.1", "-p", "5432", "-d", database, "-At", "-v", "ON_ERROR_STOP=1", "-c", sql],
        check=True, capture_output=True, text=True,
    )
    return [line.split("|") for line in out.stdout.splitlines() if line]


def request(method, url, body=None, content_type="application/json"):
    data = body if isinstance(body, bytes) or body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": content_type})
    try:
        with urllib.request.urlopen(req, timeout=30) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read() or b"null")


class Process:
    def __init__(self, name, args):
        self.name, self.args, self.child = name, args, None
        self.log = open(os.path.join(LOGS, f"{name}.log"), "ab")

    def start(self):
        self.child = subprocess.Popen(self.args, stdout=subprocess.DEVNULL, stderr=self.log, env=ENV)

    def alive(self):
        return self.child is not None and self.child.poll() is None

    def kill(self):
        if self.alive():
            self.child.send_signal(signal.SIGCONT)
            self.child.kill()
            self.child.wait()

    def signal(self, number):
        if self.alive():
            self.child.send_signal(number)


def coordinator(name, url, http, grpc, lease):
    process = Process(name, [BINARY, "serve", "--database-url", url, "--http", http, "--grpc", grpc,
                             "--lease-seconds", str(lease), "--sweep-seconds", "0.5"])
    process.start()
    return process


def wait_ready(http, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if request("GET", f"http://{http}/readyz")[0] == 200:
                return
        except (urllib.error.URLError, ConnectionError, OSError):
            pass
        time.sleep(0.2)
    raise SystemExit(f"coordinator on {http} did not start")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--workers", type=int, default=3)
    parser.add_argument("--experiments", type=int, default=4, help="experiments running at once")
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=150, help="DQN episodes per iteration")
    # The shortest lease the coordinator allows with a 0.5 s sweep is 4.5 s (its start-up check:
    # a healthy lease outlives an outage the sweep does not notice).
    parser.add_argument("--lease-seconds", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "abs"))
    parser.add_argument("--keep", action="store_true", help="keep the database and logs")
    args = parser.parse_args()

    global BINARY, LOGS, ENV
    BINARY = args.binary
    rng = random.Random(args.seed)
    database = f"abs_soak_{os.getpid()}"
    LOGS = os.path.join("/tmp", database)
    os.makedirs(LOGS, exist_ok=True)
    ENV = dict(os.environ, ABS_LOG="warn,abs_worker=info")
    ENV.pop("ABS_API_TOKEN", None)
    ENV.pop("ABS_WORKER_TOKEN", None)
    psql("test", f"CREATE DATABASE {database}")
    url = f"postgres://root@127.0.0.1:5432/{database}"
    base = 20000 + os.getpid() % 20000
    addresses = [(f"127.0.0.1:{base}", f"127.0.0.1:{base + 1}"), (f"127.0.0.1:{base + 2}", f"127.0.0.1:{base + 3}")]
    stable = coordinator("coordinator-a", url, *addresses[0], args.lease_seconds)
    wait_ready(addresses[0][0])
    victim = coordinator("coordinator-b", url, *addresses[1], args.lease_seconds)
    wait_ready(addresses[1][0])
    grpc = [f"http://{g}" for _, g in addresses]
    workers = []
    for index in range(args.workers):
        order = grpc if index % 2 == 0 else grpc[::-1]
        worker = Process(f"worker-{index}", [BINARY, "worker", "--coordinator", ",".join(order), "--id", f"soak-{index}"])
        worker.start()
        workers.append(worker)
    processes = [stable, victim, *workers]
    figures = {"worker_kills": 0, "worker_pauses": 0, "coordinator_kills": 0, "launched": 0}
    try:
        with open(os.path.join(ROOT, "data", "climb.json"), "rb") as file:
            status, body = request("POST", f"http://{addresses[0][0]}/api/v1/demonstrations", file.read())
        assert status in (200, 201), body
        climb = body["id"]
        config = {"irl_iterations": args.iterations, "dqn_episodes": args.episodes, "monte_carlo_episodes": 3, "hidden": [32, 32]}
        launched = []

        def launch():
            http = addresses[rng.randrange(2)][0] if victim.alive() else addresses[0][0]
            status, body = request("POST", f"http://{http}/api/v1/experiments", {
                "method": "irl", "task": "climb", "demonstrations": [climb], "seed": len(launched) + 1,
                "config": config, "evaluation": {"cases": 1}})
            if status == 201:
                launched.append(body["id"])

        def unfinished():
            rows = psql(database, "SELECT count(*) FROM experiments WHERE status IN ('pending', 'running')")
            return int(rows[0][0])

        deadline = time.time() + args.minutes * 60
        while time.time() < deadline:
            while unfinished() < args.experiments:
                launch()
            time.sleep(rng.uniform(3, 12))
            action = rng.random()
            if action < 0.45:
                worker = rng.choice(workers)
                worker.kill()
                figures["worker_kills"] += 1
                time.sleep(rng.uniform(0.5, 4))
                worker.start()
            elif action < 0.65:
                worker = rng.choice(workers)
                worker.signal(signal.SIGSTOP)
                figures["worker_pauses"] += 1
                time.sleep(args.lease_seconds * rng.uniform(1.5, 3))
                worker.signal(signal.SIGCONT)
            else:
                victim.kill()
                figures["coordinator_kills"] += 1
                time.sleep(rng.uniform(1, 8))
                victim.start()
                wait_ready(addresses[1][0])
        # Calm: everything up, everything finishes.
        for process in processes:
            if not process.alive():
                process.start()
        wait_end = time.time() + 600
        while unfinished() and time.time() < wait_end:
            time.sleep(2)
        figures["launched"] = len(launched)
    finally:
        for process in processes:
            process.kill()

    problems = []
    statuses = dict(psql(database, "SELECT status, count(*) FROM experiments GROUP BY status"))
    if set(statuses) - {"succeeded"}:
        problems.append(f"experiments not succeeded: {statuses}")
    active = psql(database, "SELECT count(*) FROM jobs WHERE state IN ('queued', 'leased')")[0][0]
    if int(active):
        problems.append(f"{active} job(s) still queued or leased")
    for experiment, count, low, high, last_t, epsilon in psql(database, """
            SELECT e.id, count(i.idx), min(i.idx), max(i.idx),
                   (SELECT t FROM iterations WHERE experiment_id = e.id ORDER BY idx DESC LIMIT 1),
                   CAST(e.config AS json)->>'epsilon'
            FROM experiments e LEFT JOIN iterations i ON i.experiment_id = e.id GROUP BY e.id"""):
        count, high = int(count), int(high)
        if int(low) != 0 or high != count - 1:
            problems.append(f"experiment {experiment}: iterations {low}..{high}, {count} rows")
        if high != args.iterations and float(last_t) > float(epsilon):
            problems.append(f"experiment {experiment}: {high} iterations of {args.iterations} with t {last_t}")
    duplicates = psql(database, """SELECT job_id, count(*) FROM attempts WHERE outcome = 'succeeded'
                                   GROUP BY job_id HAVING count(*) > 1""")
    if duplicates:
        problems.append(f"jobs completed more than once: {duplicates}")
    unrecorded = psql(database, """SELECT j.id FROM jobs j WHERE j.state = 'succeeded' AND
                                   (SELECT count(*) FROM attempts a WHERE a.job_id = j.id AND a.outcome = 'succeeded') <> 1""")
    if unrecorded:
        problems.append(f"succeeded jobs without exactly one succeeded attempt: {unrecorded}")
    gaps = psql(database, """SELECT job_id FROM attempts GROUP BY job_id
                             HAVING min(number) <> 1 OR max(number) <> count(*)""")
    if gaps:
        problems.append(f"attempt numbers not 1..n: {gaps}")
    outcomes = dict(psql(database, "SELECT COALESCE(outcome, 'open'), count(*) FROM attempts GROUP BY 1"))
    iterations = int(psql(database, "SELECT count(*) FROM iterations")[0][0])
    report = {
        "minutes": args.minutes, "workers": args.workers, "experiments": sum(int(v) for v in statuses.values()),
        "iterations_recorded": iterations, "attempts": outcomes, **figures,
        "problems": problems, "ok": not problems,
    }
    print(json.dumps(report))
    if not args.keep:
        psql("test", f"DROP DATABASE IF EXISTS {database} WITH (FORCE)")
    sys.exit(0 if not problems else 1)


if __name__ == "__main__":
    main()
