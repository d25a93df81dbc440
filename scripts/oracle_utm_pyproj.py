#!/usr/bin/env python3
"""Oracle table for the UTM inverse: pyproj (PROJ) EPSG:32617 -> EPSG:4326 on random points
over the Pit30M extent (Pittsburgh, with a margin) and across the whole of zone 17N.

Writes tests/data/oracle/utm_pyproj.csv: easting, northing, lat, lon (PROJ's answer).
    pip install pyproj && python3 scripts/oracle_utm_pyproj.py [--seed 1]
"""
import argparse
import csv
import random

from pyproj import Transformer


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data/oracle/utm_pyproj.csv")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--pittsburgh", type=int, default=1500)
    parser.add_argument("--zone", type=int, default=500)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    to_wgs84 = Transformer.from_crs("EPSG:32617", "EPSG:4326", always_xy=True)
    rows = []
    for i in range(args.pittsburgh + args.zone):
        if i < args.pittsburgh:
            # Pit30M's extent is about 40.35-40.55 N, 80.10-79.85 W; take a margin.
            easting, northing, group = rng.uniform(570_000, 605_000), rng.uniform(4_465_000, 4_492_000), "pittsburgh"
        else:
            easting, northing, group = rng.uniform(170_000, 830_000), rng.uniform(0, 9_300_000), "zone"
        easting, northing = round(easting, 4), round(northing, 4)  # transform exactly what is written
        lon, lat = to_wgs84.transform(easting, northing)
        rows.append({"group": group, "easting": f"{easting:.4f}", "northing": f"{northing:.4f}",
                     "lat": f"{lat:.12f}", "lon": f"{lon:.12f}"})
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {len(rows)} rows to {args.out}")


if __name__ == "__main__":
    main()
