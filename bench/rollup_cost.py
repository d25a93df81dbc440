#!/usr/bin/env python3
"""What keeping label_cells costs the writers: ingest, sun and weather (warm Dark Sky cache)
on the synthetic city (bench/city.py's generator), with a baseline build and this one
alternated on fresh catalogues, --rounds times per size; medians, their ratio, and catalogue
bytes per frame of each.

    cargo build --release
    git worktree add /tmp/base <commit before label_cells> && (cd /tmp/base && cargo build --release)
    python3 bench/rollup_cost.py --baseline /tmp/base/target/release/drivemeta [--frames 1000000,3000000]

The last size's catalogue of this build is kept in --out (city-<frames>.sqlite), to query.
"""
import argparse
import os
import shutil
import statistics
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import city  # noqa: E402
from foundation import measured  # noqa: E402

STEPS = ("ingest", "sun", "weather")


def pipeline(drivemeta, catalogue, manifest, config):
    """Walls of each step on a fresh catalogue."""
    for suffix in ("", "-wal", "-shm", ".lock"):
        if os.path.exists(catalogue + suffix):
            os.remove(catalogue + suffix)
    base = [drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    commands = {
        "ingest": base + ["ingest", manifest],
        "sun": base + ["run", "--stages", "sun"],
        "weather": base + ["run", "--stages", "weather", "--config", config],
    }
    return {step: measured(commands[step])[0] for step in STEPS}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="the drivemeta binary before label_cells")
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--frames", default="1000000,3000000")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(HERE, "out", "rollup"))
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    print("| frames | step | baseline (median) | label_cells (median) | ratio |")
    print("|---:|---|---:|---:|---:|")
    for frames in (int(f) for f in args.frames.split(",")):
        manifest = os.path.join(args.out, f"city-{frames}.csv")
        days = city.generate(manifest, frames, city.trips_for(frames))
        cache = os.path.join(args.out, f"darksky-{frames}")
        city.darksky_cache(cache, days)
        config = os.path.join(args.out, f"weather-{frames}.toml")
        with open(config, "w") as f:
            f.write(f'[weather]\nproviders = ["darksky"]\ndarksky = {{ path = "{cache}", max_distance_km = 10 }}\n')
        walls = {"baseline": [], "new": []}
        sizes = {}
        for _ in range(args.rounds):
            for which, binary in (("baseline", args.baseline), ("new", args.drivemeta)):
                catalogue = os.path.join(args.out, f"{which}-{frames}.sqlite")
                walls[which].append(pipeline(binary, catalogue, manifest, config))
                sizes[which] = city.catalogue_bytes(catalogue) / frames
        for step in STEPS + ("total",):
            def median(which):
                if step == "total":
                    return statistics.median(sum(w.values()) for w in walls[which])
                return statistics.median(w[step] for w in walls[which])
            old, new = median("baseline"), median("new")
            print(f"| {frames:,} | {step} | {old:.2f} s | {new:.2f} s | {new / old:.3f} |", flush=True)
        print(f"| {frames:,} | bytes/frame | {sizes['baseline']:.1f} | {sizes['new']:.1f} | "
              f"{sizes['new'] / sizes['baseline']:.3f} |", flush=True)
        os.remove(manifest)
        shutil.rmtree(cache, ignore_errors=True)
        for suffix in ("", "-wal"):
            kept = os.path.join(args.out, f"new-{frames}.sqlite{suffix}")
            if os.path.exists(kept):
                os.replace(kept, os.path.join(args.out, f"city-{frames}.sqlite{suffix}"))


if __name__ == "__main__":
    main()
