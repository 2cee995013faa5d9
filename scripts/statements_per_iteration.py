#!/usr/bin/env python3
"""Database statements per claim and completion, counted in the Postgres server's own log.

    python3 scripts/statements_per_iteration.py [--log PATH] [--durations] [-- BENCH-ARGS...]
    (after cargo build --release --bin abs, or with ABS_BINARY naming the binary; needs a
    superuser on postgres://root@127.0.0.1:5432)

Turns on `log_statement = 'all'` (ALTER SYSTEM, then a reload), runs
`abs bench control-plane --states small --workers 4 --seconds 3 --postgres URL` plus any
BENCH-ARGS (say `--coordinator-binary OLD --states-in default --whole-states` for an older
build), turns it off again, and reads the lines the run added to the server's log: for each
scratch database the bench made (one and two replicas), the statements it logged divided by the
iterations it recorded (`INSERT INTO iterations`), one JSON line each. With `--durations` it sets
`log_min_duration_statement = 0` instead and also sums the server's time per iteration, in all
and for `COMMIT`. The log's default path is
Debian's for Postgres 15; its `log_line_prefix` must name the database (`%d`, Debian's default).
"""
import json, os, re, subprocess, sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ABS = os.environ.get("ABS_BINARY", os.path.join(ROOT, "target", "release", "abs"))
URL = "postgres://root@127.0.0.1:5432/test"


def psql(sql):
    for statement in (sql, "SELECT pg_reload_conf()"):
        subprocess.run(["psql", URL, "-Atqc", statement], check=True, stdout=subprocess.DEVNULL)


def main():
    args = sys.argv[1:]
    log = "/var/log/postgresql/postgresql-15-main.log"
    if args[:1] == ["--log"]:
        log, args = args[1], args[2:]
    durations = args[:1] == ["--durations"]
    if durations:
        args = args[1:]
    if args[:1] == ["--"]:
        args = args[1:]
    setting = "log_min_duration_statement" if durations else "log_statement"
    start = os.path.getsize(log)
    psql(f"ALTER SYSTEM SET {setting} = {'0' if durations else repr('all')}")
    try:
        subprocess.run([ABS, "bench", "control-plane", "--states", "small", "--workers", "4",
                        "--seconds", "3", "--postgres", URL, *args],
                       check=True, stdout=subprocess.DEVNULL)
    finally:
        psql(f"ALTER SYSTEM RESET {setting}")
    with open(log, "rb") as f:
        f.seek(start)
        text = f.read().decode(errors="replace")
    statements, iterations, server_ms, commit_ms = {}, {}, {}, {}
    pattern = re.compile(r"@(abs_bench_\S+) LOG:  (?:duration: ([\d.]+) ms  )?"
                         r"(?:statement|execute [^:]*): (.*)")
    for line in text.splitlines():
        match = pattern.search(line)
        if not match:
            continue
        database, ms, sql = match.groups()
        statements[database] = statements.get(database, 0) + 1
        if sql.startswith("INSERT INTO iterations"):
            iterations[database] = iterations.get(database, 0) + 1
        if ms is not None:
            server_ms[database] = server_ms.get(database, 0.0) + float(ms)
            if sql.startswith("COMMIT"):
                commit_ms[database] = commit_ms.get(database, 0.0) + float(ms)
    if not statements:
        sys.exit(f"no statement of a bench database in {log}: is its log_line_prefix naming %d?")
    for database in sorted(statements):
        count = iterations.get(database, 0)
        line = {"database": database, "statements": statements[database], "iterations": count,
                "per_iteration": statements[database] / count if count else None}
        if durations and count:
            line["server_ms_per_iteration"] = server_ms.get(database, 0.0) / count
            line["commit_ms_per_iteration"] = commit_ms.get(database, 0.0) / count
        print(json.dumps(line))


if __name__ == "__main__":
    main()
