#!/usr/bin/env python3
"""Tiny, hand-built range-image models for the LiDAR stage's tests (fixtures/models/).

Input `range_image` f32 [1, 5, 8, 32] (range, x, y, z, remission; the card normalises with
mean 0 and std 1, so the model sees raw metres, and empty pixels are 0). A 1x1 Conv gives
three logits per pixel:

    class 0 unlabeled   0
    class 1 car         x       (the point is ahead of the sensor)
    class 2 road        -x      (behind)

so every pixel whose point has x > 0 is a car, x < 0 road, and empty pixels (all 0) tie and
take class 0. A test sweep's exact dynamic count is the number of points whose pixel's
winning point has x > 0.

    tiny_range_logits.onnx   range_image -> logits f32 [1, 3, 8, 32]
    tiny_range_labels.onnx   the same, then ArgMax over classes -> labels i64 [1, 8, 32]

Deterministic: running the script twice gives byte-identical files.
    pip install onnx numpy && python3 scripts/gen_tiny_lidar_models.py [--verify]
"""
import argparse
import os
import sys

import numpy as np
from onnx import TensorProto, helper

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gen_tiny_models import REPO_ROOT, const, make_model  # noqa: E402

H, W = 8, 32


def conv():
    weight = np.zeros((3, 5, 1, 1), dtype=np.float32)
    weight[1, 1, 0, 0] = 1.0
    weight[2, 1, 0, 0] = -1.0
    return [const("weight", weight), const("bias", np.zeros(3, dtype=np.float32)),
            helper.make_node("Conv", ["range_image", "weight", "bias"], ["logits"], name="classes", kernel_shape=[1, 1])]


def range_input():
    return helper.make_tensor_value_info("range_image", TensorProto.FLOAT, [1, 5, H, W])


def logits():
    return make_model("tiny_range_logits", "x > 0: car, x < 0: road, empty: unlabeled (logits).", conv(),
                      [range_input()], [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, H, W])])


def labels():
    nodes = conv() + [helper.make_node("ArgMax", ["logits"], ["labels"], name="argmax", axis=1, keepdims=0)]
    return make_model("tiny_range_labels", "x > 0: car, x < 0: road, empty: unlabeled (labels).", nodes,
                      [range_input()], [helper.make_tensor_value_info("labels", TensorProto.INT64, [1, H, W])])


def verify(out_dir):
    import onnxruntime as ort
    image = np.zeros((1, 5, H, W), dtype=np.float32)
    image[0, 1, 2, 3] = 4.0
    image[0, 1, 5, 7] = -2.0
    got = ort.InferenceSession(os.path.join(out_dir, "tiny_range_labels.onnx")).run(None, {"range_image": image})[0]
    assert got[0, 2, 3] == 1 and got[0, 5, 7] == 2 and got.sum() == 3, got
    print("verify OK")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--verify", action="store_true")
    args = parser.parse_args()
    out_dir = os.path.join(REPO_ROOT, "fixtures", "models")
    for name, build in (("tiny_range_logits.onnx", logits), ("tiny_range_labels.onnx", labels)):
        with open(os.path.join(out_dir, name), "wb") as f:
            f.write(build().SerializeToString())
        print("wrote fixtures/models/" + name)
    if args.verify:
        verify(out_dir)


if __name__ == "__main__":
    main()
