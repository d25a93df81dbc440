#!/usr/bin/env python3
"""The sun as a per-frame script with skyfield (what Pit30M's metadata used): for each frame
of a drivemeta catalogue, the sun's geometric and refracted altitude and its azimuth, written
to a table `skyfield_sun` in the same file with sqlite3.

    python3 bench/sun_skyfield.py CATALOGUE [--frames N]
Prints one JSON line: frames, seconds, frames_per_s. Offline: skyfield-data ships de421.bsp.
"""
import argparse
import datetime
import json
import sqlite3
import time

from skyfield.api import Loader, wgs84
from skyfield_data import get_skyfield_data_path


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("catalogue")
    parser.add_argument("--frames", type=int, default=10_000)
    args = parser.parse_args()
    load = Loader(get_skyfield_data_path())
    ts = load.timescale(builtin=True)
    eph = load("de421.bsp")
    earth, sun = eph["earth"], eph["sun"]
    started = time.perf_counter()
    db = sqlite3.connect(args.catalogue)
    db.execute("DROP TABLE IF EXISTS skyfield_sun")
    db.execute("CREATE TABLE skyfield_sun (frame_id INTEGER PRIMARY KEY, altitude_deg REAL, azimuth_deg REAL,"
               " altitude_refracted_deg REAL)")
    rows = db.execute("SELECT frame_id, time_ns, lat, lon, coalesce(alt_m, 0) FROM frames ORDER BY frame_id LIMIT ?",
                      (args.frames,)).fetchall()
    out = []
    for frame_id, time_ns, lat, lon, alt_m in rows:
        # Calendar fields, not a Unix count (skyfield's utc() would count leap seconds).
        when = datetime.datetime.fromtimestamp(time_ns // 1_000_000_000, datetime.timezone.utc)
        t = ts.utc(when.year, when.month, when.day, when.hour, when.minute, when.second + (time_ns % 1_000_000_000) / 1e9)
        apparent = (earth + wgs84.latlon(lat, lon, elevation_m=alt_m)).at(t).observe(sun).apparent()
        altitude, azimuth, _ = apparent.altaz()
        refracted, _, _ = apparent.altaz(temperature_C=10.0, pressure_mbar=1013.25)
        out.append((frame_id, altitude.degrees, azimuth.degrees, refracted.degrees))
    db.executemany("INSERT INTO skyfield_sun VALUES (?, ?, ?, ?)", out)
    db.commit()
    seconds = time.perf_counter() - started
    print(json.dumps({"frames": len(rows), "seconds": seconds, "frames_per_s": len(rows) / seconds}))


if __name__ == "__main__":
    main()
