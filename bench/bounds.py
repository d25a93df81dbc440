#!/usr/bin/env python3
"""Each cheap step beside its bound, in one run: drivemeta's ingest, sun and weather (Dark Sky
cache) over the foundation benchmark's city, and what a bare loop over the same frames takes
(`examples/bounds.rs`: the same rows written by a bare rusqlite loop, 10,000 a transaction;
the bare solar computation; the bare cache lookup; each stage's rows written bare), each
step's time over its bound printed. drivemeta's steps run on one catalogue in turn (the ingest
makes it, so the others find it whole and skip the check at open, as a nightly job does), and
the bare loops right after them in the same round; a step's ratio is the median of the
rounds' own ratios.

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


def median_of_rounds(rounds):
    """The bare loops' figures, each the median over the rounds (their JSON, one per round)."""
    first = rounds[0]
    if isinstance(first, dict):
        return {key: median_of_rounds([r[key] for r in rounds]) for key in first}
    if isinstance(first, (int, float)) and not isinstance(first, bool):
        return median(rounds)
    return first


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
    threads = os.cpu_count() or 2
    # Each round runs drivemeta's steps and then the bare loops right after them, so that a
    # step and its bound meet the same load (a shared machine's speed drifts by half within
    # minutes); each step's ratio is the median of the rounds' own ratios.
    rounds = []
    for _ in range(args.rounds):
        remove_catalogue(catalogue)
        base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
        steps["ingest"].append(measured(base + ["ingest", manifest])[0])
        steps["sun"].append(measured(base + ["run", "--stages", "sun"])[0])
        steps["weather"].append(measured(base + ["run", "--stages", "weather", "--config", config])[0])
        rounds.append(json.loads(subprocess.run(
            [args.bounds, "--catalogue", catalogue, "--darksky", cache, "--threads", str(threads),
             "--rounds", "1"], check=True, capture_output=True, text=True).stdout))
    bare = median_of_rounds(rounds)

    # A stage computes on every core while one writer writes its rows: at best the work is
    # spread over the cores, and never less than the writing alone.
    def overlapped(compute_one_thread, write):
        return max(write, (compute_one_thread + write) / threads)

    def bound_of(step, bare):
        rows, weather = bare["stage_rows"], bare["weather"]
        if step == "ingest":
            return bare["ingest_s"]
        if step == "sun":
            return overlapped(bare["sun_one_thread_s"], rows["sun"]["write_s"])
        return weather["load_s"] + overlapped(weather["lookup_one_thread_s"], rows["weather"]["write_s"])
    each_round = {step: [times[i] / bound_of(step, rounds[i]) for i in range(args.rounds)]
                  for step, times in steps.items()}
    rows = bare["stage_rows"]
    weather = bare["weather"]
    bounds = {
        "ingest": (bound_of("ingest", bare), "the frames' rows written by a bare rusqlite loop (32 a statement, 10,000 a "
                   "transaction) into the same table; parsing the manifest not counted"),
        "sun": (bound_of("sun", bare),
                f"the sun's position (solar::Ephemeris) at every frame ({bare['sun_one_thread_s']:.2f} s on one thread) and the sun "
                f"rows written bare ({rows['sun']['write_s']:.2f} s), over {threads} cores"),
        "weather": (bound_of("weather", bare),
                    f"the cache loaded ({weather['load_s']:.2f} s), looked up at every frame "
                    f"({weather['lookup_one_thread_s']:.2f} s on one thread) and the weather rows written bare "
                    f"({rows['weather']['write_s']:.2f} s), over {threads} cores"),
    }
    lines = [
        f"| step ({args.frames:,} frames, median of {args.rounds}) | drivemeta | bound | over the bound "
        f"(median of the rounds' ratios; each round's) | the bound |",
        "|---|---:|---:|---:|---|",
    ]
    for step, times in steps.items():
        bound, what = bounds[step]
        each = ", ".join(f"{ratio:.2f}" for ratio in each_round[step])
        lines.append(f"| {step} | {median(times):.2f} s | {bound:.2f} s | {median(each_round[step]):.2f}x ({each}) | {what} |")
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
