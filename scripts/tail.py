#!/usr/bin/env python3
"""What each selection rule deploys in the tail study, and how it flies on validation cases.

    cargo run --release -p abs-core --example tail -- 1 2 3 4 5 > tail.jsonl
    python3 scripts/tail.py tail.jsonl
    cargo run --release -p abs-core --example tail -- --confirm 1 2 3 > confirm.jsonl
    python3 scripts/tail.py confirm.jsonl

Reads the example's JSON lines (standard library only) and prints, per seed and run, the fused
and composite targets' block distances, then each rule's pick with its validation figures as
ratios to the demonstrator's on the same cases: pooled distance and radius errors, in-view
share, and the tail (p90 and worst per-case distance error). The bounds are docs/method.md §9's:
distance <= 1.25x, radius <= 2.5x, in view >= 99%; the tail goal p90 <= 1.5x, worst <= 3x.

With ``--confirm`` records it prints, per seed and run, each rule's pick on the validation, table
and tail cases as ratios to the demonstrator's on the same cases (the tail's p90 and worst by
nearest rank, as ``abs reproduce`` gives them), and how many seeds each meets the bounds and the
tail goal on.
"""

import json
import math
import sys
from collections import defaultdict


def l1(a, b):
    return sum(abs(x - y) for x, y in zip(a, b))


def mean(vectors):
    n = len(vectors)
    return [sum(column) / n for column in zip(*vectors)]


def quantile(values, q):
    values = sorted(values)
    if not values:
        return math.nan
    position = q * (len(values) - 1)
    low = math.floor(position)
    high = min(low + 1, len(values) - 1)
    return values[low] + (values[high] - values[low]) * (position - low)


def cvar(values, share):
    worst = sorted(values, reverse=True)
    count = max(1, math.ceil(share * len(worst)))
    return sum(worst[:count]) / count


def figures(flight, demonstrator):
    """Ratios of a flight's validation figures to the demonstrator's on the same cases."""
    distances = [case[0] if case[0] is not None else math.inf for case in flight["cases"]]
    reference = [case[0] for case in demonstrator["cases"] if case[0] is not None]
    ratio = lambda of, to: (of / to) if of is not None and to else math.inf
    return {
        "distance": ratio(flight["distance"], demonstrator["distance"]),
        "radius": ratio(flight["radius"], demonstrator["radius"]),
        "in_view": 100.0 * flight["in_view"],
        "p90": quantile(distances, 0.9) / quantile(reference, 0.9),
        "worst": max(distances) / max(reference),
    }


def meets(f):
    return f["distance"] <= 1.25 and f["radius"] <= 2.5 and f["in_view"] >= 99.0


def meets_tail(f):
    return meets(f) and f["p90"] <= 1.5 and f["worst"] <= 3.0


def rules(run):
    """Each rule's pick (1-based iteration, or an ensemble's label) for one run."""
    expert = run["expert"]
    lost = run["lost_entries"]
    tolerance = run["tolerance"]
    iterations = run["iterations"]
    lost_mass = lambda mu: sum(mu[i] for i in lost)
    allowed = lost_mass(expert) + tolerance

    def closest_by(score, gate=lambda it: it["mu"]):
        kept = [it for it in iterations if lost_mass(gate(it)) <= allowed] or iterations
        return min(kept, key=score)["index"]

    strata_mean = lambda it: mean(it["strata"])
    per_kind = lambda it: [mean(it["strata"][k : k + 4]) for k in range(0, len(it["strata"]), 4)]
    picks = {
        "closest": closest_by(lambda it: l1(expert, it["mu"])),
        "cvar20": closest_by(lambda it: cvar([l1(expert, r) for r in it["rollouts"]], 0.2)),
        "cvar50": closest_by(lambda it: cvar([l1(expert, r) for r in it["rollouts"]], 0.5)),
        "strata-closest": closest_by(lambda it: l1(expert, strata_mean(it)), strata_mean),
        "strata-max": closest_by(
            lambda it: max(l1(expert, mu) for mu in per_kind(it)), strata_mean
        ),
        "strata-cvar20": closest_by(
            lambda it: cvar([l1(expert, r) for r in it["strata"]], 0.2), strata_mean
        ),
        "pooled-closest": closest_by(
            lambda it: l1(expert, mean(it["rollouts"] + it["strata"])),
            lambda it: mean(it["rollouts"] + it["strata"]),
        ),
        "pooled-max": closest_by(
            lambda it: max(
                [l1(expert, it["mu"])] + [l1(expert, mu) for mu in per_kind(it)]
            ),
            lambda it: mean(it["rollouts"] + it["strata"]),
        ),
    }
    if all(it.get("mu_by_kind") for it in iterations):
        # The loop's own stratified rollouts (`selection = "worst-kind"`).
        picks["worst-kind"] = closest_by(
            lambda it: max(l1(expert, mu) for mu in it["mu_by_kind"]),
            lambda it: mean(it["mu_by_kind"]),
        )
    return picks


def confirmed(f, demo):
    """Ratios of one agent's flights on one set of cases to the demonstrator's (--confirm)."""
    ratio = lambda of, to: (of / to) if of is not None and to else math.inf
    return {
        "distance": ratio(f["distance"], demo["distance"]),
        "radius": ratio(f["radius"], demo["radius"]),
        "in_view": 100.0 * f["in_view"],
        "p90": ratio(f["distance_p90"], demo["distance_p90"]),
        "worst": ratio(f["distance_worst"], demo["distance_worst"]),
        "radius_worst": ratio(f["radius_worst"], demo["radius_worst"]),
    }


def holds(table, tail):
    """The issue's goal for one seed: the bounds on the table cases, the tail's p90 and worst
    per-case distance error within 1.5x and 3x the demonstrator's."""
    return meets(table) and tail["p90"] <= 1.5 and tail["worst"] <= 3.0


def loop_goal(c):
    """The loop's goal: >= 80% of the learned iterations in view, no iteration whose learner
    was paid a positive reward for the lost state, and t's final value within 1.5x its best
    (the distance ratio, the last policy's distance to mu_E over the best one's, is reported
    beside it: t cannot rise under the line projection, a policy's distance can)."""
    return c["in_view_share"] >= 0.8 and c["lost_rewarded"] == 0 and c["t_final"] <= 1.5 * c["t_best"]


def convergence_line(run):
    """The loop's convergence figures of one run (the Convergence the example writes)."""
    c = run.get("convergence")
    if not c:
        return "  convergence: not recorded"
    ratio = c["distance_ratio"] if c["distance_ratio"] is not None else math.nan
    goal = loop_goal(c)
    return (f"  convergence: in view {c['in_view']}/{c['iterations']} ({100 * c['in_view_share']:.0f}%), "
            f"collapses {c['collapses']}, lost rewarded {c['lost_rewarded']}, losing paid {c['losing_paid']}, "
            f"t best {c['t_best']:.2f} final {c['t_final']:.2f}, "
            f"distance best {c['distance_best']:.2f} final {c['distance_final']:.2f} ({ratio:.2f}x)"
            + ("  goal" if goal else ""))


def confirm(records):
    table = defaultdict(dict)
    for run in sorted(records, key=lambda r: (r["run"], r["seed"])):
        agents = run["agents"]
        print(f"\nseed {run['seed']} {run['run']} ({run['train_seconds']:.0f} s to train, {run['kernel']}): "
              f"closest it. {run['closest']}, worst-kind it. {run['worst_kind']}, ensemble of {run['ensemble']}")
        print(convergence_line(run))
        for name in ("closest", "worst-kind", "ensemble-3"):
            cells = []
            for cases in ("validation", "table", "tail"):
                f = confirmed(agents[name][cases], agents["demonstrator"][cases])
                table[(run["run"], name, cases)][run["seed"]] = f
                cells.append(f"{cases} {f['distance']:4.2f}x {f['radius']:4.2f}x {f['in_view']:5.1f}%"
                             f" p90 {f['p90']:4.2f}x worst {f['worst']:4.2f}x")
            goal = holds(table[(run["run"], name, "table")][run["seed"]],
                         table[(run["run"], name, "tail")][run["seed"]])
            print(f"  {name:11} " + " | ".join(cells) + ("  goal" if goal else ""))
    print("\nrun          rule         cases       seeds within bounds / tail goal, median distance ratio")
    for (run, name, cases), seeds in sorted(table.items()):
        within = sum(meets(f) for f in seeds.values())
        tail = sum(meets_tail(f) for f in seeds.values())
        ratios = sorted(f["distance"] for f in seeds.values())
        print(f"  {run:12} {name:12} {cases:10}  {within}/{len(seeds)}  {tail}/{len(seeds)}  {quantile(ratios, 0.5):5.2f}x")
    for run in sorted({key[0] for key in table}):
        for name in ("closest", "worst-kind", "ensemble-3"):
            met = [seed for seed, f in table[(run, name, "table")].items()
                   if holds(f, table[(run, name, "tail")][seed])]
            print(f"goal ({run}, {name}): bounds on the table cases and the tail goal on {len(met)} of "
                  f"{len(table[(run, name, 'table')])} seeds")


def main(path):
    records = [json.loads(line) for line in open(path) if line.strip()]
    if any(r.get("confirm") for r in records):
        confirm([r for r in records if r.get("confirm")])
        return
    demonstrators = {r["seed"]: r["demonstrator"] for r in records if "demonstrator" in r}
    table = defaultdict(dict)
    for record in records:
        if "targets" in record:
            blocks = ", ".join(f"{b['block']} L1 {b['l1']:.2f}" for b in record["targets"])
            print(f"seed {record['seed']}: fused vs composite mu_E: {blocks}")
    for run in (r for r in records if "run" in r):
        seed, demonstrator = run["seed"], demonstrators[run["seed"]]
        by_index = {it["index"]: it for it in run["iterations"]}
        picks = rules(run)
        rule = run["config"].get("selection", "closest")
        # An ensemble reports its closest member as the selected iteration.
        rule = "closest" if rule == "ensemble" else rule
        assert picks[rule] == run["selected"], (seed, run["run"], rule, picks, run["selected"])
        print(f"\nseed {seed} {run['run']} ({run['train_seconds']:.0f} s to train)")
        print(convergence_line(run))
        rows = [(name, f"iteration {i:2}", figures(by_index[i], demonstrator)) for name, i in picks.items()]
        for ensemble in run["ensembles"]:
            rows.append((f"ensemble-{ensemble['k']}", f"of {ensemble['members']}", figures(ensemble, demonstrator)))
        best = min(run["iterations"], key=lambda it: figures(it, demonstrator)["distance"])
        rows.append(("best-on-validation", f"iteration {best['index']:2}", figures(best, demonstrator)))
        for name, pick, f in rows:
            mark = "tail" if meets_tail(f) else ("bounds" if meets(f) else "")
            print(
                f"  {name:18} {pick:22} distance {f['distance']:5.2f}x radius {f['radius']:5.2f}x "
                f"in view {f['in_view']:5.1f}% p90 {f['p90']:5.2f}x worst {f['worst']:5.2f}x {mark}"
            )
            table[(run["run"], name)][seed] = f
    print("\nrule                           seeds within bounds / tail goal, median distance ratio")
    for (run, name), seeds in sorted(table.items()):
        within = sum(meets(f) for f in seeds.values())
        tail = sum(meets_tail(f) for f in seeds.values())
        ratios = sorted(f["distance"] for f in seeds.values())
        print(f"  {run:10} {name:18} {within}/{len(seeds)}  {tail}/{len(seeds)}  {quantile(ratios, 0.5):5.2f}x")
    convergence_table(records, table)


def convergence_table(records, table):
    """Per run and seed, the loop's convergence and `closest`'s validation flights (markdown):
    the goal is >= 80% of iterations in view, no iteration whose learner was paid a positive
    reward for the lost state, t's final value within 1.5x its best (`loop_goal`), and
    `closest` within the bounds with its tail p90 <= 1.5x and worst <= 3x; the last policy's
    distance to mu_E over the best one's is shown beside it."""
    runs = [r for r in records if "run" in r and r.get("convergence")]
    if not runs:
        return
    print("\n| seed | run | in view | collapses | lost rewarded | t best / final | distance final / best"
          " | `closest`: distance, radius, in view | p90 / worst | goal |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    met = defaultdict(list)
    for run in sorted(runs, key=lambda r: (r["run"], r["seed"])):
        c = run["convergence"]
        f = table[(run["run"], "closest")][run["seed"]]
        loop = loop_goal(c)
        goal = loop and meets_tail(f)
        met[run["run"]].append(goal)
        print(f"| {run['seed']} | {run['run']} | {c['in_view']} of {c['iterations']} | {c['collapses']} | {c['lost_rewarded']}"
              f" | {c['t_best']:.2f} / {c['t_final']:.2f} | {c['distance_ratio']:.2f}x"
              f" | {f['distance']:.2f}x {f['radius']:.2f}x {f['in_view']:.1f}% | {f['p90']:.2f}x / {f['worst']:.2f}x"
              f" | {'yes' if goal else 'no' + ('' if loop else ' (loop)')} |")
    for run, goals in sorted(met.items()):
        print(f"goal ({run}): {sum(goals)} of {len(goals)} seeds")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "tail.jsonl")
