#!/usr/bin/env python3
"""Foundation benchmark: ingest and the sun stage end to end into SQLite, with peak RSS, side
by side with the Python baseline (pvlib's vectorised SPA + sqlite3 executemany), in one run.

    cargo build --release
    python3 bench/foundation.py [--frames 1000000] [--frames 3000000 ...] [--out bench/out]

Prints a Markdown table (also written to OUT/foundation.md). Needs numpy and pvlib for the
baseline (pip install numpy pvlib).
"""
import argparse
import datetime
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def measured(command, env=None):
    """Runs a command; returns (wall seconds, peak RSS in MiB) of that process alone.

    The peak comes from GNU time (`/usr/bin/time -f %M`) where it is installed: a child forked
    straight from this Python process would report the parent's RSS at the fork when that is
    larger (Linux carries the high-water mark across exec), and a benchmark's Python grows."""
    gnu_time = shutil.which("time") if os.path.exists("/usr/bin/time") else None
    with tempfile.NamedTemporaryFile(mode="r", suffix=".rss") as rss_file:
        wrapped = (["/usr/bin/time", "-f", "%M", "-o", rss_file.name] + command) if gnu_time else command
        started = time.perf_counter()
        process = subprocess.Popen(wrapped, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - started
        stderr = process.stderr.read().decode(errors="replace")
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            sys.exit(f"{' '.join(command)} failed with exit code {code}:\n{stderr}")
        if gnu_time:
            return wall, int(rss_file.read().strip().splitlines()[-1]) / 1024
    return wall, usage.ru_maxrss / 1024


def remove_catalogue(path):
    """Removes a SQLite catalogue and its companion files, so that a run starts fresh."""
    for suffix in ("", "-wal", "-shm", ".lock", ".checked"):
        if os.path.exists(path + suffix):
            os.remove(path + suffix)


def run_seconds(catalogue):
    """The last run's duration from the catalogue (the stage's work, model loading excluded)."""
    db = sqlite3.connect(catalogue)
    started, finished = db.execute("SELECT started_at, finished_at FROM runs ORDER BY run_id DESC LIMIT 1").fetchone()
    db.close()
    parse = lambda t: datetime.datetime.fromisoformat(t.replace("Z", "+00:00"))  # noqa: E731
    return (parse(finished) - parse(started)).total_seconds()


def bench(frames, out, drivemeta):
    manifest = os.path.join(out, f"manifest-{frames}.csv")
    catalogue = os.path.join(out, f"catalogue-{frames}.sqlite")
    baseline_db = os.path.join(out, f"baseline-{frames}.sqlite")
    if not os.path.exists(manifest):
        subprocess.run([sys.executable, os.path.join(HERE, "gen_manifest.py"), "--frames", str(frames),
                        "--out", manifest], check=True, stdout=subprocess.DEVNULL)
    for path in (catalogue, baseline_db):
        remove_catalogue(path)
    quiet = [drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    ingest = measured(quiet + ["ingest", manifest])
    shutil.copy(catalogue, baseline_db)  # the same frames for the baseline, checkpointed on close
    sun = measured(quiet + ["run", "--stages", "sun"])
    baseline = measured([sys.executable, os.path.join(HERE, "sun_baseline.py"), baseline_db])
    size = os.path.getsize(catalogue)
    return {
        "frames": frames,
        "ingest_s": ingest[0], "ingest_rss": ingest[1],
        "sun_s": sun[0], "sun_rss": sun[1],
        "baseline_s": baseline[0], "baseline_rss": baseline[1],
        "bytes_per_frame": size / frames,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, action="append", help="catalogue size (repeatable); default 1,000,000")
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if not os.path.exists(args.drivemeta):
        sys.exit(f"{args.drivemeta} not found: run `cargo build --release` first")
    results = [bench(n, args.out, args.drivemeta) for n in (args.frames or [1_000_000])]

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    lines = [
        f"Machine: {os.cpu_count()} CPUs ({cpu}); {time.strftime('%Y-%m-%d')}; `python3 bench/foundation.py`",
        "",
        "| frames | ingest rows/s | ingest peak RSS | sun frames/s | sun peak RSS | baseline frames/s | baseline peak RSS | drivemeta / baseline | catalogue bytes/frame |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r['frames']:,} | {r['frames'] / r['ingest_s']:,.0f} | {r['ingest_rss']:.0f} MiB "
            f"| {r['frames'] / r['sun_s']:,.0f} | {r['sun_rss']:.0f} MiB "
            f"| {r['frames'] / r['baseline_s']:,.0f} | {r['baseline_rss']:.0f} MiB "
            f"| {r['baseline_s'] / r['sun_s']:.2f}x | {r['bytes_per_frame']:.0f} |")
    report = "\n".join(lines)
    print(report)
    with open(os.path.join(args.out, "foundation.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
