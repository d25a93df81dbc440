#!/usr/bin/env python3
"""Demo and test sweeps in fixtures/lidar/, made from the real Pit30M sweep in ../shared:

- pit30m_04_every20.npz.lz4: every 20th point of ../shared/datasets/pit30m/04.pcd in Pit30M's
  sweep layout (an LZ4 frame around an npz holding `points`, float32 N x 3). The public sample
  has no intensity, so neither does this file.
- pit30m_04_every20.pcd: the same points as a PCD v0.7 ascii file.
- the demo's sweeps (every LiDAR path of fixtures/demo/manifest.csv): every 60th point of the
  same sweep, starting at a different point for each frame, in the .npz.lz4 layout.

Deterministic: rerunning writes identical bytes.
    pip install numpy lz4 && python3 scripts/gen_lidar_fixtures.py
"""
import io
import os
import zipfile

import lz4.frame
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE = os.path.join(ROOT, "..", "shared", "datasets", "pit30m", "04.pcd")
OUT = os.path.join(ROOT, "fixtures", "lidar")


def read_pcd(path):
    data = open(path, "rb").read()
    header_end = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    points = int([l for l in data[:header_end].split(b"\n") if l.startswith(b"POINTS")][0].split()[1])
    return np.frombuffer(data[header_end:header_end + points * 12], dtype="<f4").reshape(points, 3)


def write_npz_lz4(path, points):
    npy = io.BytesIO()
    np.save(npy, np.ascontiguousarray(points))
    npz = io.BytesIO()
    with zipfile.ZipFile(npz, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr(zipfile.ZipInfo("points.npy", date_time=(2020, 1, 1, 0, 0, 0)), npy.getvalue())
    with open(path, "wb") as f:
        f.write(lz4.frame.compress(npz.getvalue(), content_checksum=True))


def demo_sweeps(sweep):
    demo = os.path.join(ROOT, "fixtures", "demo")
    paths = [line.split(",")[7] for line in open(os.path.join(demo, "manifest.csv")).read().splitlines()[1:]
             if "/lidars/" in line]
    for i, relative in enumerate(paths):
        target = os.path.join(demo, relative)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        write_npz_lz4(target, sweep[i % 60::60])
    return len(paths)


def main():
    sweep = read_pcd(SOURCE)
    points = np.ascontiguousarray(sweep[::20])
    os.makedirs(OUT, exist_ok=True)
    write_npz_lz4(os.path.join(OUT, "pit30m_04_every20.npz.lz4"), points)
    with open(os.path.join(OUT, "pit30m_04_every20.pcd"), "w") as f:
        f.write("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                f"COUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA ascii\n")
        for x, y, z in points:
            f.write(f"{x:.9g} {y:.9g} {z:.9g}\n")
    print(f"{len(points)} points; first {points[0].tolist()}; {demo_sweeps(sweep)} demo sweeps")


if __name__ == "__main__":
    main()
