#!/usr/bin/env python3
"""Analysis benchmark: `drivemeta export` of every labels row of an annotated catalogue to
Parquet and to CSV, and `drivemeta report` over it, with rows/s and peak RSS.

    cargo build --release && python3 bench/analysis.py [--frames 1000000]
Reuses bench/out/catalogue-N.sqlite from bench/foundation.py when present (sun stage done),
else builds it (gen_manifest.py, ingest, run --stages sun).
"""
import argparse
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from foundation import measured  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    catalogue = os.path.join(args.out, f"catalogue-{args.frames}.sqlite")
    base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    if not os.path.exists(catalogue):
        manifest = os.path.join(args.out, f"manifest-{args.frames}.csv")
        if not os.path.exists(manifest):
            subprocess.run([sys.executable, os.path.join(HERE, "gen_manifest.py"), "--frames", str(args.frames),
                            "--out", manifest], check=True, stdout=subprocess.DEVNULL)
        measured(base + ["ingest", manifest])
    measured(base + ["run", "--stages", "sun"])  # no-op when already annotated
    lines = ["| step | rows | wall | rows/s | peak RSS | file size |", "|---|---:|---:|---:|---:|---:|"]
    for fmt in ("parquet", "csv"):
        out = os.path.join(args.out, f"labels-{args.frames}.{fmt}")
        wall, rss = measured(base + ["export", "--format", fmt, "--out", out, "--force"])
        size = os.path.getsize(out) / 2**20
        lines.append(f"| {fmt} | {args.frames:,} | {wall:.2f} s | {args.frames / wall:,.0f} | {rss:.0f} MiB | {size:.0f} MiB |")
    out = os.path.join(args.out, f"report-{args.frames}.html")
    wall, rss = measured(base + ["report", "--out", out, "--force"])
    size = os.path.getsize(out) / 2**20
    lines.append(f"| report (one HTML file) | {args.frames:,} | {wall:.2f} s | {args.frames / wall:,.0f} | {rss:.0f} MiB | {size:.1f} MiB |")
    report = "\n".join(lines)
    print(report)
    with open(os.path.join(args.out, "analysis.md"), "w") as f:
        f.write(report + "\n")


if __name__ == "__main__":
    main()
