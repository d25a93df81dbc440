#!/usr/bin/env python3
"""Segmentation-shaped ONNX models that "segment" KITTI object frames 000000-000002 as a good
SegFormer-like model would: a per-pixel label map at a quarter of the input's resolution, in
which the output pixels that the points inside each dynamic object's 3D box fall in take the
object's class, grown by one output pixel on every side (closing the gaps between LiDAR rows,
and bleeding onto what lies beside and behind the object, as real masks do). Every other pixel
is class 7, "background". For the LiDAR camera method's end-to-end test on masks
(tests/integration/lidar_camera.rs).

The model's input is uint8 NHWC at 1242 x 375 (the card stretches 000000's 1224 x 370 to it);
its output, uint8 [1, 94, 311], is constant (tied to the input by max(map, 0 * mean(image))).

Writes fixtures/models/kitti_NNNNNN_masks.onnx (the card, kitti_masks.toml, is hand-written).
    pip install onnx numpy && python3 scripts/gen_kitti_mask_models.py [--kitti ../shared/datasets/kitti/object/training]
"""
import argparse
import importlib.util
import os
import struct

import numpy as np
from onnx import TensorProto, helper

HERE = os.path.dirname(os.path.abspath(__file__))
spec = importlib.util.spec_from_file_location("gen_tiny_models", os.path.join(HERE, "gen_tiny_models.py"))
tiny = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tiny)
# The numpy oracle's calibration and box test (the same geometry as the truth it is checked against).
spec = importlib.util.spec_from_file_location("oracle_kitti_lidar", os.path.join(HERE, "oracle_kitti_lidar.py"))
oracle = importlib.util.module_from_spec(spec)
spec.loader.exec_module(oracle)

CLASSES = ["Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram"]
BACKGROUND = len(CLASSES)
INPUT_W, INPUT_H = 1242, 375
OUT_W, OUT_H = (INPUT_W + 3) // 4, (INPUT_H + 3) // 4


def label_map(kitti, frame):
    points = np.fromfile(os.path.join(kitti, "velodyne", frame + ".bin"), dtype="<f4").reshape(-1, 4)[:, :3]
    p2, velo_to_rect = oracle.calibration(os.path.join(kitti, "calib", frame + ".txt"))
    width, height = struct.unpack(">II", open(os.path.join(kitti, "image_2", frame + ".png"), "rb").read()[16:24])
    rect = (velo_to_rect @ np.hstack([points.astype(np.float64), np.ones((len(points), 1))]).T).T[:, :3]
    projected = (p2 @ np.hstack([rect, np.ones((len(rect), 1))]).T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = projected[:, 0] / projected[:, 2], projected[:, 1] / projected[:, 2]
    in_view = (rect[:, 2] > 0) & (projected[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
    seeds = np.full((OUT_H, OUT_W), BACKGROUND, dtype=np.uint8)
    for line in open(os.path.join(kitti, "label_2", frame + ".txt")):
        f = line.split()
        if not f or f[0] not in CLASSES:
            continue
        inside = oracle.in_box(rect, f) & in_view
        # Frame pixels to the model's input (the card stretches the frame to 1242 x 375), then
        # to the output at a quarter of it.
        columns = np.floor(u[inside] * INPUT_W / width * OUT_W / INPUT_W).astype(int)
        rows = np.floor(v[inside] * INPUT_H / height * OUT_H / INPUT_H).astype(int)
        seeds[rows.clip(0, OUT_H - 1), columns.clip(0, OUT_W - 1)] = CLASSES.index(f[0])
    labels = seeds.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            shifted = np.full_like(seeds, BACKGROUND)
            ys, xs = slice(max(dy, 0), OUT_H + min(dy, 0)), slice(max(dx, 0), OUT_W + min(dx, 0))
            yd, xd = slice(max(-dy, 0), OUT_H + min(-dy, 0)), slice(max(-dx, 0), OUT_W + min(-dx, 0))
            shifted[yd, xd] = seeds[ys, xs]
            grow = (labels == BACKGROUND) & (shifted != BACKGROUND)
            labels[grow] = shifted[grow]
    return labels


def model(frame, labels):
    nodes = [
        # zero = uint8(0 * mean(image)), labels = max(map, zero): the constant map stays tied to the input.
        helper.make_node("Cast", ["image"], ["image_f"], name="to_float", to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["image_f"], ["image_mean"], name="mean", keepdims=0),
        tiny.const("zero_f", np.array(0.0, dtype=np.float32)),
        helper.make_node("Mul", ["image_mean", "zero_f"], ["nothing"], name="times_zero"),
        helper.make_node("Cast", ["nothing"], ["zero"], name="to_uint8", to=TensorProto.UINT8),
        tiny.const("map", labels[np.newaxis]),
        helper.make_node("Max", ["map", "zero"], ["labels"], name="labels_out"),
    ]
    return tiny.make_model(
        f"kitti_{frame}_masks", f"KITTI object {frame}: label map of its dynamic objects at a quarter resolution.",
        nodes,
        [helper.make_tensor_value_info("image", TensorProto.UINT8, [1, INPUT_H, INPUT_W, 3])],
        [helper.make_tensor_value_info("labels", TensorProto.UINT8, [1, OUT_H, OUT_W])])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default=os.path.join(HERE, "../../shared/datasets/kitti/object/training"))
    parser.add_argument("--out", default=os.path.join(HERE, "../fixtures/models"))
    args = parser.parse_args()
    for frame in ["000000", "000001", "000002"]:
        labels = label_map(args.kitti, frame)
        path = os.path.join(args.out, f"kitti_{frame}_masks.onnx")
        with open(path, "wb") as f:
            f.write(model(frame, labels).SerializeToString())
        print(f"wrote {path}: {int((labels != BACKGROUND).sum())} object pixels of {labels.size}")


if __name__ == "__main__":
    main()
