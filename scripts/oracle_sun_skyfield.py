#!/usr/bin/env python3
"""Oracle table for the sun stage: skyfield (the tool Pit30M used) on random times and places.

Writes tests/data/oracle/sun_skyfield.csv with, per row, the UTC time (built from calendar
fields, never from a Unix count: skyfield's `ts.utc(1970, 1, 1, 0, 0, unix)` would count leap
seconds), the place, skyfield's geometric topocentric altitude/azimuth of the sun's centre
(`altaz()` without arguments, Pit30M's definition) and its refracted altitude for 10 C and
1013.25 hPa.

Offline: `pip install skyfield skyfield-data` ships de421.bsp and IERS data.
Run: python3 scripts/oracle_sun_skyfield.py [--out PATH] [--seed 20261214]
"""
import argparse
import csv
import random

from skyfield.api import Loader, wgs84
from skyfield_data import get_skyfield_data_path


def random_instant(rng, first_year, last_year):
    year = rng.randint(first_year, last_year)
    month = rng.randint(1, 12)
    day = rng.randint(1, 28)
    return year, month, day, rng.randint(0, 23), rng.randint(0, 59), rng.randint(0, 59), rng.randint(0, 999_999)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data/oracle/sun_skyfield.csv")
    parser.add_argument("--seed", type=int, default=20261214)
    parser.add_argument("--world", type=int, default=2000, help="random rows 2005-2025, 66S-66N")
    parser.add_argument("--pittsburgh", type=int, default=500, help="random rows in Pittsburgh 2017-2018")
    args = parser.parse_args()

    load = Loader(get_skyfield_data_path())
    ts = load.timescale(builtin=True)
    eph = load("de421.bsp")
    earth, sun = eph["earth"], eph["sun"]
    rng = random.Random(args.seed)

    rows = []
    for i in range(args.world + args.pittsburgh):
        if i < args.world:
            when = random_instant(rng, 2005, 2025)
            lat = rng.uniform(-66.0, 66.0)
            lon = rng.uniform(-180.0, 180.0)
            alt_m = rng.uniform(0.0, 3000.0)
            group = "world"
        else:
            when = random_instant(rng, 2017, 2018)
            lat = rng.uniform(40.35, 40.55)
            lon = rng.uniform(-80.10, -79.85)
            alt_m = rng.uniform(200.0, 400.0)
            group = "pittsburgh"
        year, month, day, hour, minute, second, micros = when
        t = ts.utc(year, month, day, hour, minute, second + micros / 1e6)
        observer = earth + wgs84.latlon(lat, lon, elevation_m=alt_m)
        apparent = observer.at(t).observe(sun).apparent()
        altitude, azimuth, _ = apparent.altaz()
        refracted, _, _ = apparent.altaz(temperature_C=10.0, pressure_mbar=1013.25)
        rows.append({
            "group": group,
            "time_utc": f"{year:04d}-{month:02d}-{day:02d}T{hour:02d}:{minute:02d}:{second:02d}.{micros:06d}Z",
            "lat": f"{lat:.7f}",
            "lon": f"{lon:.7f}",
            "alt_m": f"{alt_m:.2f}",
            "altitude_deg": f"{altitude.degrees:.8f}",
            "azimuth_deg": f"{azimuth.degrees:.8f}",
            "altitude_refracted_deg": f"{refracted.degrees:.8f}",
        })

    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {len(rows)} rows to {args.out}")


if __name__ == "__main__":
    main()
