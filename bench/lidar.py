#!/usr/bin/env python3
"""LiDAR benchmark: reading, projecting and counting 120,000-point sweeps with the model's
time excluded (target: 100 sweeps/s on 2 cores), then the range-model method's sweeps/s next
to a bare ONNX Runtime session on the same range images and the bound the two set
(1 / (1/read+project + 1/inference) per thread), and the camera method's counting
(projection into KITTI's camera 2, class-map lookups and the depth gate, and without the gate;
catalogue reads excluded). Last, the whole stage with the range model (`drivemeta run --stages
lidar` over the same files: read, project, infer, label, SQLite writes): its sweeps/s, peak
RSS, what 30 million sweeps would take on this machine, and the catalogue bytes per sweep.

The sweeps are the three real KITTI velodyne sweeps of ../shared (115k-127k points each),
copied to --sweeps files. The model is the SalsaNext stand-in of ../shared/models/standins
(the real architecture at full size, [1, 5, 64, 2048] -> 20 classes, random weights: its
speed is real, its labels are not), run with cards/semantickitti_rangenet.toml. Without it,
--model tiny generates two 3x3 convolutions with the same input and output.

    cargo build --release --example lidar_bench && python3 bench/lidar.py [--sweeps 20]
"""
import argparse
import json
import os
import shutil
import sqlite3
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from foundation import measured, remove_catalogue, run_seconds  # noqa: E402

ROOT = os.path.dirname(HERE)
KITTI = os.path.join(ROOT, "..", "shared", "datasets", "kitti", "object", "training", "velodyne")


def stand_in_model(path):
    import onnx  # only here: the default model needs no onnx package
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.normal(size=(16, 5, 3, 3)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(size=(20, 16, 3, 3)).astype(np.float32), "w2")
    nodes = [
        helper.make_node("Conv", ["input", "w1"], ["h"], pads=[1, 1, 1, 1], kernel_shape=[3, 3]),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Conv", ["r", "w2"], ["output"], pads=[1, 1, 1, 1], kernel_shape=[3, 3]),
    ]
    graph = helper.make_graph(nodes, "rangenet_stand_in",
                              [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 5, 64, 2048])],
                              [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 20, 64, 2048])],
                              initializer=[w1, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, path)


def whole_stage(drivemeta, files, model, card, out):
    """`drivemeta run --stages lidar` with the range model over the files, on a fresh
    catalogue: (sweeps/s over the run, peak RSS MiB, lidar-table row bytes per sweep)."""
    catalogue = os.path.join(out, "lidar-bench.sqlite")
    remove_catalogue(catalogue)
    manifest, config = os.path.join(out, "lidar-manifest.csv"), os.path.join(out, "lidar-bench.toml")
    with open(manifest, "w") as f:
        f.write("trip_id,sensor,time,lat,lon,path,kind\n")
        for i, path in enumerate(files):
            f.write(f"bench,velodyne,{1500000000 + i * 0.1:.1f},49.01,8.43,{path},lidar\n")
    with open(config, "w") as f:
        # One sweep per task: a second of inference each, so no core idles at the end.
        f.write(f'[lidar]\nfile = "{model}"\ncard = "{card}"\nbatch_size = 1\n')
    base = [drivemeta, "--catalogue", catalogue, "--quiet"]
    subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
    _, rss = measured(base + ["run", "--config", config, "--progress", "none", "--stages", "lidar"])
    db = sqlite3.connect(catalogue)
    rows = db.execute("SELECT count(*) FROM lidar").fetchone()[0]
    if rows != len(files):
        sys.exit(f"the LiDAR stage wrote {rows} rows for {len(files)} sweeps")
    payload = db.execute("SELECT sum(payload) FROM dbstat WHERE name = 'lidar'").fetchone()[0]
    db.close()
    return rows / run_seconds(catalogue), rss, payload / rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=20)
    parser.add_argument("--model", default=os.path.join(ROOT, "..", "shared", "models", "standins",
                                                        "salsanext_semantickitti_standin.onnx"),
                        help="the range model (default: the SalsaNext stand-in); 'tiny' generates a small one")
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--bench", default=os.path.join(ROOT, "target", "release", "examples", "lidar_bench"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    if not os.path.isdir(KITTI):
        sys.exit(f"{KITTI} missing (../shared)")
    folder = os.path.join(args.out, "lidar-sweeps")
    shutil.rmtree(folder, ignore_errors=True)
    os.makedirs(folder)
    sources = sorted(os.listdir(KITTI))
    files = []
    for i in range(args.sweeps):
        target = os.path.join(folder, f"{i:06d}.bin")
        shutil.copy(os.path.join(KITTI, sources[i % len(sources)]), target)
        files.append(target)
    model = args.model
    if model == "tiny":
        model = os.path.join(args.out, "rangenet_stand_in.onnx")
        stand_in_model(model)
    elif not os.path.exists(model):
        sys.exit(f"{model} missing (../shared/models/standins); --model tiny generates a small model")
    card = os.path.join(ROOT, "cards", "semantickitti_rangenet.toml")
    result = json.loads(subprocess.run(
        [args.bench, "--card", card, "--model", model, "--calib", os.path.join(KITTI, "..", "calib", "000001.txt"), "--threads", str(args.threads), "--rounds", str(args.rounds)] + files,
        check=True, capture_output=True, text=True).stdout)
    parts, bare = result["read_project_count_sweeps_per_s"], result["bare_session_frames_per_s"]
    bound = 1 / (1 / parts + 1 / bare)
    stage, rss, row_bytes = whole_stage(args.drivemeta, files, model, card, args.out)
    days = 30e6 / stage / 86400
    report = "\n".join([
        f"{result['sweeps']} sweeps of {result['points_per_sweep']:,.0f} points on average, {result['threads']} threads, "
        f"median of {args.rounds} rounds, model {os.path.basename(model)}:",
        "",
        "| measure | sweeps/s |",
        "|---|---:|",
        f"| read + project (64 x 2048) + label points (hidden ones by vote), model excluded | {parts:.1f} |",
        f"| the same, hidden points taking their pixel's label (no vote) | {result['read_project_count_no_vote_sweeps_per_s']:.1f} |",
        f"| bare ONNX Runtime sessions on the same range images | {bare:.2f} |",
        f"| bound of the two in sequence, 1 / (1/read + 1/inference) | {bound:.2f} |",
        f"| range method: the stage's work per sweep, with the model | {result['with_model_sweeps_per_s']:.2f} "
        f"({result['with_model_sweeps_per_s'] / bound:.2f} of the bound) |",
        f"| camera method: read + project into camera 2 + class map + depth gate | {result['camera_read_project_count_sweeps_per_s']:.1f} |",
        f"| camera method without the depth gate | {result['camera_ungated_sweeps_per_s']:.1f} |",
        f"| **whole stage** (`run --stages lidar`, range method, SQLite writes) | **{stage:.2f} "
        f"({stage / bound:.2f} of the bound, {stage / bare:.2f} of bare ORT)** |",
        "",
        f"Whole stage: peak RSS {rss:.0f} MiB; 30 million sweeps at its speed would take {days:,.0f} days on "
        f"this machine; the lidar table's rows take {row_bytes:,.0f} bytes per sweep.",
    ])
    print(report)
    with open(os.path.join(args.out, "lidar.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
