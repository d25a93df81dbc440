#!/usr/bin/env python3
"""Oracle table for the LiDAR ground truth on the KITTI object samples in ../shared: per
sweep, the points, the points inside the 3D boxes of dynamic objects (Car, Van, Truck,
Pedestrian, Person_sitting, Cyclist, Tram), and the points that project into camera 2's image.

Computed with numpy the textbook way (corners of each box, velodyne -> rectified camera by
homogeneous 4x4 matrices, a point is inside when its coordinates in the box frame lie within
the half-sizes), independently of drivemeta's code.

Also, for the camera method: the in-view points that fall in the label_2 2D boxes of the
dynamic objects (a point's pixel is floor(u), floor(v); it is in a box when the pixel's
centre is, box edges rounded to float32 as a model would give them).

Writes tests/data/oracle/kitti_lidar.csv and tests/data/oracle/kitti_camera.csv.
    pip install numpy && python3 scripts/oracle_kitti_lidar.py [--kitti ../shared/datasets/kitti/object/training]
"""
import argparse
import csv
import os

import numpy as np

DYNAMIC = {"Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram"}


def calibration(path):
    values = {}
    for line in open(path):
        if ":" in line:
            key, rest = line.split(":", 1)
            values[key.strip()] = np.array([float(v) for v in rest.split()])
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :4] = values["Tr_velo_to_cam"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = values["R0_rect"].reshape(3, 3)
    return values["P2"].reshape(3, 4), r0 @ velo_to_cam


def in_box(rect, fields):
    """Which points (rectified camera coordinates, N x 3) lie in the 3D box of a label_2 line's
    fields: in the box frame, within the half-sizes, between the bottom and the top."""
    h, w, l = map(float, fields[8:11])
    location = np.array(list(map(float, fields[11:14])))
    ry = float(fields[14])
    # Box frame axes in camera coordinates: length along R_y(ry) x, height along -y.
    rotation = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    local = (rect - location) @ rotation  # = R^T (p - c) per row
    return (np.abs(local[:, 0]) <= l / 2) & (np.abs(local[:, 2]) <= w / 2) & (local[:, 1] <= 0) & (local[:, 1] >= -h)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default="../shared/datasets/kitti/object/training")
    parser.add_argument("--out", default="tests/data/oracle/kitti_lidar.csv")
    parser.add_argument("--camera-out", default="tests/data/oracle/kitti_camera.csv")
    args = parser.parse_args()
    rows = []
    camera_rows = []
    for name in sorted(os.listdir(os.path.join(args.kitti, "velodyne"))):
        frame = name.split(".")[0]
        points = np.fromfile(os.path.join(args.kitti, "velodyne", name), dtype="<f4").reshape(-1, 4)[:, :3]
        p2, velo_to_rect = calibration(os.path.join(args.kitti, "calib", frame + ".txt"))
        homogeneous = np.hstack([points.astype(np.float64), np.ones((len(points), 1))])
        rect = (velo_to_rect @ homogeneous.T).T[:, :3]
        inside = np.zeros(len(points), dtype=bool)
        for line in open(os.path.join(args.kitti, "label_2", frame + ".txt")):
            f = line.split()
            if not f or f[0] not in DYNAMIC:
                continue
            inside |= in_box(rect, f)
        image = np.array(__import__("struct").unpack(">II", open(os.path.join(args.kitti, "image_2", frame + ".png"), "rb").read()[16:24]))
        projected = (p2 @ np.hstack([rect, np.ones((len(rect), 1))]).T).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = projected[:, 0] / projected[:, 2], projected[:, 1] / projected[:, 2]
        in_view = (rect[:, 2] > 0) & (projected[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < image[0]) & (v < image[1])
        centre_u, centre_v = np.floor(np.where(in_view, u, 0)) + 0.5, np.floor(np.where(in_view, v, 0)) + 0.5
        in_2d_box = np.zeros(len(points), dtype=bool)
        for line in open(os.path.join(args.kitti, "label_2", frame + ".txt")):
            f = line.split()
            if f and f[0] in DYNAMIC:
                left, top, right, bottom = (float(np.float32(x)) for x in f[4:8])
                in_2d_box |= (left <= centre_u) & (centre_u < right) & (top <= centre_v) & (centre_v < bottom)
        in_2d_box &= in_view
        camera_rows.append({
            "frame": frame, "in_view_points": int(in_view.sum()), "in_2d_boxes": int(in_2d_box.sum()),
            "in_2d_boxes_pct": f"{100 * in_2d_box.sum() / in_view.sum():.6f}",
            "truth_in_view_pct": f"{100 * (inside & in_view).sum() / in_view.sum():.6f}",
        })
        rows.append({
            "frame": frame, "points": len(points), "dynamic_points": int(inside.sum()),
            "dynamic_pct": f"{100 * inside.mean():.6f}", "in_view_points": int(in_view.sum()),
            "dynamic_in_view_points": int((inside & in_view).sum()),
        })
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(args.camera_out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(camera_rows[0]))
        writer.writeheader()
        writer.writerows(camera_rows)
    for row in rows + camera_rows:
        print(row)


if __name__ == "__main__":
    main()
