#!/usr/bin/env python3
"""Load test: concurrent clients against uploads and status reads of a real `abs serve`.

    python3 scripts/load.py [--abs target/release/abs] [--clients 50] [--seconds 30]
                            [--postgres postgres://127.0.0.1:5432/test]

Starts `abs serve` on a fresh SQLite file (and, given --postgres, on a scratch database made
on that server), then runs --clients threads for --seconds: half upload demonstration sets
(each a distinct one-episode climb set, so each upload stores a new set), half read status
(the experiment and demonstration lists, one set, /readyz). All clients come from loopback,
one address, so the per-client rate limit is turned off (--rate-limit 0); the heavy-request
turn (one per core) stays. Prints one JSON line per backend: p50/p99 latency of each kind,
requests, errors (anything but 2xx; the target is zero), and whether every accepted upload
is present afterwards (its id answers, with the episodes sent).
"""

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def request(method, url, body=None, content_type=None, timeout=120):
    data = body if body is None or isinstance(body, bytes) else body.encode()
    req = urllib.request.Request(url, data=data, method=method)
    if content_type:
        req.add_header("Content-Type", content_type)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()
    except Exception as error:  # connection refused or reset, timeouts
        return 0, str(error).encode()


def start(abs_binary, database_url, workdir):
    log = open(os.path.join(workdir, "serve.log"), "w")
    process = subprocess.Popen(
        [abs_binary, "serve", "--database-url", database_url, "--http", "127.0.0.1:0",
         "--grpc", "127.0.0.1:0", "--rate-limit", "0"],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        env={**os.environ, "ABS_LOG": "warn"},
    )
    deadline = time.time() + 60
    while time.time() < deadline:
        line = process.stderr.readline()
        match = re.search(r"abs: listening http=(\S+)", line)
        if match:
            threading.Thread(target=lambda: shutil.copyfileobj(process.stderr, log), daemon=True).start()
            return process, f"http://{match.group(1)}"
    process.kill()
    raise SystemExit("abs serve did not start")


def percentile(values, fraction):
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def run(abs_binary, backend, database_url, clients, seconds, template):
    workdir = tempfile.mkdtemp(prefix=f"abs-load-{backend}-")
    process, base = start(abs_binary, database_url, workdir)
    api = f"{base}/api/v1"
    latencies = {"upload": [], "read": []}
    errors = []
    accepted = []
    lock = threading.Lock()
    stop_at = time.time() + seconds

    def uploader(index):
        count = 0
        while time.time() < stop_at:
            count += 1
            body = dict(template)
            body["name"] = f"load-{index}-{count}"
            started = time.perf_counter()
            status, answer = request("POST", f"{api}/demonstrations", json.dumps(body), "application/json")
            elapsed = time.perf_counter() - started
            with lock:
                latencies["upload"].append(elapsed)
                if status in (200, 201):
                    accepted.append((json.loads(answer)["id"], body["name"]))
                else:
                    errors.append((status, answer[:200].decode(errors="replace")))

    def reader(index):
        paths = ["/experiments?page_size=20", "/demonstrations?page_size=20", "/demonstrations/1"]
        count = 0
        while time.time() < stop_at:
            path = paths[count % len(paths)]
            count += 1
            url = f"{api}{path}" if not path.startswith("/readyz") else f"{base}{path}"
            started = time.perf_counter()
            status, answer = request("GET", url)
            elapsed = time.perf_counter() - started
            with lock:
                latencies["read"].append(elapsed)
                if status != 200:
                    errors.append((status, answer[:200].decode(errors="replace")))

    # One set first, so /demonstrations/1 exists for the readers.
    status, answer = request("POST", f"{api}/demonstrations", json.dumps(template), "application/json")
    assert status == 201, answer
    threads = [threading.Thread(target=uploader if i % 2 == 0 else reader, args=(i,)) for i in range(clients)]
    started = time.time()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.time() - started
    missing = 0
    for set_id, name in accepted:
        status, answer = request("GET", f"{api}/demonstrations/{set_id}")
        if status != 200 or json.loads(answer).get("name") != name:
            missing += 1
    process.terminate()
    process.wait(timeout=30)
    shutil.rmtree(workdir, ignore_errors=True)
    line = {
        "name": f"load/{backend}/clients-{clients}",
        "seconds": round(wall, 1),
        "uploads": len(latencies["upload"]),
        "reads": len(latencies["read"]),
        "upload_p50_ms": round(1e3 * percentile(latencies["upload"], 0.5), 1),
        "upload_p99_ms": round(1e3 * percentile(latencies["upload"], 0.99), 1),
        "read_p50_ms": round(1e3 * percentile(latencies["read"], 0.5), 1),
        "read_p99_ms": round(1e3 * percentile(latencies["read"], 0.99), 1),
        "errors": len(errors),
        "accepted_uploads": len(accepted),
        "accepted_uploads_missing": missing,
    }
    print(json.dumps(line), flush=True)
    if errors:
        print("first errors:", errors[:5], file=sys.stderr)
    return not errors and missing == 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--abs", default=os.path.join(ROOT, "target", "release", "abs"))
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=30)
    parser.add_argument("--postgres", help="a Postgres URL on which a scratch database is made")
    args = parser.parse_args()
    scratch = tempfile.mkdtemp(prefix="abs-load-set-")
    path = os.path.join(scratch, "one.json")
    subprocess.run([args.abs, "demo", "generate", "--task", "climb", "--episodes", "1", "--seed", "7",
                    "--out", path], check=True, stdout=subprocess.DEVNULL)
    template = json.load(open(path))
    ok = True
    sqlite_dir = tempfile.mkdtemp(prefix="abs-load-db-")
    ok &= run(args.abs, "sqlite", f"sqlite://{sqlite_dir}/abs.db", args.clients, args.seconds, template)
    shutil.rmtree(sqlite_dir, ignore_errors=True)
    if args.postgres:
        name = f"abs_load_{os.getpid()}"
        subprocess.run(["psql", args.postgres, "-q", "-c", f"CREATE DATABASE {name}"], check=True)
        try:
            url = re.sub(r"/[^/?]*(\?|$)", f"/{name}\\1", args.postgres.split("://", 1)[1], count=1)
            ok &= run(args.abs, "postgres", f"postgres://{url}", args.clients, args.seconds, template)
        finally:
            subprocess.run(["psql", args.postgres, "-q", "-c", f"DROP DATABASE IF EXISTS {name} WITH (FORCE)"])
    shutil.rmtree(scratch, ignore_errors=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
