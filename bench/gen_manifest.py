#!/usr/bin/env python3
"""Synthetic Pittsburgh-like trips at 10 Hz as a drivemeta manifest (CSV), streamed row by row.

Each trip starts at a random time in Jan 2017 - Feb 2018 and a random place in a ~7 x 7 km box
around downtown Pittsburgh, drives at 8-15 m/s with a slowly turning heading, and records a
front camera frame every 0.1 s (with heading) and a LiDAR sweep every 0.1 s offset by 50 ms;
`--lidar-share` sets the share of LiDAR rows (Pit30M: about 1 in 10).

    python3 bench/gen_manifest.py --frames 1000000 --out /tmp/pit.csv [--seed 1]
"""
import argparse
import math
import random

START = 1483228800  # 2017-01-01T00:00:00Z
END = 1519862400    # 2018-03-01T00:00:00Z
LAT0, LON0 = 40.4406, -79.9959


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--trip-frames", type=int, default=20_000, help="frames per trip")
    parser.add_argument("--lidar-share", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    written = 0
    trip = 0
    with open(args.out, "w", buffering=1 << 20) as out:
        out.write("trip_id,sensor,time,lat,lon,alt_m,heading_deg,path,kind\n")
        while written < args.frames:
            trip += 1
            trip_id = f"synthetic-{trip:05d}"
            t = rng.uniform(START, END - 86400)
            lat = LAT0 + rng.uniform(-0.03, 0.03)
            lon = LON0 + rng.uniform(-0.04, 0.04)
            heading = rng.uniform(0, 360)
            speed = rng.uniform(8, 15)
            n = min(args.trip_frames, args.frames - written)
            for i in range(n):
                heading = (heading + rng.gauss(0, 0.5)) % 360
                step = speed * 0.1
                lat += step * math.cos(math.radians(heading)) / 111_320
                lon += step * math.sin(math.radians(heading)) / (111_320 * math.cos(math.radians(lat)))
                stamp = t + i * 0.1
                if rng.random() < args.lidar_share:
                    out.write(f"{trip_id},hdl64e_12_middle_front_roof,{stamp + 0.05:.3f},{lat:.7f},{lon:.7f},260.0,,"
                              f"{trip_id}/lidars/{i:07d}.npz.lz4,lidar\n")
                else:
                    out.write(f"{trip_id},hdcam_12_middle_front_roof_wide,{stamp:.3f},{lat:.7f},{lon:.7f},260.0,{heading:.2f},"
                              f"{trip_id}/cameras/{i:07d}.day.webp,image\n")
            written += n
    print(f"wrote {written} frames in {trip} trips to {args.out}")


if __name__ == "__main__":
    main()
