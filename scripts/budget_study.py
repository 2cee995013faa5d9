#!/usr/bin/env python3
"""When does bootstrapping pay? ABS against composite IRL over demonstration budgets and skill
levels, run by the service itself (not run in CI; the test `a_budget_study_on_generated_sets_*`
drives a small one).

For each skill level the service flies one synthetic set per task (`POST
/demonstrations/generate`, the largest budget's episodes, the same seed for every level), then
one sweep (`POST /sweeps`) grids `demonstration_episodes` over the budgets, each point a
comparison of composite IRL, ABS with block fusion and BC over the seeds, beside the
demonstrator on the same test cases (the default pilot, the bundled sets': the ratios of every
level share that denominator). When every sweep has finished it prints, per
level, budget and role, the demonstrated steps (the episodes each run learned from, counted
from its recorded choice), the median and range over seeds of the distance and radius ratios
to the demonstrator, and Welch's test of ABS against composite IRL over the per-seed ratios;
`--out` writes the same as JSON. Each sweep page (`/sweeps/{id}`) draws the figure; `--charts DIR`
saves it.

    cargo build --release --bin abs
    python3 scripts/budget_study.py --levels expert,human --budgets 2,5,10,20 --seeds 1,2,3 \\
        --config '{"irl_iterations": 10, "dqn_episodes": 50}'

Without `--url` it starts `abs up` (ABS_BINARY, default target/release/abs) on a fresh data
directory with one worker per core and stops it at the end.
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASKS = ["fixed-altitude", "climb", "descend", "combined"]
ROLES = ["irl", "abs-block", "bc"]


def request(method, url, body=None):
    data = None if body is None else json.dumps(body).encode()
    while True:
        req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=120) as response:
                return json.loads(response.read() or b"null")
        except urllib.error.HTTPError as error:
            if error.code == 429:
                time.sleep(float(error.headers.get("Retry-After", "5")))
                continue
            raise SystemExit(f"{method} {url}: {error.code} {error.read().decode(errors='replace')}")


def start_service(binary):
    directory = tempfile.mkdtemp(prefix="abs-budget-")
    log = open(os.path.join(directory, "up.log"), "w")
    process = subprocess.Popen(
        [binary, "up", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--data-dir", os.path.join(directory, "data"),
         "--rate-limit", "100000"],
        stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        with open(log.name) as text:
            for line in text:
                if line.startswith("Dashboard: "):
                    return process, directory, line.split(" ", 1)[1].strip().rstrip("/")
        time.sleep(0.2)
    raise SystemExit(f"abs up printed no dashboard; see {log.name}")


def incomplete_beta(a, b, x):
    """The regularised incomplete beta function I_x(a, b) (continued fraction, Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - incomplete_beta(b, a, 1.0 - x)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(1.0 - x)) / a
    f, c, d = 1.0, 1.0, 0.0
    for i in range(400):
        m = i // 2
        if i == 0:
            numerator = 1.0
        elif i % 2 == 0:
            numerator = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            numerator = -((a + m) * (a + b + m) * x) / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + numerator * d
        d = 1.0 / (d if abs(d) > 1e-300 else 1e-300)
        c = 1.0 + numerator / (c if abs(c) > 1e-300 else 1e-300)
        f *= c * d
        if abs(1.0 - c * d) < 1e-12:
            break
    return front * (f - 1.0)


def welch(a, b):
    """Welch's t-test: (mean difference a − b, two-sided p), or None with fewer than two of each."""
    if len(a) < 2 or len(b) < 2:
        return None
    ma, mb = sum(a) / len(a), sum(b) / len(b)
    va = sum((x - ma) ** 2 for x in a) / (len(a) - 1)
    vb = sum((x - mb) ** 2 for x in b) / (len(b) - 1)
    se2 = va / len(a) + vb / len(b)
    if se2 == 0.0:
        return ma - mb, 0.0 if ma != mb else 1.0
    t = (ma - mb) / math.sqrt(se2)
    df = se2 ** 2 / ((va / len(a)) ** 2 / (len(a) - 1) + (vb / len(b)) ** 2 / (len(b) - 1))
    return ma - mb, incomplete_beta(df / 2.0, 0.5, df / (df + t * t))


def median(values):
    values = sorted(values)
    n = len(values)
    return None if n == 0 else (values[n // 2] if n % 2 else (values[n // 2 - 1] + values[n // 2]) / 2.0)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", help="a running service's base URL (default: start abs up)")
    parser.add_argument("--levels", default="expert,human")
    parser.add_argument("--budgets", default="2,5,10,20")
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--config", default="{}", help="the comparison's config (JSON)")
    parser.add_argument("--cases", type=int, default=5, help="test cases per run")
    parser.add_argument("--set-seed", type=int, default=900, help="the demonstration sets' seed")
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--charts", help="save each sweep's budget figures (distance and radius ratio) here as SVG")
    args = parser.parse_args()
    levels = args.levels.split(",")
    budgets = [int(b) for b in args.budgets.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    config = json.loads(args.config)
    started = time.monotonic()
    process = directory = None
    url = args.url
    if url is None:
        binary = os.environ.get("ABS_BINARY", os.path.join(ROOT, "target", "release", "abs"))
        process, directory, url = start_service(binary)
    api = url + "/api/v1"
    try:
        sweeps = {}
        episode_steps = {}
        for level in levels:
            sets = {}
            for task in TASKS:
                made = request("POST", f"{api}/demonstrations/generate",
                               {"task": task, "episodes": max(budgets), "seed": args.set_seed, "skill": level})
                sets[task] = [made["id"]]
                episodes = request("GET", f"{api}/demonstrations/{made['id']}/episodes")["episodes"]
                episode_steps[made["id"]] = [len(e["actions"]) for e in episodes]
            launched = request("POST", f"{api}/sweeps", {
                "name": f"budget-{level}",
                "comparison": {"demonstrations": sets, "fusions": ["block"], "bc": True, "config": config,
                               "evaluation": {"cases": args.cases}},
                "grid": {"demonstration_episodes": budgets}, "seeds": seeds})
            sweeps[level] = launched["id"]
            print(f"{level}: sweep {launched['id']} ({launched['experiments']} runs), {url}/sweeps/{launched['id']}",
                  file=sys.stderr)
        views = {}
        for level, sweep in sweeps.items():
            while True:
                view = request("GET", f"{api}/sweeps/{sweep}")
                going = view["counts"].get("pending", 0) + view["counts"].get("running", 0)
                if going == 0:
                    break
                time.sleep(5)
            views[level] = view
        if args.charts:
            os.makedirs(args.charts, exist_ok=True)
            for level, sweep in sweeps.items():
                for figure in ("distance_ratio", "radius_ratio"):
                    with urllib.request.urlopen(f"{url}/sweeps/{sweep}/charts/budget.svg?figure={figure}") as chart:
                        with open(os.path.join(args.charts, f"budget-{level}-{figure}.svg"), "wb") as out:
                            out.write(chart.read())
        results = []
        for level, view in views.items():
            for budget in budgets:
                cell = {"level": level, "budget": budget, "roles": {}}
                for row in view["rows"]:
                    if row["values"].get("demonstration_episodes") != budget or row["role"] not in ROLES:
                        continue
                    per_seed = row["seeds"]
                    steps = []
                    for seed in per_seed:
                        if seed.get("experiment") is None:
                            continue
                        experiment = request("GET", f"{api}/experiments/{seed['experiment']}")
                        chosen = experiment.get("demonstration_episodes") or {}
                        steps.append(sum(episode_steps[s][i] for s, kept in chosen.items() for i in kept))
                    figures = {}
                    for figure in ("distance_ratio", "radius_ratio", "in_view"):
                        values = [s[figure] for s in per_seed if s.get(figure) is not None]
                        figures[figure] = {"median": median(values), "min": min(values, default=None),
                                           "max": max(values, default=None), "seeds": values}
                    cell["roles"][row["role"]] = {"steps": median(steps), **figures}
                roles = cell["roles"]
                if "abs-block" in roles and "irl" in roles:
                    for figure in ("distance_ratio", "radius_ratio"):
                        test = welch(roles["abs-block"][figure]["seeds"], roles["irl"][figure]["seeds"])
                        cell[f"abs_minus_irl_{figure}"] = None if test is None else {"difference": test[0], "p": test[1]}
                results.append(cell)
        seconds = time.monotonic() - started
        print(f"| level | episodes a set | role | steps | distance ratio: median [min–max] | radius ratio | "
              f"in view: median (worst seed) | ABS − IRL distance (p) | radius (p) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for cell in results:
            for role in ROLES:
                figures = cell["roles"].get(role)
                if figures is None:
                    continue
                show = lambda f: ("—" if figures[f]["median"] is None else
                                  f"{figures[f]['median']:.2f} [{figures[f]['min']:.2f}–{figures[f]['max']:.2f}]")
                tests = ["", ""]
                if role == "abs-block":
                    for k, figure in enumerate(("distance_ratio", "radius_ratio")):
                        test = cell.get(f"abs_minus_irl_{figure}")
                        tests[k] = "—" if test is None else f"{test['difference']:+.2f} ({test['p']:.3f})"
                steps = "—" if figures["steps"] is None else f"{figures['steps']:.0f}"
                seen = figures["in_view"]
                in_view = "—" if seen["median"] is None else f"{100 * seen['median']:.1f}% ({100 * seen['min']:.1f}%)"
                print(f"| {cell['level']} | {cell['budget']} | {role} | {steps} | {show('distance_ratio')} | "
                      f"{show('radius_ratio')} | {in_view} | {tests[0]} | {tests[1]} |")
        print(f"\n{len(levels)} levels × {len(budgets)} budgets × {len(seeds)} seeds in {seconds:.0f} s; sweeps "
              + ", ".join(f"{level} {sweep}" for level, sweep in sweeps.items()))
        if args.out:
            with open(args.out, "w") as out:
                json.dump({"levels": levels, "budgets": budgets, "seeds": seeds, "config": config,
                           "cases": args.cases, "seconds": seconds, "sweeps": sweeps, "results": results}, out, indent=1)
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=60)
            shutil.rmtree(directory, ignore_errors=True)


if __name__ == "__main__":
    main()
