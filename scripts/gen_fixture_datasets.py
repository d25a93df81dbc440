#!/usr/bin/env python3
"""Fixture dataset folders for the Pit30M and KITTI raw adapters.

No Pit30M index file is public, so this builds logs that follow the SDK's dtypes exactly
(github.com/pit30m/pit30m, pit30m/indexing.py CAM_INDEX_V2_0_DTYPE / LIDAR_INDEX_V2_0_DTYPE,
pit30m/data/log_reader.py index_v02.npz and wgs84.npz), written the way the SDK writes them
(np.savez_compressed, key "index"; key "data" for wgs84). UTM coordinates come from pyproj
(EPSG:4326 -> EPSG:32617), so the adapter's inverse projection is checked against PROJ too.

The KITTI raw drive uses the real timestamps and the one real OXTS record of
2011_09_26_drive_0001_sync (../shared/datasets/kitti/raw); the other OXTS records are dead-
reckoned from that record's real velocity (documented in fixtures/README.md).

    pip install numpy pyproj
    python3 scripts/gen_fixture_datasets.py                       # fixtures/pit30m, fixtures/kitti_raw
    python3 scripts/gen_fixture_datasets.py --big OUT --camera-frames 80000 --lidar-frames 8000
"""
import argparse
import math
import os
import shutil

import numpy as np
from pyproj import Transformer

MAX_IMG_RELPATH_LEN = 22
MAX_LIDAR_RELPATH_LEN = 15
CAMERAS = [
    "hdcam_02_starboard_front_roof_wide", "hdcam_04_starboard_rear_roof_wide", "hdcam_08_port_rear_roof_wide",
    "hdcam_10_port_front_roof_wide", "hdcam_12_middle_front_roof_narrow_left",
    "hdcam_12_middle_front_roof_narrow_right", "hdcam_12_middle_front_roof_wide",
]
LIDAR = "hdl64e_12_middle_front_roof"
POSE_FIELDS = [("cp_present", bool), ("cp_valid", bool), ("cp_time_s", np.double), ("cp_x", np.double),
               ("cp_y", np.double), ("cp_z", np.double), ("cp_roll", np.double), ("cp_pitch", np.double),
               ("cp_yaw", np.double), ("mrp_present", bool), ("mrp_valid", bool), ("mrp_time", np.double),
               ("mrp_submap_id", bytes, 16), ("mrp_x", np.double), ("mrp_y", np.double), ("mrp_z", np.double),
               ("mrp_roll", np.double), ("mrp_pitch", np.double), ("mrp_yaw", np.double),
               ("utm_present", bool), ("utm_valid", bool), ("utm_x", np.double), ("utm_y", np.double),
               ("utm_z", np.double)]
CAM_INDEX_DTYPE = np.dtype([("rel_path", str, MAX_IMG_RELPATH_LEN), ("img_time", np.double),
                            ("shutter_s", np.double), ("seq_counter", np.int64), ("gain_db", np.double)]
                           + POSE_FIELDS)
LIDAR_INDEX_DTYPE = np.dtype([("rel_path", str, MAX_LIDAR_RELPATH_LEN), ("lidar_time", np.double),
                              ("lidar_min_time", np.double), ("lidar_max_time", np.double),
                              ("lidar_mean_time", np.double), ("lidar_median_time", np.double),
                              ("num_points", np.int64)] + POSE_FIELDS)
WGS84_DTYPE = np.dtype([("timestamp", np.float64), ("longitude", np.float64), ("latitude", np.float64),
                        ("altitude", np.float64), ("roll", np.float64), ("pitch", np.float64),
                        ("heading", np.float64)])
GPS_MINUS_UTC_2017 = 18
GPS_EPOCH_UNIX = 315964800
TO_UTM = Transformer.from_crs("EPSG:4326", "EPSG:32617", always_xy=True)


def drive(start_gps, seconds, rate_hz, lat0=40.4406, lon0=-79.9959):
    """A drive heading north-east and turning east: (time, lat, lon, alt, heading_deg) at rate_hz."""
    n = int(seconds * rate_hz)
    t = start_gps + np.arange(n) / rate_hz
    heading = 45.0 + 45.0 * np.arange(n) / max(n - 1, 1)  # degrees clockwise from north
    step = 12.0 / rate_hz
    north = np.cumsum(step * np.cos(np.radians(heading)))
    east = np.cumsum(step * np.sin(np.radians(heading)))
    lat = lat0 + north / 111_320.0
    lon = lon0 + east / (111_320.0 * math.cos(math.radians(lat0)))
    alt = 260.0 + 0.01 * np.arange(n)
    return t, lat, lon, alt, heading


def fill_poses(index, lat, lon, alt, times):
    easting, northing = TO_UTM.transform(lon, lat)
    index["utm_present"] = True
    index["utm_valid"] = True
    index["utm_x"], index["utm_y"], index["utm_z"] = easting, northing, alt
    index["mrp_present"] = index["mrp_valid"] = index["cp_present"] = index["cp_valid"] = True
    index["mrp_time"] = index["cp_time_s"] = times
    index["mrp_submap_id"] = b"\x17" * 16


def invalidate(index, rows):
    """Poses as Pit30M's test queries and gaps leave them: not present (zeros), NaN, zeros."""
    if len(rows) > 0:
        r = rows[0]
        index["utm_present"][r] = index["utm_valid"][r] = False
        index["utm_x"][r] = index["utm_y"][r] = index["utm_z"][r] = 0.0
    if len(rows) > 1:
        r = rows[1]
        index["utm_x"][r] = index["utm_y"][r] = np.nan
    if len(rows) > 2:
        r = rows[2]
        index["utm_x"][r] = index["utm_y"][r] = 0.0


def write_log(root, log_id, start_gps, cameras, camera_frames, lidar_frames, invalid=True):
    log = os.path.join(root, log_id)
    shutil.rmtree(log, ignore_errors=True)
    seconds = max(camera_frames, lidar_frames) / 10.0 + 1.0
    t, lat, lon, alt, heading = drive(start_gps - 0.5, seconds, 10.0)
    wgs84 = np.zeros(len(t), dtype=WGS84_DTYPE)
    wgs84["timestamp"], wgs84["latitude"], wgs84["longitude"], wgs84["altitude"] = t, lat, lon, alt
    wgs84["heading"] = heading
    os.makedirs(log)
    np.savez_compressed(os.path.join(log, "wgs84.npz"), data=wgs84)

    for camera in cameras:
        index = np.zeros(camera_frames, dtype=CAM_INDEX_DTYPE)
        times = start_gps + np.arange(camera_frames) * 0.1 + 0.003 * CAMERAS.index(camera)
        frame = np.arange(camera_frames)
        index["rel_path"] = [f"{i // 100:04d}/{i:06d}.day.webp".ljust(MAX_IMG_RELPATH_LEN) for i in frame]
        index["img_time"] = times
        index["shutter_s"], index["gain_db"], index["seq_counter"] = 0.002, 3.0, frame
        fill_poses(index, np.interp(times, t, lat), np.interp(times, t, lon), np.interp(times, t, alt), times)
        if invalid:
            invalidate(index, [5, 7, 9])
        directory = os.path.join(log, "cameras", camera, "index")
        os.makedirs(directory)
        np.savez_compressed(os.path.join(directory, "index_v02.npz"), index=np.sort(index, order="img_time"))

    index = np.zeros(lidar_frames, dtype=LIDAR_INDEX_DTYPE)
    times = start_gps + np.arange(lidar_frames) * 0.1 + 0.05
    # The SDK stores "CCCC/NNNNNN.npz.lz4" in <U15, which cuts it to "CCCC/NNNNNN.npz".
    index["rel_path"] = [f"{i // 100:04d}/{i:06d}.npz.lz4".ljust(MAX_IMG_RELPATH_LEN)[:MAX_LIDAR_RELPATH_LEN]
                         for i in range(lidar_frames)]
    for field in ("lidar_time", "lidar_mean_time", "lidar_median_time"):
        index[field] = times
    index["lidar_min_time"], index["lidar_max_time"] = times - 0.05, times + 0.05
    index["num_points"] = 120_000
    fill_poses(index, np.interp(times, t, lat), np.interp(times, t, lon), np.interp(times, t, alt), times)
    if invalid:
        invalidate(index, [3])
    directory = os.path.join(log, "lidars", LIDAR, "index")
    os.makedirs(directory)
    np.savez_compressed(os.path.join(directory, "index_v02.npz"), index=np.sort(index, order="lidar_time"))
    return log


def write_broken_logs(root, good_log):
    """Incomplete and corrupt copies of a log, for the error-path tests (folders that are not
    logs at all are tested with fixtures/demo: git keeps no empty folders)."""
    shutil.rmtree(root, ignore_errors=True)
    os.makedirs(root)
    cam = "hdcam_12_middle_front_roof_wide"
    # A camera folder without its index.
    missing = os.path.join(root, "missing-index")
    shutil.copytree(good_log, missing)
    os.remove(os.path.join(missing, "cameras", cam, "index", "index_v02.npz"))
    os.rmdir(os.path.join(missing, "cameras", cam, "index"))
    # The camera's images are there (an empty stand-in; git keeps no empty folders), its index not.
    os.makedirs(os.path.join(missing, "cameras", cam, "0000"))
    open(os.path.join(missing, "cameras", cam, "0000", "000000.day.webp"), "wb").close()
    # A truncated index archive.
    truncated = os.path.join(root, "truncated-index")
    shutil.copytree(good_log, truncated)
    path = os.path.join(truncated, "cameras", cam, "index", "index_v02.npz")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    # An index with the wrong dtype (times stored as text).
    wrong = os.path.join(root, "wrong-dtype")
    shutil.copytree(good_log, wrong)
    path = os.path.join(wrong, "cameras", cam, "index", "index_v02.npz")
    index = np.load(path)["index"]
    bad_dtype = np.dtype([(name, "<U32" if name == "img_time" else index.dtype[name]) for name in index.dtype.names])
    bad = np.zeros(len(index), dtype=bad_dtype)
    for name in index.dtype.names:
        bad[name] = index[name].astype(str) if name == "img_time" else index[name]
    np.savez_compressed(path, index=bad)


def write_kitti(root, shared):
    src = os.path.join(shared, "kitti", "raw", "2011_09_26", "2011_09_26_drive_0001_sync")
    drive_dir = os.path.join(root, "2011_09_26", "2011_09_26_drive_0001_sync")
    shutil.rmtree(os.path.join(root, "2011_09_26"), ignore_errors=True)
    for sub in ("oxts", "image_02", "velodyne_points"):
        os.makedirs(os.path.join(drive_dir, sub, "data"))
        shutil.copy(os.path.join(src, sub, "timestamps.txt"), os.path.join(drive_dir, sub, "timestamps.txt"))
    shutil.copy(os.path.join(src, "oxts", "dataformat.txt"), os.path.join(drive_dir, "oxts", "dataformat.txt"))
    first = open(os.path.join(src, "oxts", "data", "0000000000.txt")).read().split()
    lat0, lon0 = float(first[0]), float(first[1])
    vn, ve = float(first[6]), float(first[7])
    stamps = open(os.path.join(src, "oxts", "timestamps.txt")).read().split("\n")
    stamps = [s for s in stamps if s.strip()]
    t0 = np.datetime64(stamps[0].replace(" ", "T"))
    for i, stamp in enumerate(stamps):
        dt = (np.datetime64(stamp.replace(" ", "T")) - t0) / np.timedelta64(1, "s")
        values = list(first)
        values[0] = f"{lat0 + vn * dt / 111_320.0:.12f}"
        values[1] = f"{lon0 + ve * dt / (111_320.0 * math.cos(math.radians(lat0))):.12f}"
        open(os.path.join(drive_dir, "oxts", "data", f"{i:010d}.txt"), "w").write(" ".join(values) + "\n")
    return drive_dir


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixtures", default="fixtures")
    parser.add_argument("--shared", default="../shared/datasets")
    parser.add_argument("--big", help="write one Pit30M-sized log under this folder instead")
    parser.add_argument("--camera-frames", type=int, default=80_000, help="with --big: camera readings in all")
    parser.add_argument("--lidar-frames", type=int, default=8_000, help="with --big: LiDAR sweeps")
    args = parser.parse_args()
    # 2017-11-06T20:26:40Z as GPS seconds.
    start_gps = 1_510_000_000 - GPS_EPOCH_UNIX + GPS_MINUS_UTC_2017
    if args.big:
        per_camera = args.camera_frames // len(CAMERAS)
        log = write_log(args.big, "00682fa6-2183-4a0d-dcfe-bc38c448090f", start_gps, CAMERAS, per_camera,
                        args.lidar_frames, invalid=False)
        print(f"wrote {log}: {per_camera * len(CAMERAS)} camera readings, {args.lidar_frames} sweeps")
        return
    root = os.path.join(args.fixtures, "pit30m")
    log = write_log(root, "00682fa6-2183-4a0d-dcfe-bc38c448090f", start_gps,
                    ["hdcam_12_middle_front_roof_wide", "hdcam_10_port_front_roof_wide"], 30, 12)
    write_broken_logs(os.path.join(args.fixtures, "pit30m_broken"), log)
    drive_dir = write_kitti(os.path.join(args.fixtures, "kitti_raw"), args.shared)
    print(f"wrote {log}, {os.path.join(args.fixtures, 'pit30m_broken')}, {drive_dir}")


if __name__ == "__main__":
    main()
