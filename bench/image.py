#!/usr/bin/env python3
"""Image-stage benchmark: the SSD detector on Pit30M-shaped frames (1920x1200 WebP, q85).

In one run, on the same frames:
  1. `drivemeta model bench`: single-thread seconds per frame of decoding, of resizing and of
     inference, the bound cores / (decode + resize + inference), and a bare ORT session's
     frames/s on already-decoded tensors with all cores;
  2. the whole stage (`drivemeta run --stages image`: decode, resize, inference, SQLite writes,
     overlapped), frames/s over the run (session start excluded), and its ratio to the bound;
  3. bench/image_baseline.py: Pillow + onnxruntime + numpy + sqlite3, the same work.

    cargo build --release && python3 bench/image.py [--frames 200]
Needs ../shared/models/ssd_mobilenet_v2_coco.onnx, Pillow and onnxruntime==1.31.1.
"""
import argparse
import datetime
import json
import os
import random
import shutil
import sqlite3
import subprocess
import sys

from PIL import Image, ImageEnhance

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
MODEL = os.path.join(SHARED, "models", "ssd_mobilenet_v2_coco.onnx")


def make_frames(out, count):
    """Pit30M-shaped frames: crops of the street photos in ../shared, varied in place, mirror
    and brightness, at 1920x1200, WebP quality 85 (as Pit30M ships them)."""
    folder = os.path.join(out, "image-frames")
    if os.path.isdir(folder) and len(os.listdir(folder)) == count:
        return sorted(os.path.join(folder, f) for f in os.listdir(folder))
    shutil.rmtree(folder, ignore_errors=True)
    os.makedirs(folder)
    sources = [Image.open(os.path.join(SHARED, "datasets", "pit30m", name)).convert("RGB")
               for name in ("hero_bg.jpg", "hero_bg2.jpg")]
    rng = random.Random(30)
    paths = []
    for i in range(count):
        source = sources[i % len(sources)]
        scale = rng.uniform(1.0, 1.3)
        big = source.resize((int(2400 * scale), int(2400 * scale * source.height / source.width)))
        x, y = rng.randrange(0, big.width - 1920), rng.randrange(0, big.height - 1200)
        frame = big.crop((x, y, x + 1920, y + 1200))
        if rng.random() < 0.5:
            frame = frame.transpose(Image.FLIP_LEFT_RIGHT)
        frame = ImageEnhance.Brightness(frame).enhance(rng.uniform(0.6, 1.2))
        path = os.path.join(folder, f"{i:06d}.day.webp")
        frame.save(path, quality=85)
        paths.append(path)
    return paths


def run_seconds(catalogue):
    """The last run's duration from the catalogue (the stage's work, model loading excluded)."""
    db = sqlite3.connect(catalogue)
    started, finished = db.execute("SELECT started_at, finished_at FROM runs ORDER BY run_id DESC LIMIT 1").fetchone()
    db.close()
    parse = lambda t: datetime.datetime.fromisoformat(t.replace("Z", "+00:00"))  # noqa: E731
    return (parse(finished) - parse(started)).total_seconds()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3,
                        help="alternate the parts and the whole stage this many times (the machine is shared: "
                             "each round's ratio compares measurements taken minutes apart at most)")
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    if not os.path.exists(MODEL):
        sys.exit(f"{MODEL} missing (../shared/models)")
    os.makedirs(args.out, exist_ok=True)
    frames = make_frames(args.out, args.frames)
    card = os.path.join(ROOT, "cards", "ssd_mobilenet_v2_coco.toml")
    cores = os.cpu_count()

    manifest = os.path.join(args.out, "image-manifest.csv")
    with open(manifest, "w") as f:
        f.write("trip_id,sensor,time,lat,lon,path,kind\n")
        for i, path in enumerate(frames):
            f.write(f"bench,hdcam_12_middle_front_roof_wide,{1500000000 + i * 0.1:.1f},40.44,-79.99,{path},image\n")
    catalogue = os.path.join(args.out, "image-bench.sqlite")
    rounds = []
    for _ in range(args.rounds):
        # 1. Each part alone.
        parts = json.loads(subprocess.run(
            [args.drivemeta, "--quiet", "model", "bench", "--file", MODEL, "--card", card, "--repeat", "1", "--json", *frames],
            check=True, capture_output=True, text=True).stdout)
        # 1b. The same parts on both cores at once (two benches, half the frames each): how
        # much slower a core works while the other one is busy too, on this machine.
        half = len(frames) // 2
        benches = [subprocess.Popen([args.drivemeta, "--quiet", "model", "bench", "--file", MODEL, "--card", card,
                                     "--repeat", "1", "--json", "--no-bare", *chunk],
                                    stdout=subprocess.PIPE, text=True) for chunk in (frames[:half], frames[half:])]
        together = [json.loads(b.communicate()[0]) for b in benches]
        busy_cpu = sum(t["decode_s"] + t["resize_s"] + t["inference_s"] for t in together) / len(together)
        # 2. The whole stage, on a fresh catalogue.
        for suffix in ("", "-wal", "-shm"):
            if os.path.exists(catalogue + suffix):
                os.remove(catalogue + suffix)
        base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
        subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
        subprocess.run(base + ["model", "add", MODEL, "--card", card], check=True, stdout=subprocess.DEVNULL)
        wall, rss = measured(base + ["run", "--stages", "image"])
        stage_fps = len(frames) / run_seconds(catalogue)
        rounds.append({**parts, "stage_fps": stage_fps, "ratio": stage_fps / parts["bound_frames_per_s"],
                       "busy_bound": cores / busy_cpu, "busy_cpu": busy_cpu, "wall": wall, "rss": rss})
    rounds.sort(key=lambda r: r["ratio"])
    median = rounds[len(rounds) // 2]
    parts, stage_fps, wall, rss = median, median["stage_fps"], median["wall"], median["rss"]

    # 3. The scripted baseline.
    baseline_db = os.path.join(args.out, "image-baseline.sqlite")
    if os.path.exists(baseline_db):
        os.remove(baseline_db)
    baseline = json.loads(subprocess.run([sys.executable, os.path.join(HERE, "image_baseline.py"), MODEL, baseline_db, *frames],
                                         check=True, capture_output=True, text=True).stdout)

    bound = parts["bound_frames_per_s"]
    ratios = ", ".join(f"{r['ratio']:.2f}" for r in rounds)
    ms = lambda s: f"{s * 1000:.1f} ms"  # noqa: E731
    report = "\n".join([
        f"SSD-MobileNet-V2 (COCO) on {len(frames)} frames of 1920x1200 WebP q85, {cores} cores; "
        f"the median of {len(rounds)} rounds (stage / bound per round: {ratios}):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| decode one frame (read + libwebp), single-thread CPU | {ms(parts['decode_s'])} |",
        f"| resize to 300x300 + tensor, single-thread CPU | {ms(parts['resize_s'])} |",
        f"| inference (+ box rasterising), single-thread CPU | {ms(parts['inference_s'])} |",
        f"| bound: cores / (decode + resize + inference) | {bound:.1f} frames/s |",
        f"| the same parts with both cores busy (two benches at once) | {ms(parts['busy_cpu'])} CPU per frame: "
        f"{parts['busy_cpu'] / (cores / bound):.2f}x the solo time; "
        f"bound {parts['busy_bound']:.1f} frames/s |",
        f"| **whole stage** (`run --stages image`, overlapped, SQLite writes) | **{stage_fps:.1f} frames/s = {stage_fps / bound:.2f} "
        f"of the bound, {stage_fps / parts['busy_bound']:.2f} of the both-cores-busy bound** |",
        f"| whole command incl. loading {cores} sessions | {wall:.1f} s, peak RSS {rss:.0f} MiB |",
        f"| bare ORT session, all cores, decoded tensors (inference only) | {parts['bare_session_frames_per_s']:.1f} frames/s |",
        f"| Python: Pillow + onnxruntime + numpy + sqlite3 (`bench/image_baseline.py`) | {baseline['frames_per_s']:.1f} frames/s (drivemeta {stage_fps / baseline['frames_per_s']:.2f}x faster) |",
    ])
    print(report)
    with open(os.path.join(args.out, "image.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
