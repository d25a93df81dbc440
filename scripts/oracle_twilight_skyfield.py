#!/usr/bin/env python3
"""Oracle table for the sun stage's time of day: skyfield's day/twilight phases around sunrise,
sunset and the twilight edges, at latitudes from the equator to 78 N (midsummer, midwinter,
the equinoxes and random days).

For each place and day, skyfield's `almanac.dark_twilight_day` (day: the sun's centre above
-0.8333 degrees geometric, as sunrise tables define it; then civil to -6, nautical to -12,
astronomical to -18) gives the instants the phase changes. The table samples instants around
each change (within 20 minutes, most within 2) and across the whole day, and leaves out those
within 5 s of a change: drivemeta's altitude is within 0.0003 degrees of skyfield's, which is
at most 0.1 s of the sun's motion, so the phase of every row is decided beyond doubt. Where
the sun does not rise (polar winter) or set (polar summer) a day has no change: the random
instants cover it.

Per row: the UTC time (from calendar fields), the place, skyfield's geometric altitude, its
phase (0 dark, 1 astronomical, 2 nautical, 3 civil, 4 day) and whether the altitude is growing
(skyfield's altitude 30 s later against 30 s earlier).

Offline: `pip install skyfield skyfield-data` ships de421.bsp and IERS data.
Run: python3 scripts/oracle_twilight_skyfield.py [--out PATH] [--seed 20261223]
"""
import argparse
import csv
import datetime as dt
import random
import warnings

from skyfield import almanac
from skyfield.api import Loader, wgs84
from skyfield_data import get_skyfield_data_path

# (group, latitude, longitude, height): the equator, southern mid-latitudes, Pittsburgh,
# northern Europe, 60 N (white nights), 65 N, 70 N and 78 N (midnight sun, polar night).
PLACES = [
    ("equator", 0.3, 32.6, 1190.0),
    ("sydney", -33.87, 151.21, 40.0),
    ("pittsburgh", 40.44, -79.99, 300.0),
    ("hamburg", 53.55, 9.99, 10.0),
    ("lat60", 60.17, 24.94, 20.0),
    ("lat65", 65.01, 25.47, 15.0),
    ("lat70", 69.65, 18.96, 10.0),
    ("lat78", 78.22, 15.65, 10.0),
]
FIXED_DAYS = [(2021, 6, 21), (2021, 12, 21), (2022, 3, 20), (2022, 9, 23)]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data/oracle/sun_twilight_skyfield.csv")
    parser.add_argument("--seed", type=int, default=20261223)
    parser.add_argument("--random-days", type=int, default=4, help="random days 2010-2025 per place")
    parser.add_argument("--per-change", type=int, default=6, help="instants around each phase change")
    parser.add_argument("--per-day", type=int, default=12, help="random instants across each day")
    args = parser.parse_args()

    warnings.simplefilter("ignore", RuntimeWarning)  # skyfield-data's "expired" IERS notice
    load = Loader(get_skyfield_data_path())
    ts = load.timescale(builtin=True)
    eph = load("de421.bsp")
    earth, sun = eph["earth"], eph["sun"]
    rng = random.Random(args.seed)

    rows = []
    for group, lat, lon, height in PLACES:
        place = wgs84.latlon(lat, lon, elevation_m=height)
        phase_at = almanac.dark_twilight_day(eph, place)
        observer = earth + place
        days = list(FIXED_DAYS)
        for _ in range(args.random_days):
            days.append((rng.randint(2010, 2025), rng.randint(1, 12), rng.randint(1, 28)))
        for year, month, day in days:
            start = dt.datetime(year, month, day, tzinfo=dt.timezone.utc)
            # The local day: from local midnight by longitude, so both twilights fall in it.
            start -= dt.timedelta(hours=lon / 15.0)
            t0, t1 = ts.from_datetime(start), ts.from_datetime(start + dt.timedelta(days=1))
            changes, _ = almanac.find_discrete(t0, t1, phase_at)
            change_times = [c.utc_datetime() for c in changes]
            instants = []
            for change in change_times:
                for i in range(args.per_change):
                    limit = 120.0 if i < args.per_change - 2 else 1200.0
                    instants.append(change + dt.timedelta(seconds=rng.choice([-1, 1]) * rng.uniform(5.0, limit)))
            for _ in range(args.per_day):
                instants.append(start + dt.timedelta(seconds=rng.uniform(0.0, 86400.0)))
            for instant in instants:
                if any(abs((instant - change).total_seconds()) < 5.0 for change in change_times):
                    continue
                # Whole microseconds, written and read the same way by both sides.
                instant = instant.replace(microsecond=instant.microsecond)
                t = ts.from_datetime(instant)
                altitude, _, _ = observer.at(t).observe(sun).apparent().altaz()
                before = observer.at(ts.from_datetime(instant - dt.timedelta(seconds=30))).observe(sun).apparent()
                after = observer.at(ts.from_datetime(instant + dt.timedelta(seconds=30))).observe(sun).apparent()
                rising = after.altaz()[0].degrees > before.altaz()[0].degrees
                rows.append({
                    "group": group,
                    "time_utc": instant.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
                    "lat": f"{lat:.7f}",
                    "lon": f"{lon:.7f}",
                    "alt_m": f"{height:.2f}",
                    "altitude_deg": f"{altitude.degrees:.8f}",
                    "phase": int(phase_at(t)),
                    "rising": int(rising),
                })

    rows.sort(key=lambda r: (r["group"], r["time_utc"]))
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {len(rows)} rows to {args.out}")


if __name__ == "__main__":
    main()
