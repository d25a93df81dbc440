#!/usr/bin/env python3
"""Adapter benchmark: ingest one Pit30M-sized log (80,000 camera readings over seven cameras
and 8,000 LiDAR sweeps, built to the SDK's dtypes by scripts/gen_fixture_datasets.py --big)
into a fresh catalogue, then again (the no-op re-ingest), with wall time and peak RSS.

    cargo build --release && python3 bench/adapters.py [--out bench/out]
Needs numpy and pyproj (pip install numpy pyproj).
"""
import argparse
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--camera-frames", type=int, default=80_000)
    parser.add_argument("--lidar-frames", type=int, default=8_000)
    args = parser.parse_args()
    logs = os.path.join(args.out, "pit30m-big")
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "gen_fixture_datasets.py"), "--big", logs,
                    "--camera-frames", str(args.camera_frames), "--lidar-frames", str(args.lidar_frames)],
                   check=True, stdout=subprocess.DEVNULL)
    log = os.path.join(logs, os.listdir(logs)[0])
    catalogue = os.path.join(args.out, "adapters.sqlite")
    for suffix in ("", "-wal", "-shm"):
        if os.path.exists(catalogue + suffix):
            os.remove(catalogue + suffix)
    command = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet", "ingest", "--from", "pit30m", log]
    first = measured(command)
    again = measured(command)
    readings = args.camera_frames // 7 * 7 + args.lidar_frames
    lines = [
        "| step | readings | wall | readings/s | peak RSS |",
        "|---|---:|---:|---:|---:|",
        f"| ingest --from pit30m (new log) | {readings:,} | {first[0]:.2f} s | {readings / first[0]:,.0f} | {first[1]:.0f} MiB |",
        f"| same log again (no-op) | {readings:,} | {again[0]:.2f} s | {readings / again[0]:,.0f} | {again[1]:.0f} MiB |",
    ]
    report = "\n".join(lines)
    print(report)
    with open(os.path.join(args.out, "adapters.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
