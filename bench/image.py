#!/usr/bin/env python3
"""Image-stage benchmark: a model on Pit30M-shaped frames (1920x1200 WebP, q85).

In one run, on the same frames:
  1. `drivemeta model bench`: single-thread seconds per frame of decoding, of resizing and of
     inference, the bound cores / (decode + resize + inference), and a bare ORT session's
     frames/s on already-decoded tensors with all cores;
  2. the whole stage (`drivemeta run --stages image`: decode, resize, inference, SQLite writes,
     overlapped), frames/s over the run (session start excluded), its ratio to the bound, its
     peak RSS, what 30 million frames would take on this machine at that speed, and the
     catalogue bytes per frame of its rows (with `class_maps` on: the LiDAR camera method's
     maps as well); with --inputs-per-call K, again with K model inputs stacked per session
     call (image.inputs_per_call), in the same round;
  3. for the SSD detector, bench/image_baseline.py: Pillow + onnxruntime + numpy + sqlite3,
     the same work.

    cargo build --release && python3 bench/image.py [--model ssd] [--frames 200]
    python3 bench/image.py --model segformer-vistas --frames 12 --rounds 3
    python3 bench/image.py --model segformer-vistas-sliding --frames 4 --rounds 3
    python3 bench/image.py --model segformer-cityscapes --frames 12 --inputs-per-call 4

The models: `ssd` (../shared/models/ssd_mobilenet_v2_coco.onnx, cards/ssd_mobilenet_v2_coco.toml)
and the SegFormer-B0 stand-ins of ../shared/models/standins with the shipped cards
(`segformer-cityscapes`, `segformer-vistas`: stretched to 1024x640; `segformer-vistas-sliding`:
the Vistas card with resize = "sliding", 9 windows of 1024x640 per frame). The stand-ins'
weights are random: their speed and memory are real, their labels are not (so their class
maps, noise rather than regions, are an upper bound on a trained model's).
Needs Pillow and onnxruntime==1.31.1.
"""
import argparse
import json
import os
import random
import re
import shutil
import sqlite3
import subprocess
import sys

from PIL import Image, ImageEnhance

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured, remove_catalogue, run_seconds  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
STANDINS = os.path.join(SHARED, "models", "standins")
# name: (model file, card, what the card changes, description)
MODELS = {
    "ssd": (os.path.join(SHARED, "models", "ssd_mobilenet_v2_coco.onnx"), "ssd_mobilenet_v2_coco.toml", None,
            "SSD-MobileNet-V2 (COCO)"),
    "segformer-cityscapes": (os.path.join(STANDINS, "segformer_b0_cityscapes_standin.onnx"),
                             "cityscapes_segformer.toml", None,
                             "SegFormer-B0 Cityscapes stand-in (19 classes, stretched to 1024x640)"),
    "segformer-vistas": (os.path.join(STANDINS, "segformer_b0_vistas_standin.onnx"), "mapillary_vistas_v2.toml",
                         None, "SegFormer-B0 Mapillary Vistas stand-in (124 classes, stretched to 1024x640)"),
    "segformer-vistas-sliding": (os.path.join(STANDINS, "segformer_b0_vistas_standin.onnx"),
                                 "mapillary_vistas_v2.toml", "sliding",
                                 "SegFormer-B0 Mapillary Vistas stand-in (124 classes, 9 sliding 1024x640 windows)"),
}
SENSOR = "hdcam_12_middle_front_roof_wide"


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


def card_for(name, out):
    """The card file for a model: the shipped one, or a copy with its resize policy changed."""
    _, card, resize, _ = MODELS[name]
    shipped = os.path.join(ROOT, "cards", card)
    if resize is None:
        return shipped
    with open(shipped) as f:
        text = f.read()
    changed, found = re.subn(r'^resize = "[a-z]+"', f'resize = "{resize}"', text, count=1, flags=re.M)
    if found != 1:
        sys.exit(f"{shipped}: could not set resize = {resize!r}")
    changed = re.sub(r'^name = "([^"]+)"', rf'name = "\1_{resize}"', changed, count=1, flags=re.M)
    path = os.path.join(out, f"bench-{name}.toml")
    with open(path, "w") as f:
        f.write(changed)
    return path


def table_bytes(catalogue, table):
    """Bytes of a table's rows (their payload, overflow pages of large class maps included;
    on a few frames its pages would mostly measure page granularity)."""
    db = sqlite3.connect(catalogue)
    size = db.execute("SELECT sum(payload) FROM dbstat WHERE name = ?", (table,)).fetchone()[0] or 0
    db.close()
    return size


def stage_run(args, catalogue, manifest, model, card, class_maps, inputs_per_call=1):
    """A fresh catalogue, the frames ingested, the stage run: (wall s, peak RSS MiB, frames/s
    over the run, image-table bytes per frame)."""
    remove_catalogue(catalogue)
    config = catalogue + ".toml"
    with open(config, "w") as f:
        f.write(f"[image]\nclass_maps = {'true' if class_maps else 'false'}\nbatch_size = {args.batch_size}\n"
                f"inputs_per_call = {inputs_per_call}\n")
        if args.sessions:
            f.write(f"sessions = {args.sessions}\nintra_op_threads = {os.cpu_count() // args.sessions}\n")
    base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
    subprocess.run(base + ["model", "add", model, "--card", card], check=True, stdout=subprocess.DEVNULL)
    wall, rss = measured(base + ["run", "--config", config, "--stages", "image"])
    frames = sqlite3.connect(catalogue).execute("SELECT count(*) FROM image").fetchone()[0]
    if frames != args.frames:
        sys.exit(f"the stage wrote {frames} rows for {args.frames} frames")
    return wall, rss, frames / run_seconds(catalogue), table_bytes(catalogue, "image") / frames


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=sorted(MODELS), default="ssd")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3,
                        help="alternate the parts and the whole stage this many times (the machine is shared: "
                             "each round's ratio compares measurements taken minutes apart at most)")
    parser.add_argument("--batch-size", type=int, default=4,
                        help="image.batch_size: frames per task (1 keeps both cores busy to the end of a short "
                             "run of a model that takes a second per frame)")
    parser.add_argument("--sessions", type=int,
                        help="image.sessions, each with cores / sessions intra-op threads (default: one "
                             "single-threaded session per core)")
    parser.add_argument("--inputs-per-call", type=int, default=1,
                        help="above 1: also run the stage with this many model inputs stacked per session call "
                             "(image.inputs_per_call) in every round, against one per call")
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    model, _, _, description = MODELS[args.model]
    if not os.path.exists(model):
        sys.exit(f"{model} missing (../shared/models)")
    os.makedirs(args.out, exist_ok=True)
    frames = make_frames(args.out, args.frames)
    card = card_for(args.model, args.out)
    cores = os.cpu_count()

    manifest = os.path.join(args.out, "image-manifest.csv")
    with open(manifest, "w") as f:
        f.write("trip_id,sensor,time,lat,lon,path,kind\n")
        for i, path in enumerate(frames):
            f.write(f"bench,{SENSOR},{1500000000 + i * 0.1:.1f},40.44,-79.99,{path},image\n")
    catalogue = os.path.join(args.out, "image-bench.sqlite")
    bench = [args.drivemeta, "--quiet", "model", "bench", "--file", model, "--card", card, "--repeat", "1", "--json"]
    rounds = []
    for _ in range(args.rounds):
        # 1. Each part alone.
        parts = json.loads(subprocess.run(bench + frames, check=True, capture_output=True, text=True).stdout)
        # 1b. The same parts on both cores at once (two benches, half the frames each): how
        # much slower a core works while the other one is busy too, on this machine.
        half = len(frames) // 2
        benches = [subprocess.Popen(bench + ["--no-bare", *chunk], stdout=subprocess.PIPE, text=True)
                   for chunk in (frames[:half], frames[half:])]
        together = [json.loads(b.communicate()[0]) for b in benches]
        busy_cpu = sum(t["decode_s"] + t["resize_s"] + t["inference_s"] for t in together) / len(together)
        # 2. The whole stage, on a fresh catalogue.
        wall, rss, stage_fps, row_bytes = stage_run(args, catalogue, manifest, model, card, class_maps=False)
        # 2b. Again with class maps kept (what the LiDAR camera method reads), in the same
        # round: the machine's speed drifts by more than what the maps cost.
        _, map_rss, map_fps, map_bytes = stage_run(args, catalogue, manifest, model, card, class_maps=True)
        # 2c. Stacked calls, against this round's one input per call.
        stacked_fps = stacked_rss = None
        if args.inputs_per_call > 1:
            _, stacked_rss, stacked_fps, _ = stage_run(args, catalogue, manifest, model, card, class_maps=False,
                                                       inputs_per_call=args.inputs_per_call)
        rounds.append({**parts, "stage_fps": stage_fps, "ratio": stage_fps / parts["bound_frames_per_s"],
                       "busy_bound": cores / busy_cpu, "busy_cpu": busy_cpu, "wall": wall, "rss": rss,
                       "row_bytes": row_bytes, "map_fps": map_fps, "map_rss": map_rss, "map_bytes": map_bytes,
                       "stacked_fps": stacked_fps, "stacked_rss": stacked_rss})
    rounds.sort(key=lambda r: r["ratio"])
    median = rounds[len(rounds) // 2]
    parts, stage_fps, wall, rss = median, median["stage_fps"], median["wall"], median["rss"]
    maps = sorted(rounds, key=lambda r: r["map_fps"] / r["stage_fps"])[len(rounds) // 2]

    # 3. The scripted baseline (the SSD detector's post-processing only).
    baseline = None
    if args.model == "ssd":
        baseline_db = os.path.join(args.out, "image-baseline.sqlite")
        if os.path.exists(baseline_db):
            os.remove(baseline_db)
        baseline = json.loads(subprocess.run([sys.executable, os.path.join(HERE, "image_baseline.py"), model,
                                              baseline_db, *frames], check=True, capture_output=True,
                                             text=True).stdout)

    bound = parts["bound_frames_per_s"]
    ratios = ", ".join(f"{r['ratio']:.2f}" for r in rounds)
    ms = lambda s: f"{s * 1000:.1f} ms"  # noqa: E731
    days = lambda fps: 30e6 / fps / 86400  # noqa: E731
    lines = [
        f"{description} on {len(frames)} frames of 1920x1200 WebP q85, {cores} cores, "
        f"{args.sessions or cores} session(s), batch_size {args.batch_size}; "
        f"the median of {len(rounds)} rounds (stage / bound per round: {ratios}):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| decode one frame (read + libwebp), single-thread CPU | {ms(parts['decode_s'])} |",
        f"| resize + input tensor(s), single-thread CPU | {ms(parts['resize_s'])} |",
        f"| inference (+ counting), single-thread CPU | {ms(parts['inference_s'])} |",
        f"| bound: cores / (decode + resize + inference) | {bound:.2f} frames/s |",
        f"| the same parts with both cores busy (two benches at once) | {ms(parts['busy_cpu'])} CPU per frame: "
        f"{parts['busy_cpu'] / (cores / bound):.2f}x the solo time; "
        f"bound {parts['busy_bound']:.2f} frames/s |",
        f"| **whole stage** (`run --stages image`, overlapped, SQLite writes) | **{stage_fps:.2f} frames/s = "
        f"{stage_fps / bound:.2f} of the bound, {stage_fps / parts['busy_bound']:.2f} of the both-cores-busy bound** |",
        f"| bare ORT session, all cores, decoded tensors (inference only) | "
        f"{parts['bare_session_frames_per_s']:.2f} frames/s (stage: {stage_fps / parts['bare_session_frames_per_s']:.2f} of it) |",
        f"| whole command incl. loading {args.sessions or cores} session(s) | {wall:.1f} s, peak RSS {rss:.0f} MiB |",
        f"| 30 million frames at the stage's speed, this machine | {days(stage_fps):,.0f} days "
        f"({days(stage_fps) * cores * 24:,.0f} core-hours) |",
        f"| catalogue: the image table's row bytes per frame | {median['row_bytes']:,.0f} B |",
        f"| with `class_maps = true` (the LiDAR camera method's maps; median round) | {maps['map_bytes']:,.0f} B per "
        f"frame, {maps['map_fps']:.2f} frames/s against {maps['stage_fps']:.2f} without in the same round, "
        f"peak RSS {maps['map_rss']:.0f} MiB |",
    ]
    if args.inputs_per_call > 1:
        gains = sorted(r["stacked_fps"] / r["stage_fps"] for r in rounds)
        stacked = sorted(rounds, key=lambda r: r["stacked_fps"] / r["stage_fps"])[len(rounds) // 2]
        lines.append(f"| `inputs_per_call = {args.inputs_per_call}` (stacked session calls; median round) | "
                     f"{stacked['stacked_fps']:.2f} frames/s against {stacked['stage_fps']:.2f} with one input per "
                     f"call in the same round: {gains[len(gains) // 2]:.2f}x (rounds: "
                     f"{', '.join(f'{g:.2f}' for g in gains)}), peak RSS {stacked['stacked_rss']:.0f} MiB against "
                     f"{stacked['rss']:.0f} |")
    if baseline:
        lines.append(f"| Python: Pillow + onnxruntime + numpy + sqlite3 (`bench/image_baseline.py`) | "
                     f"{baseline['frames_per_s']:.1f} frames/s (drivemeta {stage_fps / baseline['frames_per_s']:.2f}x faster) |")
    report = "\n".join(lines)
    print(report)
    with open(os.path.join(args.out, f"image-{args.model}.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
