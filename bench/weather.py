#!/usr/bin/env python3
"""Weather benchmark: the weather stage over the foundation benchmark's 1,000,000-frame
synthetic city, from a warm local source, end to end into SQLite, with peak RSS. Sources:
a Dark Sky cache covering every trip day on a 0.02 degree grid (default), or the Open-Meteo
cache in the catalogue holding every grid-point day the frames need (`--source open-meteo`;
the archive's URL is a closed port, so a request would fail the run: the run scans the
selection for its requests, finds none, and attaches from the cache).

    cargo build --release && python3 bench/foundation.py && python3 bench/weather.py
    python3 bench/weather.py --source open-meteo
    python3 bench/weather.py --as-left-by-a-command   # as a nightly job finds its catalogue

Each round copies the catalogue fresh, so drivemeta checks it at open (`quick_check`, once
per change of the file). A nightly job's catalogue is as the night before's last command
left it: `--as-left-by-a-command` runs `run --stages sun` (nothing to do; untimed) on each
copy first, so a build that records the catalogue found whole skips the check, as it would
there. A build without that record checks either way.
"""
import argparse
import json
import math
import os
import shutil
import sqlite3
import subprocess
import sys
import time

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
    parser.add_argument("--source", choices=["darksky", "open-meteo"], default="darksky")
    parser.add_argument("--as-left-by-a-command", action="store_true",
                        help="run a command with nothing to do on each copy first (untimed)")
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
    base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    if args.source == "darksky":
        with open(config, "w") as f:
            f.write(f'[weather]\nproviders = ["darksky"]\ndarksky = {{ path = "{cache}", max_distance_km = 10 }}\n')
    else:
        source = open_meteo_source(source, args, base, config)
    rounds = []
    for _ in range(args.rounds):
        for suffix in ("", "-wal", "-shm"):
            if os.path.exists(catalogue + suffix):
                os.remove(catalogue + suffix)
        shutil.copy(source, catalogue)
        if args.as_left_by_a_command:
            subprocess.run(base + ["run", "--stages", "sun"], check=True, stdout=subprocess.DEVNULL)
        os.sync()  # the copy's write-back would otherwise overlap the run
        rounds.append(measured(base + ["run", "--stages", "weather", "--config", config]))
    rounds.sort()
    wall, rss = rounds[len(rounds) // 2]
    print("rounds (wall s): " + ", ".join(f"{w:.2f}" for w, _ in rounds))
    if args.source == "darksky":
        what, size = "Dark Sky cache", f"{len(os.listdir(cache))} responses"
    else:
        db = sqlite3.connect(source)
        days = db.execute("SELECT count(*) FROM weather_fetches").fetchone()[0]
        db.close()
        what, size = "Open-Meteo cache in the catalogue", f"{days} grid-point days"
    report = "\n".join([
        "| step | frames | wall | frames/s | peak RSS | source |",
        "|---|---:|---:|---:|---:|---|",
        f"| run --stages weather ({what}, UV computed), median of {args.rounds} | {args.frames:,} | {wall:.2f} s | {args.frames / wall:,.0f} | {rss:.0f} MiB | {size} |",
    ])
    print(report)
    with open(os.path.join(args.out, f"weather-{args.source}.md"), "w") as f:
        f.write(report + "\n")


def open_meteo_source(source, args, base, config):
    """A copy of the city's catalogue, migrated, with every (grid point, UTC day) its frames
    need in the Open-Meteo cache (complete days); the config points at a closed port."""
    with open(config, "w") as f:
        f.write('[weather]\nproviders = ["open-meteo"]\n[weather.open_meteo]\n'
                'base_url = "http://127.0.0.1:9"\ngrid_deg = 0.25\ntimeout_s = 1\nattempts = 1\n')
    warm = os.path.join(args.out, f"weather-om-{args.frames}.sqlite")
    for suffix in ("", "-wal", "-shm"):
        if os.path.exists(warm + suffix):
            os.remove(warm + suffix)
    shutil.copy(source, warm)
    subprocess.run([args.drivemeta, "--catalogue", warm, "--quiet", "status"], check=True, stdout=subprocess.DEVNULL)
    db = sqlite3.connect(warm)
    # The grid points and days the frames need (an hour either side), as drivemeta keys them.
    pairs = db.execute(
        """SELECT DISTINCT round(lat / 0.25) * 0.25, round(lon / 0.25) * 0.25, day FROM (
               SELECT lat, lon, CAST((time_ns / 1000000000 - 3600) / 86400 AS INTEGER) AS day FROM frames
               UNION SELECT lat, lon, CAST((time_ns / 1000000000 + 3600) / 86400 AS INTEGER) FROM frames)"""
    ).fetchall()
    now = time.time()
    fetched_at = time.strftime("%Y-%m-%dT%H:%M:%S.000Z", time.gmtime(now))
    hours, fetches = [], []
    for lat, lon, day in pairs:
        key = f"{lat:.4f},{lon:.4f}"
        fetches.append(("open-meteo", key, day, fetched_at, 0, now))
        for h in range(24):
            hours.append(("open-meteo", key, day * 86400 + 3600 * h, lat, lon, 0.0, None, None,
                          10 + 5 * math.sin(h / 24 * 6.28), 70.0, 40.0, 3.0))
    columns = [row[1] for row in db.execute("PRAGMA table_info(weather_fetches)")]
    if "missing_hours" not in columns:  # a drivemeta before schema 10 (--drivemeta of an older build)
        fetches = [f[:4] for f in fetches]
    db.executemany(f"INSERT OR REPLACE INTO weather_fetches VALUES ({', '.join('?' * len(fetches[0]))})", fetches)
    db.executemany("INSERT OR REPLACE INTO weather_hours (provider, location_key, hour, latitude, longitude, "
                   "precipitation_mm_h, visibility_km, uv_index, temperature_c, humidity_pct, cloud_cover_pct, "
                   "wind_speed_m_s) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", hours)
    db.commit()
    db.close()
    return warm


if __name__ == "__main__":
    main()
