#!/usr/bin/env python3
"""Bytes an experiment takes in the store, at the paper's defaults, under each --retention.

    python3 scripts/experiment_bytes.py     (after cargo build --release --bin abs)

For each retention setting, `abs up` on a fresh SQLite directory (one local worker) runs IRL on
climb (16 iterations) and composite IRL on combined (50 iterations), 100 DQN episodes an
iteration, with the final evaluation on 5 cases. Once both have ended, each is deleted through
the API; the bytes each delete frees (the database's size after VACUUM INTO, with the files of
its learner-state directory, before and after) are its bytes. Prints one JSON line per setting; what is left after both deletes, less the
empty store's size, should be 0.
"""
import json, os, re, shutil, sqlite3, subprocess, tempfile, time, urllib.request
ABS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "target", "release", "abs")
def req(method, url, body=None):
    r = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method)
    if body is not None: r.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(r, timeout=60) as resp: return json.loads(resp.read() or b"null")
def vacuumed(db, out):
    if os.path.exists(out): os.remove(out)
    c = sqlite3.connect(db); c.execute(f"VACUUM INTO '{out}'"); c.close()
    states = db + "-states"
    files = sum(os.path.getsize(os.path.join(states, f)) for f in os.listdir(states)) if os.path.isdir(states) else 0
    return os.path.getsize(out) + files
work = tempfile.mkdtemp(prefix="abs-bytes-")
procs = {}
for retention in ["all", "selected"]:
    d = os.path.join(work, retention); shutil.rmtree(d, ignore_errors=True); os.makedirs(d)
    p = subprocess.Popen([ABS, "up", "--data-dir", d, "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1", "--retention", retention],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env={**os.environ, "ABS_LOG": "warn"})
    for line in p.stderr:
        m = re.search(r"listening http=(\S+)", line)
        if m: break
    api = f"http://{m.group(1)}/api/v1"
    time.sleep(1)
    base = vacuumed(f"{d}/abs.db", f"{d}/base.db")
    sets = {s["task"]: s["id"] for s in req("GET", f"{api}/demonstrations")["items"]}
    ids = {}
    for task in ["climb", "combined"]:
        ids[task] = req("POST", f"{api}/experiments", {"method": "irl", "task": task, "demonstrations": [sets[task]], "seed": 1})["id"]
    procs[retention] = (p, api, d, base, ids)
start = time.time()
results = {}
for retention, (p, api, d, base, ids) in procs.items():
    for task, eid in ids.items():
        while True:
            e = req("GET", f"{api}/experiments/{eid}")
            if e["status"] in ("succeeded", "failed", "cancelled"): break
            time.sleep(5)
        results[(retention, task)] = (e["status"], len(e["iterations"]))
    time.sleep(2)
    before = vacuumed(f"{d}/abs.db", f"{d}/after.db")
    sizes = {}
    for task, eid in ids.items():
        req("DELETE", f"{api}/experiments/{eid}")
        time.sleep(1)
        now = vacuumed(f"{d}/abs.db", f"{d}/after-{task}.db")
        sizes[task] = before - now
        before = now
    print(json.dumps({"retention": retention, "experiments": {k[1]: v for k, v in results.items() if k[0] == retention}, "bytes_freed_by_delete": sizes, "left_after_deletes_minus_base": before - base}), flush=True)
    p.terminate()
print("wall", time.time() - start)
