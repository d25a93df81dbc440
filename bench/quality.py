#!/usr/bin/env python3
"""Quality-stage benchmark on Pit30M-shaped frames (1920x1200 WebP q85, bench/image.py's).

In each round, on the same frames:
  1. `quality_bench` (examples/quality_bench.rs): single-thread seconds per frame of reading
     and decoding the file (page cache) and of measuring it (luma, exposure, sharpness, blur,
     glare); the decode bound is cores / decode seconds: the stage if measuring were free;
  1b. the same on both cores at once (two benches, half the frames each): how much slower
     a core decodes while the other one is busy too (shared caches and memory); the busy
     bound is cores / that decode time;
  2. the whole stage (`drivemeta run --stages quality`: read, decode, measure, SQLite writes,
     on every core), frames/s over the run, and its ratio to the decode bound (target 0.9).

    cargo build --release --examples && python3 bench/quality.py [--frames 200] [--rounds 3]
Needs Pillow (to make the frames) and ../shared/datasets/pit30m.
"""
import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured, remove_catalogue, run_seconds  # noqa: E402
from image import make_frames  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    parts_bin = os.path.join(os.path.dirname(args.drivemeta), "examples", "quality_bench")
    os.makedirs(args.out, exist_ok=True)
    frames = make_frames(args.out, args.frames)
    cores = os.cpu_count()
    manifest = os.path.join(args.out, "quality-manifest.csv")
    with open(manifest, "w") as f:
        f.write("trip_id,sensor,time,lat,lon,path,kind\n")
        for i, path in enumerate(frames):
            f.write(f"bench,hdcam_12_middle_front_roof_wide,{1500000000 + i * 0.1:.1f},40.44,-79.99,{path},image\n")
    catalogue = os.path.join(args.out, "quality-bench.sqlite")
    rounds = []
    for _ in range(args.rounds):
        parts = json.loads(subprocess.run([parts_bin, "--rounds", "1", *frames], check=True,
                                          capture_output=True, text=True).stdout)
        half = len(frames) // 2
        benches = [subprocess.Popen([parts_bin, "--rounds", "1", *chunk], stdout=subprocess.PIPE, text=True)
                   for chunk in (frames[:half], frames[half:])]
        together = [json.loads(b.communicate()[0]) for b in benches]
        busy_decode = sum(t["decode_s"] for t in together) / len(together)
        remove_catalogue(catalogue)
        base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
        subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
        wall, rss = measured(base + ["run", "--stages", "quality"])
        stage_fps = len(frames) / run_seconds(catalogue)
        bound = cores / parts["decode_s"]
        rounds.append({**parts, "bound": bound, "stage_fps": stage_fps, "ratio": stage_fps / bound,
                       "busy_decode": busy_decode, "busy_bound": cores / busy_decode, "wall": wall, "rss": rss})
    rounds.sort(key=lambda r: r["ratio"])
    m = rounds[len(rounds) // 2]
    ms = lambda s: f"{s * 1000:.1f} ms"  # noqa: E731
    ratios = ", ".join(f"{r['ratio']:.2f}" for r in rounds)
    report = "\n".join([
        f"Quality stage on {len(frames)} frames of 1920x1200 WebP q85, {cores} cores; the median of "
        f"{len(rounds)} rounds (stage / decode bound per round: {ratios}):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| decode one frame (read + libwebp), single-thread CPU | {ms(m['decode_s'])} |",
        f"| measure it (luma, exposure, Laplacian, gradients, glare blobs), single-thread CPU | {ms(m['measure_s'])} |",
        f"| decode bound: cores / decode | {m['bound']:.1f} frames/s |",
        f"| decode with both cores busy (two benches at once) | {ms(m['busy_decode'])}: "
        f"{m['busy_decode'] / m['decode_s']:.2f}x the solo time; bound {m['busy_bound']:.1f} frames/s |",
        f"| **whole stage** (`run --stages quality`, reads and SQLite writes included) | **{m['stage_fps']:.1f} frames/s = "
        f"{m['ratio']:.2f} of the decode bound, {m['stage_fps'] / m['busy_bound']:.2f} of the both-cores-busy bound** |",
        f"| whole command | {m['wall']:.1f} s, peak RSS {m['rss']:.0f} MiB |",
        f"| 30 million frames at this rate on this machine | {30e6 / m['stage_fps'] / 3600:.0f} hours |",
    ])
    print(report)
    with open(os.path.join(args.out, "quality.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
