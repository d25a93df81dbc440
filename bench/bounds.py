#!/usr/bin/env python3
"""Each cheap step beside its bound, in one run: drivemeta's ingest, sun and weather (Dark Sky
cache) over the foundation benchmark's city, and what a bare loop over the same frames takes
(`examples/bounds.rs`: the same rows written by a bare rusqlite loop, 10,000 a transaction;
the bare solar computation; the bare cache lookup; each stage's rows written bare), each
step's time over its bound printed. drivemeta's steps run on one catalogue in turn (the ingest
makes it, so the others find it whole and skip the check at open, as a nightly job does).

    cargo build --release --example bounds
    python3 bench/foundation.py && python3 bench/weather.py --rounds 1 && python3 bench/bounds.py
"""
import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured, remove_catalogue  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def median(values):
    values = sorted(values)
    return values[len(values) // 2]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--bounds", default=os.path.join(ROOT, "target", "release", "examples", "bounds"))
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    manifest = os.path.join(args.out, f"manifest-{args.frames}.csv")
    config = os.path.join(args.out, "weather-bench.toml")
    cache = os.path.join(args.out, "darksky-city")
    for needed, by in ((manifest, "bench/foundation.py"), (config, "bench/weather.py"), (args.bounds, "cargo build --release --example bounds")):
        if not os.path.exists(needed):
            sys.exit(f"{needed} missing: {by} first")
    catalogue = os.path.join(args.out, f"bounds-{args.frames}.sqlite")
    steps = {"ingest": [], "sun": [], "weather": []}
    for _ in range(args.rounds):
        remove_catalogue(catalogue)
        base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
        steps["ingest"].append(measured(base + ["ingest", manifest])[0])
        steps["sun"].append(measured(base + ["run", "--stages", "sun"])[0])
        steps["weather"].append(measured(base + ["run", "--stages", "weather", "--config", config])[0])
    threads = os.cpu_count() or 2
    bare = json.loads(subprocess.run(
        [args.bounds, "--catalogue", catalogue, "--darksky", cache, "--threads", str(threads),
         "--rounds", str(args.rounds)], check=True, capture_output=True, text=True).stdout)
    # A stage computes on every core while one writer writes its rows: at best the work is
    # spread over the cores, and never less than the writing alone.
    def overlapped(compute_one_thread, write):
        return max(write, (compute_one_thread + write) / threads)
    rows = bare["stage_rows"]
    weather = bare["weather"]
    bounds = {
        "ingest": (bare["ingest_s"], "the frames' rows written by a bare rusqlite loop (32 a statement, 10,000 a "
                   "transaction) into the same table; parsing the manifest not counted"),
        "sun": (overlapped(bare["sun_one_thread_s"], rows["sun"]["write_s"]),
                f"the sun's position (solar::Ephemeris) at every frame ({bare['sun_one_thread_s']:.2f} s on one thread) and the sun "
                f"rows written bare ({rows['sun']['write_s']:.2f} s), over {threads} cores"),
        "weather": (weather["load_s"] + overlapped(weather["lookup_one_thread_s"], rows["weather"]["write_s"]),
                    f"the cache loaded ({weather['load_s']:.2f} s), looked up at every frame "
                    f"({weather['lookup_one_thread_s']:.2f} s on one thread) and the weather rows written bare "
                    f"({rows['weather']['write_s']:.2f} s), over {threads} cores"),
    }
    lines = [
        f"| step ({args.frames:,} frames, median of {args.rounds}) | drivemeta | bound | over the bound | the bound |",
        "|---|---:|---:|---:|---|",
    ]
    for step, times in steps.items():
        wall = median(times)
        bound, what = bounds[step]
        lines.append(f"| {step} | {wall:.2f} s | {bound:.2f} s | {wall / bound:.1f}x | {what} |")
    lines.append(f"| (ingest into the table without its checks) | | {bare['ingest_without_checks_s']:.2f} s | | the checks cost "
                 f"{bare['ingest_s'] - bare['ingest_without_checks_s']:.2f} s |")
    for stage in ("sun", "weather"):
        written = rows[stage]
        lines.append(f"| ({stage} rows into the table without its checks) | | {written['write_without_checks_s']:.2f} s | | "
                     f"the checks cost {written['write_s'] - written['write_without_checks_s']:.2f} s |")
        if "categories" in written:
            text, coded = written["alone_as_text_s"], written["alone_categories_as_integers_s"]
            lines.append(f"| ({stage} rows, each way into a file of their own: as they are / with "
                         f"{', '.join(written['categories'])} as their values' indexes, checked as ranges) | | "
                         f"{text:.2f} / {coded:.2f} s | | the categories as integers: {text - coded:.2f} s less |")
    report = "\n".join(lines)
    print(report)
    with open(os.path.join(args.out, "bounds.md"), "w") as f:
        f.write(report + "\n")
    remove_catalogue(catalogue)


if __name__ == "__main__":
    main()
