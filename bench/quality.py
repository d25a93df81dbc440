#!/usr/bin/env python3
"""Quality-stage benchmark on Pit30M-shaped frames (1920x1200 WebP q85, bench/image.py's).

Each round, on the same frames, one step after the other:
  1. the decode bound: `quality_bench` (examples/quality_bench.rs) on both cores at once (two
     processes, half the frames each), each timing per frame the file read (page cache) and
     decode to RGB, the read and decode only as far as the stage goes (a lossy WebP to its Y
     plane), and the measuring. The decode bound is cores / RGB decode seconds: any camera
     stage that decodes its frames, with nothing else to do; the luma-decode bound is cores /
     Y-plane decode seconds: this stage if measuring were free;
  2. the whole stage (`drivemeta run --stages quality`: read, decode, measure, SQLite writes,
     on every core), frames/s over the run;
  3. `quality_bench` on one core, on a sample of the frames: the same times without the other
     core busy (shared caches and memory), and cores / that decode, the bound extrapolated
     from one core.

This machine's speed changes from one minute to the next (a shared host), so the bound is
measured on the same cores in the same minute as the stage, the steps alternate over
--rounds rounds, and each figure is the median of its rounds. The criterion is the median
stage over the median decode bound (target 0.9).

    cargo build --release --examples && python3 bench/quality.py [--frames 200] [--rounds 7]
    python3 bench/quality.py --baseline /path/to/old/drivemeta   # an older build's stage too,
                                                                 # in every round, order swapped
Needs Pillow (to make the frames) and ../shared/datasets/pit30m.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured, remove_catalogue, run_seconds  # noqa: E402
from image import make_frames  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SOLO_SAMPLE = 40


def parts_on_every_core(parts_bin, frames, cores):
    """quality_bench on `cores` processes at once, the frames dealt out between them: the
    mean of their per-frame times."""
    chunks = [frames[i::cores] for i in range(cores)]
    benches = [subprocess.Popen([parts_bin, "--rounds", "1", *chunk], stdout=subprocess.PIPE, text=True)
               for chunk in chunks]
    results = [json.loads(b.communicate()[0]) for b in benches]
    return {key: statistics.mean(r[key] for r in results) for key in ("decode_s", "luma_decode_s", "measure_s")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--baseline", help="an older drivemeta binary whose stage runs beside this one's")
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
    def stage_run(binary):
        """The stage's frames/s over a fresh catalogue's run, the command's wall time and RSS."""
        remove_catalogue(catalogue)
        base = [binary, "--catalogue", catalogue, "--progress", "none", "--quiet"]
        subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
        wall, rss = measured(base + ["run", "--stages", "quality"])
        return len(frames) / run_seconds(catalogue), wall, rss

    rounds = []
    for number in range(args.rounds):
        busy = parts_on_every_core(parts_bin, frames, cores)
        baseline_fps = None
        if args.baseline and number % 2 == 1:
            baseline_fps = stage_run(args.baseline)[0]
        stage_fps, wall, rss = stage_run(args.drivemeta)
        if args.baseline and number % 2 == 0:
            baseline_fps = stage_run(args.baseline)[0]
        solo = json.loads(subprocess.run([parts_bin, "--rounds", "1", *frames[:SOLO_SAMPLE]], check=True,
                                         capture_output=True, text=True).stdout)
        rounds.append({"stage_fps": stage_fps, "wall": wall, "rss": rss, "baseline_fps": baseline_fps,
                       "bound": cores / busy["decode_s"], "luma_bound": cores / busy["luma_decode_s"],
                       "busy": busy, "solo": solo, "solo_bound": cores / solo["decode_s"]})
    median = lambda key: statistics.median(r[key] for r in rounds)  # noqa: E731
    part = lambda kind, key: statistics.median(r[kind][key] for r in rounds)  # noqa: E731
    stage, bound, luma_bound, solo_bound = median("stage_fps"), median("bound"), median("luma_bound"), median(
        "solo_bound")
    per_round = ", ".join(f"{r['stage_fps'] / r['bound']:.2f}" for r in rounds)
    ms = lambda s: f"{s * 1000:.1f} ms"  # noqa: E731
    report = "\n".join([
        f"Quality stage on {len(frames)} frames of 1920x1200 WebP q85, {cores} cores; medians of {len(rounds)} "
        f"rounds (stage / that round's decode bound, in order: {per_round}):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| decode a frame to RGB (read + libwebp), every core busy | {ms(part('busy', 'decode_s'))} |",
        f"| decode it to its Y plane, as the stage does, every core busy | {ms(part('busy', 'luma_decode_s'))} |",
        f"| measure it (luma, exposure, Laplacian, gradients, glare blobs) | {ms(part('busy', 'measure_s'))} |",
        f"| **decode bound**: cores / RGB decode | **{bound:.1f} frames/s** |",
        f"| luma-decode bound: cores / Y-plane decode | {luma_bound:.1f} frames/s |",
        f"| **whole stage** (`run --stages quality`, reads and SQLite writes included) | **{stage:.1f} frames/s = "
        f"{stage / bound:.2f} of the decode bound**, {stage / luma_bound:.2f} of the luma-decode bound |",
        f"| one core alone ({SOLO_SAMPLE} frames): RGB decode, Y-plane decode, measure | "
        f"{ms(part('solo', 'decode_s'))}, {ms(part('solo', 'luma_decode_s'))}, {ms(part('solo', 'measure_s'))} |",
        f"| the bound extrapolated from one core: cores / its RGB decode | {solo_bound:.1f} frames/s; the stage "
        f"{stage / solo_bound:.2f} of it |",
        *([f"| the baseline's stage ({args.baseline}), per round: "
           + ", ".join(f"{r['baseline_fps']:.1f} ({r['baseline_fps'] / r['bound']:.2f})" for r in rounds)
           + f" | {median('baseline_fps'):.1f} frames/s = {median('baseline_fps') / bound:.2f} of the decode bound; "
           f"this build's stage per round: " + ", ".join(f"{r['stage_fps']:.1f}" for r in rounds) + " |"]
          if args.baseline else []),
        f"| whole command | {median('wall'):.1f} s, peak RSS {median('rss'):.0f} MiB |",
        f"| 30 million frames at this rate on this machine | {30e6 / stage / 3600:.0f} hours |",
    ])
    print(report)
    with open(os.path.join(args.out, "quality.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
