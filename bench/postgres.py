#!/usr/bin/env python3
"""PostgreSQL benchmark: the sun stage with 1, 2 and 4 worker processes sharing one
PostgreSQL catalogue, next to the same frames in SQLite, and the claim overhead per batch.

Starts a private PostgreSQL server (initdb + pg_ctl in --out, on a free loopback port; as the
`postgres` user when run as root), ingests --frames synthetic frames (bench/gen_manifest.py)
once, then for each worker count clears the sun stage's rows and runs that many
`drivemeta run --stages sun` processes at once. The wall time is from the first start to the
last exit. The server's CPU time over the run (its processes' user and system time, from
/proc), divided by the frames, is what a server needs per claimed and written frame: the
figure to size a server for N workers by. The same workers are run once more with nothing
left to do: what a worker costs the server whatever it does (counting the catalogue's
pending frames at start and end, and one sweep over them), per worker and catalogue frame.
Each worker logs how long its claims took (debug log `claimer busy`); divided by
its batches, that is the claim overhead per batch. The SQLite figure is one process on a
fresh copy of the same frames.

    cargo build --release && python3 bench/postgres.py [--frames 500000] [--batch-size 4096]
    python3 bench/postgres.py --frames 200000 --workers 1 --statements   # where the server's time goes

`--statements` loads pg_stat_statements (which costs time of its own: use it to see where the
time goes, not for the figures) and prints, after each run with work, the statements that
took the server's time: execution time per frame, calls, rows.
"""
import argparse
import glob
import os
import re
import shutil
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def postgres_bin():
    initdb = shutil.which("initdb")
    if initdb:
        return os.path.dirname(os.path.realpath(initdb))
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found:
        sys.exit("PostgreSQL is not installed (apt-get install postgresql)")
    return os.path.dirname(found[-1])


class Server:
    def __init__(self, folder, statements=False):
        self.bin = postgres_bin()
        self.folder = folder
        self.data = os.path.join(folder, "data")
        self.root = os.geteuid() == 0
        shutil.rmtree(folder, ignore_errors=True)
        os.makedirs(folder)
        if self.root:
            subprocess.run(["chown", "-R", "postgres", folder], check=True)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.tool("initdb", "-A", "trust", "-U", "postgres", "--no-sync", "-D", self.data)
        options = f"-p {self.port} -k {folder} -c listen_addresses=127.0.0.1 -c max_connections=100"
        if statements:
            options += " -c shared_preload_libraries=pg_stat_statements -c pg_stat_statements.track=all"
        self.tool("pg_ctl", "-D", self.data, "-o", options, "-l", os.path.join(folder, "log"), "start", "-w")

    def tool(self, name, *args):
        command = [os.path.join(self.bin, name), *args]
        if self.root:
            command = ["runuser", "-u", "postgres", "--"] + command
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)

    def psql(self, database, sql):
        out = subprocess.run([os.path.join(self.bin, "psql"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres",
                              "-d", database, "-X", "-A", "-t", "-q", "-v", "ON_ERROR_STOP=1", "-c", sql],
                             check=True, capture_output=True, text=True)
        return out.stdout.strip()

    def url(self, database):
        return f"postgres://postgres@127.0.0.1:{self.port}/{database}"

    def cpu_seconds(self):
        """The server's CPU time so far (user + system): the postmaster's own, its exited
        children's (the backends of closed connections, reaped by it) and its live ones'."""
        tick = os.sysconf("SC_CLK_TCK")
        with open(os.path.join(self.data, "postmaster.pid")) as f:
            postmaster = int(f.readline())

        def stat(pid):
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            # After the name: state ppid ... utime(12) stime(13) cutime(14) cstime(15), 0-based from state.
            return int(fields[1]), [int(v) for v in fields[11:15]]

        total = sum(stat(postmaster)[1])
        for entry in os.listdir("/proc"):
            if entry.isdigit() and int(entry) != postmaster:
                try:
                    parent, times = stat(entry)
                except (FileNotFoundError, ProcessLookupError):
                    continue
                if parent == postmaster:
                    total += times[0] + times[1]
        return total / tick

    def stop(self):
        self.tool("pg_ctl", "-D", self.data, "stop", "-m", "fast")


def run_workers(drivemeta, catalogue, count, batch_size):
    """`count` sun-stage workers at once: wall seconds, and the claim seconds and batches of each."""
    env = dict(os.environ, RUST_LOG="drivemeta=debug")
    command = [drivemeta, "--catalogue", catalogue, "--progress", "none", "run", "--stages", "sun",
               "--batch-size", str(batch_size)]
    started = time.perf_counter()
    workers = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
               for _ in range(count)]
    outputs = [w.communicate() for w in workers]
    wall = time.perf_counter() - started
    claims = []
    for worker, (out, err) in zip(workers, outputs):
        if worker.returncode != 0:
            sys.exit(f"a worker failed ({worker.returncode}):\n{out}\n{err[-3000:]}")
        busy = re.search(r"claimer busy ([0-9.]+)s", err)
        written = re.search(r"sun: (\d+) frames annotated", out)
        frames = int(written.group(1)) if written else 0
        claims.append((float(busy.group(1)) if busy else 0.0, frames))
    return wall, claims


def top_statements(server, frames):
    """The statements that took the server's time since pg_stat_statements was last reset."""
    return server.psql("bench", f"""
        SELECT round((total_exec_time * 1000 / {frames})::numeric, 3) || ' | ' || calls || ' | ' ||
               rows || ' | ' || regexp_replace(left(query, 140), '\\s+', ' ', 'g')
        FROM pg_stat_statements WHERE dbid = (SELECT oid FROM pg_database WHERE datname = 'bench')
        ORDER BY total_exec_time DESC LIMIT 15""")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=500_000)
    parser.add_argument("--batch-size", type=int, default=4096)
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--statements", action="store_true", help="print where the server's time went (pg_stat_statements)")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    manifest = os.path.join(args.out, f"manifest-{args.frames}.csv")
    if not os.path.exists(manifest):
        subprocess.run([sys.executable, os.path.join(HERE, "gen_manifest.py"), "--frames", str(args.frames),
                        "--out", manifest], check=True, stdout=subprocess.DEVNULL)
    quiet = ["--progress", "none", "--quiet"]

    # SQLite: one process, as the foundation benchmark runs it.
    sqlite = os.path.join(args.out, f"pg-bench-{args.frames}.sqlite")
    for suffix in ("", "-wal", "-shm", ".lock"):
        if os.path.exists(sqlite + suffix):
            os.remove(sqlite + suffix)
    subprocess.run([args.drivemeta, "--catalogue", sqlite, *quiet, "ingest", manifest], check=True,
                   stdout=subprocess.DEVNULL)
    os.sync()
    sqlite_wall, _ = run_workers(args.drivemeta, sqlite, 1, args.batch_size)

    server = Server(os.path.join(args.out, "postgres"), statements=args.statements)
    try:
        server.psql("postgres", "CREATE DATABASE bench")
        url = server.url("bench")
        started = time.perf_counter()
        subprocess.run([args.drivemeta, "--catalogue", url, *quiet, "ingest", manifest], check=True,
                       stdout=subprocess.DEVNULL)
        ingest = time.perf_counter() - started
        server.psql("bench", "ANALYZE")
        if args.statements:
            server.psql("bench", "CREATE EXTENSION pg_stat_statements")
        rows = [("SQLite, 1 process", 1, sqlite_wall, None, None, None)]
        for count in [int(c) for c in args.workers.split(",")]:
            server.psql("bench", "TRUNCATE sun; DELETE FROM leases")
            server.psql("bench", "VACUUM ANALYZE sun")
            time.sleep(1.0)
            if args.statements:
                server.psql("bench", "SELECT pg_stat_statements_reset()")
            cpu_before = server.cpu_seconds()
            wall, claims = run_workers(args.drivemeta, url, count, args.batch_size)
            # The workers' backends exit as their connections close; let the postmaster reap them.
            time.sleep(1.0)
            server_cpu = server.cpu_seconds() - cpu_before
            if args.statements:
                print(f"{count} worker(s): server CPU {server_cpu / args.frames * 1e6:.2f} µs a frame; by statement "
                      "(execution µs a frame, calls, rows):")
                print(top_statements(server, args.frames))
                server.psql("bench", "SELECT pg_stat_statements_reset()")
            # The same workers again with nothing left: what a run costs the server whatever it
            # does (its counts over the catalogue at start and end), to tell apart from the
            # cost per frame.
            cpu_before = server.cpu_seconds()
            run_workers(args.drivemeta, url, count, args.batch_size)
            time.sleep(1.0)
            fixed_cpu = server.cpu_seconds() - cpu_before
            if args.statements:
                print(f"{count} worker(s) with nothing left: server CPU {fixed_cpu / args.frames * 1e6:.2f} µs a "
                      "catalogue frame; by statement (execution µs a catalogue frame, calls, rows):")
                print(top_statements(server, args.frames))
            done = int(server.psql("bench", "SELECT count(*) FROM sun"))
            if done != args.frames:
                sys.exit(f"{count} workers wrote {done} sun rows, expected {args.frames}")
            batches = sum(max(1, -(-frames // args.batch_size)) for _, frames in claims)
            per_batch = sum(busy for busy, _ in claims) / batches
            rows.append((f"PostgreSQL, {count} worker process{'es' if count > 1 else ''}", count, wall, per_batch,
                         server_cpu / args.frames, fixed_cpu / (args.frames * count)))
    finally:
        server.stop()
    report = [
        f"{args.frames:,} frames, sun stage, batches of {args.batch_size}, on {os.cpu_count()} cores "
        f"(PostgreSQL server on the same machine); PostgreSQL ingest took {ingest:.1f} s:",
        "",
        "| catalogue | wall | frames/s | claim per batch | server CPU per frame | a run with nothing left: server CPU per worker and frame |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    micro = lambda v: "-" if v is None else f"{v * 1e6:.1f} µs"
    for name, _, wall, per_batch, cpu, idle in rows:
        claim = "-" if per_batch is None else f"{per_batch * 1000:.1f} ms"
        report.append(f"| {name} | {wall:.2f} s | {args.frames / wall:,.0f} | {claim} | {micro(cpu)} | {micro(idle)} |")
    text = "\n".join(report)
    print(text)
    with open(os.path.join(args.out, "postgres.md"), "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
