#!/usr/bin/env python3
"""Weather benchmark: the weather stage over the foundation benchmark's 1,000,000-frame
synthetic city, from a warm local source (a Dark Sky cache covering every trip day on a 0.02
degree grid), end to end into SQLite, with peak RSS.

    cargo build --release && python3 bench/foundation.py && python3 bench/weather.py
"""
import argparse
import json
import math
import os
import shutil
import sqlite3
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--rounds", type=int, default=3, help="runs on fresh copies; the median is reported")
    args = parser.parse_args()
    source = os.path.join(args.out, f"catalogue-{args.frames}.sqlite")
    if not os.path.exists(source):
        sys.exit(f"{source} missing: run bench/foundation.py --frames {args.frames} first")
    catalogue = os.path.join(args.out, f"weather-{args.frames}.sqlite")
    db = sqlite3.connect(source)
    days = [row[0] for row in db.execute("SELECT DISTINCT time_ns / 86400000000000 FROM frames")]
    db.close()
    cache = os.path.join(args.out, "darksky-city")
    shutil.rmtree(cache, ignore_errors=True)
    os.makedirs(cache)
    cells = [(40.39 + 0.02 * i, -80.05 + 0.02 * j) for i in range(6) for j in range(6)]
    for day in set(days) | {d + 1 for d in days}:
        for lat, lon in cells:
            hours = [{"time": day * 86400 + 3600 * h, "temperature": 10 + 5 * math.sin(h / 24 * 6.28),
                      "humidity": 0.7, "cloudCover": 0.4, "windSpeed": 3.0, "visibility": 16.09,
                      "precipIntensity": 0.0} for h in range(24)]
            with open(os.path.join(cache, f"{lat:.2f}_{lon:.2f}_{day}.json"), "w") as f:
                json.dump({"latitude": lat, "longitude": lon, "hourly": {"data": hours}, "flags": {"units": "si"}}, f)
    config = os.path.join(args.out, "weather-bench.toml")
    with open(config, "w") as f:
        f.write(f'[weather]\nproviders = ["darksky"]\ndarksky = {{ path = "{cache}", max_distance_km = 10 }}\n')
    base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    rounds = []
    for _ in range(args.rounds):
        for suffix in ("", "-wal", "-shm"):
            if os.path.exists(catalogue + suffix):
                os.remove(catalogue + suffix)
        shutil.copy(source, catalogue)
        os.sync()  # the copy's write-back would otherwise overlap the run
        rounds.append(measured(base + ["run", "--stages", "weather", "--config", config]))
    rounds.sort()
    wall, rss = rounds[len(rounds) // 2]
    print("rounds (wall s): " + ", ".join(f"{w:.2f}" for w, _ in rounds))
    files = len(os.listdir(cache))
    report = "\n".join([
        "| step | frames | wall | frames/s | peak RSS | source |",
        "|---|---:|---:|---:|---:|---|",
        f"| run --stages weather (Dark Sky cache, UV computed), median of {args.rounds} | {args.frames:,} | {wall:.2f} s | {args.frames / wall:,.0f} | {rss:.0f} MiB | {files} responses |",
    ])
    print(report)
    with open(os.path.join(args.out, "weather.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
