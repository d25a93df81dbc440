#!/usr/bin/env python3
"""The baseline a team would script for the sun stage: pvlib's SPA vectorised with numpy,
read from and written to SQLite with the standard sqlite3 module (executemany).

It reads the frames of a drivemeta catalogue (the same rows drivemeta's sun stage reads),
computes geometric and apparent elevation and azimuth for each, and writes them to its own
table `baseline_sun` in the same file, in chunks so that memory stays bounded.

    python3 bench/sun_baseline.py CATALOGUE [--chunk 250000]
"""
import argparse
import sqlite3
import time

import numpy as np
from pvlib import spa


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("catalogue")
    parser.add_argument("--chunk", type=int, default=250_000)
    args = parser.parse_args()
    started = time.perf_counter()
    db = sqlite3.connect(args.catalogue)
    db.execute("PRAGMA journal_mode = WAL")
    db.execute("PRAGMA synchronous = NORMAL")
    db.execute("DROP TABLE IF EXISTS baseline_sun")
    db.execute("CREATE TABLE baseline_sun (frame_id INTEGER PRIMARY KEY, altitude_deg REAL, azimuth_deg REAL,"
               " altitude_refracted_deg REAL)")
    reader = db.cursor()
    reader.execute("SELECT frame_id, time_ns, lat, lon, coalesce(alt_m, 0) FROM frames ORDER BY frame_id")
    frames = 0
    while True:
        rows = reader.fetchmany(args.chunk)
        if not rows:
            break
        data = np.array(rows, dtype=np.float64)
        frame_id = data[:, 0].astype(np.int64)
        unixtime = data[:, 1] / 1e9
        lat, lon, alt = data[:, 2], data[:, 3], data[:, 4]
        # delta T for 2017-2018 (TT - UT1), as a scripted job would hard-code it.
        delta_t = 68.8
        # pvlib's vectorised NREL SPA (what pvlib.solarposition.spa_python(how='numpy') runs):
        # returns apparent zenith, zenith, apparent elevation, elevation, azimuth, eot.
        _, _, e, e0, phi, _ = spa.solar_position_numpy(
            unixtime, lat, lon, alt, 1013.25, 10.0, delta_t, 0.5667, numthreads=1)
        db.executemany("INSERT INTO baseline_sun VALUES (?, ?, ?, ?)",
                       zip(frame_id.tolist(), e0.tolist(), phi.tolist(), e.tolist()))
        db.commit()
        frames += len(rows)
    elapsed = time.perf_counter() - started
    print(f"baseline: {frames} frames in {elapsed:.2f} s, {frames / elapsed:.0f} frames/s")


if __name__ == "__main__":
    main()
