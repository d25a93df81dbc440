#!/usr/bin/env python3
"""City-scale benchmark: a synthetic Pit30M (1,343 trips at 10 Hz over ~50 km2 around
Pittsburgh, Jan 2017 - Feb 2018, 30 million frames, camera and LiDAR rows in Pit30M's
proportions) through drivemeta end to end, side by side with the sun scripts a team would
write, at 1, 3, 10 and 30 million frames. Writes bench/RESULTS.md.

    cargo build --release
    python3 bench/city.py                      # the full run (about half an hour on 2 cores)
    python3 bench/city.py --scale 0.01         # 10k .. 300k frames, a quick check
    python3 bench/city.py --scale 0.0001 --results /tmp/r.md --out /tmp/city   # the CI smoke run

Per size: ingest, sun, weather from a warm cache (a Dark Sky cache covering every trip day),
the docs/queries.sql recipes on the labels view, and export to Parquet: wall time, frames/s,
peak RSS (each process's own, wait4) and catalogue bytes per frame. Once: the request count
`run --stages weather --plan` reports for the whole extent with Open-Meteo, the image stage
with the demo's tiny model on a sample (frames/s, extrapolated), and the sun baselines on the
smallest size: bench/sun_baseline.py (pvlib's SPA vectorised with numpy) on every frame and a
skyfield per-frame script on a sample (extrapolated), both writing to SQLite.
"""
import argparse
import json
import math
import os
import random
import re
import shutil
import sqlite3
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from foundation import measured  # noqa: E402

START = 1483228800  # 2017-01-01T00:00:00Z
END = 1519862400    # 2018-03-01T00:00:00Z
LAT0, LON0 = 40.4406, -79.9959
HALF_LAT, HALF_LON = 0.032, 0.042  # ~7.1 x 7.1 km: about 50 km2
PIT30M_FRAMES, PIT30M_TRIPS = 30_000_000, 1_343
# Pit30M: seven cameras at 10 Hz and one LiDAR; about 1 row in 11 is a sweep.
CAMERAS = [f"hdcam_12_{name}" for name in (
    "middle_front_roof_wide", "middle_front_roof_narrow", "left_front_roof", "right_front_roof",
    "left_side_roof", "right_side_roof", "middle_rear_roof")]
LIDAR = "hdl64e_12_middle_front_roof"
LIDAR_SHARE = 1 / 11
SIZES = [1_000_000, 3_000_000, 10_000_000, 30_000_000]
TARGET_PIPELINE_S = 240       # ingest + sun + weather at 30M frames (issue #39)
TARGET_RSS_MIB = 1000
TARGET_QUERY_S = 2           # each recipe (a listing: its first page) at 30M frames


def trips_for(frames):
    """Trips of a synthetic city of `frames` frames: Pit30M's frames per trip."""
    return max(1, round(PIT30M_TRIPS * frames / PIT30M_FRAMES))


def generate(path, frames, trips, seed=30):
    """Writes a manifest of `frames` rows over `trips` trips, streamed (bounded memory).
    Returns the set of UTC days the trips cover (for the weather cache)."""
    rng = random.Random(seed)
    days = set()
    per_trip, extra = divmod(frames, trips)
    with open(path, "w", buffering=1 << 20) as out:
        out.write("trip_id,sensor,time,lat,lon,alt_m,heading_deg,path,kind\n")
        for trip in range(trips):
            trip_id = f"city-{trip:05d}"
            n = per_trip + (1 if trip < extra else 0)
            t0 = rng.uniform(START, END - n / 10 - 3600)
            lat, lon = LAT0 + rng.uniform(-HALF_LAT, HALF_LAT), LON0 + rng.uniform(-HALF_LON, HALF_LON)
            heading, speed = rng.uniform(0, 360), rng.uniform(5, 15)
            days.update(range(int(t0 // 86400), int((t0 + n / 10) // 86400) + 1))
            camera = 0
            lines = []
            for i in range(n):
                heading = (heading + rng.gauss(0, 0.5)) % 360
                step = speed * 0.1
                lat += step * math.cos(math.radians(heading)) / 111_320
                lon += step * math.sin(math.radians(heading)) / (111_320 * math.cos(math.radians(lat)))
                # Stay inside the box: turn back at its edges.
                if abs(lat - LAT0) > HALF_LAT or abs(lon - LON0) > HALF_LON:
                    heading = (heading + 180) % 360
                stamp = t0 + i * 0.1
                if rng.random() < LIDAR_SHARE:
                    lines.append(f"{trip_id},{LIDAR},{stamp:.3f},{lat:.7f},{lon:.7f},260.0,,"
                                 f"{trip_id}/lidars/{i:07d}.npz.lz4,lidar\n")
                else:
                    sensor = CAMERAS[camera % len(CAMERAS)]
                    camera += 1
                    lines.append(f"{trip_id},{sensor},{stamp:.3f},{lat:.7f},{lon:.7f},260.0,{heading:.2f},"
                                 f"{trip_id}/cameras/{i:07d}.day.webp,image\n")
                if len(lines) >= 10_000:
                    out.write("".join(lines))
                    lines.clear()
            out.write("".join(lines))
    return days


def darksky_cache(folder, days):
    """A warm weather cache: Dark Sky responses on a 0.02-degree grid over the box, for every
    day a trip covers (and the next, for interpolation across midnight)."""
    shutil.rmtree(folder, ignore_errors=True)
    os.makedirs(folder)
    cells = [(round(LAT0 - HALF_LAT + 0.02 * i, 2), round(LON0 - HALF_LON + 0.02 * j, 2))
             for i in range(int(2 * HALF_LAT / 0.02) + 2) for j in range(int(2 * HALF_LON / 0.02) + 2)]
    for day in sorted(days | {d + 1 for d in days}):
        for lat, lon in cells:
            hours = [{"time": day * 86400 + 3600 * h, "temperature": 10 + 5 * math.sin(h / 24 * 6.28),
                      "humidity": 0.7, "cloudCover": 0.4, "windSpeed": 3.0, "visibility": 16.09,
                      "precipIntensity": 0.2 if h % 7 == 0 else 0.0} for h in range(24)]
            with open(os.path.join(folder, f"{lat:.2f}_{lon:.2f}_{day}.json"), "w") as f:
                json.dump({"latitude": lat, "longitude": lon, "hourly": {"data": hours}, "flags": {"units": "si"}}, f)
    return len(os.listdir(folder))


def queries(path=os.path.join(ROOT, "docs", "queries.sql")):
    """The named recipes of a recipe file (docs/queries.sql by default): (name, sql)."""
    with open(path) as f:
        text = f.read()
    found = []
    for block in re.split(r"^-- name: ", text, flags=re.M)[1:]:
        name, _, body = block.partition("\n")
        sql = "\n".join(line for line in body.splitlines() if not line.startswith("--")).strip()
        found.append((name.strip(), sql))
    return found


# The recipes as they were before label_cells, over `labels`: the baseline, and the answers
# today's recipes must give.
REFERENCE = os.path.join(HERE, "recipes_over_labels.sql")


# The paged listings of docs/queries.sql: the first page's key as the recipe has it, and the
# next page's key from a page's last row.
PAGED = {
    "sun_in_camera_view": ("in_view.frame_id > 0", lambda row: f"in_view.frame_id > {row[5]}"),
    "rainy_night_frames": ("rainy.frame_id > 0", lambda row: f"rainy.frame_id > {row[5]}"),
    "custom_occlusion_group": ("i.frame_id > 0", lambda row: f"i.frame_id > {row[0]}"),
    "rainy_night_occluded_frames": ("rainy.frame_id > 0", lambda row: f"rainy.frame_id > {row[0]}"),
}

# The paged listings that read the image stage's rows. The city has none (no model runs on its
# frames), so these are timed again after every camera frame gets a synthetic image row.
IMAGE_LISTINGS = ["custom_occlusion_group", "rainy_night_occluded_frames", "crowded_crossing_frames"]


def walk(db, name, sql):
    """Every page of a paged recipe, in order: the whole listing."""
    first, after = PAGED[name]
    if sql.count(first) != 1:
        sys.exit(f"{name}: the recipe's first key {first!r} is not in it once")
    rows, key = [], first
    while True:
        page = db.execute(sql.replace(first, key)).fetchall()
        if not page:
            return rows
        rows += page
        key = after(page[-1])


def time_queries(catalogue):
    """Wall seconds of each recipe, all rows fetched (a paged listing: its first page, and
    separately every page), and of each reference recipe (over labels, in the same run);
    exits if a recipe's answer (a paged listing's: all its pages) differs from its
    reference's."""
    db = sqlite3.connect(f"file:{catalogue}?mode=ro", uri=True)
    times, answers, reference, walks = {}, {}, {}, {}
    for name, sql in queries():
        started = time.perf_counter()
        answers[name] = db.execute(sql).fetchall()
        times[name] = time.perf_counter() - started
        if name in PAGED:
            started = time.perf_counter()
            answers[name] = walk(db, name, sql)
            walks[name] = {"seconds": time.perf_counter() - started, "rows": len(answers[name])}
    for name, sql in queries(REFERENCE):
        started = time.perf_counter()
        rows = db.execute(sql).fetchall()
        reference[name] = time.perf_counter() - started
        if rows != answers[name]:
            different = [(a, b) for a, b in zip(rows, answers[name]) if a != b][:3]
            sys.exit(f"{name}: the label_cells recipe's answer differs from labels' ({len(rows)} vs "
                     f"{len(answers[name])} rows; first differences, labels vs label_cells: {different})")
    db.close()
    return times, reference, walks


def duckdb_queries(parquet):
    """The same recipes with DuckDB over the Parquet export (columnar, all cores): what a
    whole-catalogue aggregate costs outside SQLite. Recipes that use SQLite-only functions or
    the stage tables (not in the export) are None."""
    try:
        import duckdb
    except ImportError:
        return {}
    con = duckdb.connect()
    con.execute(f"CREATE VIEW labels AS SELECT * FROM read_parquet('{parquet}')")
    times = {}
    # The recipes over labels (label_cells is the catalogue's, not in the export).
    for name, sql in queries(REFERENCE):
        # SQLite dialect to DuckDB's: booleans are not numbers there, strftime differs.
        sql = re.sub(r"avg\(([^()]*[<>][^()]*)\)", r"avg((\1)::INTEGER)", sql)
        sql = re.sub(r"sum\(([^()]*=[^()]*)\)", r"sum((\1)::INTEGER)", sql)
        sql = re.sub(r"strftime\('([^']*)', unix_time, 'unixepoch'\)", r"strftime(to_timestamp(unix_time), '\1')", sql)
        started = time.perf_counter()
        try:
            con.execute(sql).fetchall()
            times[name] = time.perf_counter() - started
        except duckdb.Error:
            times[name] = None
    con.close()
    return times


def fill_image_rows(catalogue):
    """Gives every camera frame an image row as the image stage writes it (migration 0002's
    shape), from a hash of its frame_id: occlusion 40 u^3 percent for u uniform in [0, 1)
    (mean 10 %, 37 % of frames above 10 %), split 60/40 between cars and people; 0 to 4
    pedestrians, 5 to 8 in one frame in 500 (a crowded crossing); one frame in a hundred
    blank. Returns the rows written and the seconds it took."""
    db = sqlite3.connect(catalogue)
    started = time.perf_counter()
    db.executescript("""
        INSERT INTO stage_configs (stage, version, params, first_used_at)
        VALUES ('image', 0, '{"synthetic": "bench/city.py"}', 'now');
        INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config)
        VALUES ('bench/city.py image rows', 'completed', 'now', 'bench', 0, '{}');
        INSERT INTO image (frame_id, config_id, run_id, occlusion_pct, blank, model, model_sha256, class_fractions, note,
                           pedestrians)
        SELECT frame_id,
               (SELECT max(config_id) FROM stage_configs WHERE stage = 'image'),
               (SELECT max(run_id) FROM runs),
               CASE WHEN blank THEN NULL ELSE 40 * u * u * u END,
               blank, 'synthetic', 'bench',
               CASE WHEN blank THEN NULL
                    ELSE json_object('car', 0.24 * u * u * u, 'person', 0.16 * u * u * u, 'road', 0.5) END,
               CASE WHEN blank THEN 'blank frame' END,
               CASE WHEN blank THEN NULL WHEN (frame_id * 7919) % 500 = 0 THEN 5 + frame_id % 4 ELSE (frame_id * 31) % 5 END
        FROM (SELECT frame_id, ((frame_id * 2654435761) % 4294967296) / 4294967296.0 AS u,
                     (frame_id * 40503) % 100 = 0 AS blank
              FROM frames WHERE kind = 'image');
    """)
    db.commit()
    rows = db.execute("SELECT count(*) FROM image").fetchone()[0]
    db.close()
    return rows, time.perf_counter() - started


def time_image_listings(catalogue, check):
    """The image listings' first page once every camera frame has an image row; with `check`,
    also every page, compared with the reference's single listing (over labels)."""
    rows, seconds = fill_image_rows(catalogue)
    db = sqlite3.connect(f"file:{catalogue}?mode=ro", uri=True)
    result = {"image_rows": rows, "fill_s": seconds, "first_page": {}, "walks": {}}
    recipes, reference = dict(queries()), dict(queries(REFERENCE))
    for name in IMAGE_LISTINGS:
        started = time.perf_counter()
        page = db.execute(recipes[name]).fetchall()
        result["first_page"][name] = {"seconds": time.perf_counter() - started, "rows": len(page)}
        if check and name in reference:
            started = time.perf_counter()
            rows = walk(db, name, recipes[name])
            walked = time.perf_counter() - started
            started = time.perf_counter()
            expected = db.execute(reference[name]).fetchall()
            result["walks"][name] = {"seconds": walked, "rows": len(rows),
                                     "reference_s": time.perf_counter() - started}
            if rows != expected:
                sys.exit(f"{name}: its pages give {len(rows)} rows, the reference over labels {len(expected)}")
    db.close()
    return result


def catalogue_bytes(catalogue):
    return sum(os.path.getsize(catalogue + suffix) for suffix in ("", "-wal") if os.path.exists(catalogue + suffix))


def skyfield_sample(catalogue, frames):
    """The per-frame script a team would write with skyfield (what Pit30M used), on the first
    `frames` frames, writing to SQLite. Returns frames/s."""
    script = os.path.join(HERE, "sun_skyfield.py")
    out = subprocess.run([sys.executable, script, catalogue, "--frames", str(frames)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)["frames_per_s"]


def image_sample(drivemeta, out, frames):
    """The image stage with the demo's tiny model on `frames` copies of the demo's camera frames."""
    folder = os.path.join(out, "image-sample")
    shutil.rmtree(folder, ignore_errors=True)
    os.makedirs(folder)
    demo = os.path.join(ROOT, "fixtures", "demo", "2017-12-05-noon-7c21", "cameras", "front")
    sources = sorted(os.path.join(demo, f) for f in os.listdir(demo))
    manifest = os.path.join(folder, "manifest.csv")
    with open(manifest, "w") as f:
        f.write("trip_id,sensor,time,lat,lon,path,kind\n")
        for i in range(frames):
            f.write(f"sample,{CAMERAS[0]},{1500000000 + i * 0.1:.1f},{LAT0},{LON0},{sources[i % len(sources)]},image\n")
    catalogue = os.path.join(folder, "image.sqlite")
    config = os.path.join(folder, "image.toml")
    models = os.path.join(ROOT, "fixtures", "models")
    with open(config, "w") as f:
        f.write(f'[image]\nfile = "{models}/palette_labels_any_size.onnx"\ncard = "{models}/palette_labels_any_size.toml"\n')
    base = [drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    subprocess.run(base + ["ingest", manifest], check=True, stdout=subprocess.DEVNULL)
    wall, rss = measured(base + ["run", "--stages", "image", "--config", config])
    return frames / wall, rss


def plan_requests(drivemeta, catalogue, out):
    """What `run --stages weather --plan` says the whole extent needs from Open-Meteo."""
    config = os.path.join(out, "plan.toml")
    with open(config, "w") as f:
        f.write('[weather]\nproviders = ["open-meteo"]\n')
    text = subprocess.run([drivemeta, "--catalogue", catalogue, "--progress", "none", "run", "--stages", "weather",
                           "--plan", "--config", config], check=True, capture_output=True, text=True).stdout
    summary = [line for line in text.splitlines() if "need" in line]
    return summary[-1].strip() if summary else text.strip().splitlines()[-1]


def bench_size(frames, args, out, keep_export=False, check_listings=False):
    """Every per-size step; returns a dict of measurements."""
    trips = trips_for(frames)
    manifest = os.path.join(out, f"city-{frames}.csv")
    catalogue = os.path.join(out, f"city-{frames}.sqlite")
    for suffix in ("", "-wal", "-shm", ".checked", ".lock"):
        if os.path.exists(catalogue + suffix):
            os.remove(catalogue + suffix)
    started = time.perf_counter()
    days = generate(manifest, frames, trips)
    generated = time.perf_counter() - started
    cache = os.path.join(out, f"darksky-{frames}")
    responses = darksky_cache(cache, days)
    config = os.path.join(out, f"weather-{frames}.toml")
    with open(config, "w") as f:
        f.write(f'[weather]\nproviders = ["darksky"]\ndarksky = {{ path = "{cache}", max_distance_km = 10 }}\n')
    base = [args.drivemeta, "--catalogue", catalogue, "--progress", "none", "--quiet"]
    result = {"frames": frames, "trips": trips, "generate_s": generated, "days": len(days), "responses": responses}
    steps = [
        ("ingest", base + ["ingest", manifest]),
        ("sun", base + ["run", "--stages", "sun"]),
        ("weather", base + ["run", "--stages", "weather", "--config", config]),
    ]
    for name, command in steps:
        wall, rss = measured(command)
        result[name] = {"wall": wall, "rss": rss}
    os.remove(manifest)
    shutil.rmtree(cache, ignore_errors=True)
    result["bytes_per_frame"] = catalogue_bytes(catalogue) / frames
    result["queries"], result["reference_queries"], result["walks"] = time_queries(catalogue)
    parquet = os.path.join(out, f"city-{frames}.parquet")
    wall, rss = measured(base + ["export", "--format", "parquet", "--out", parquet, "--force"])
    result["export"] = {"wall": wall, "rss": rss, "bytes": os.path.getsize(parquet)}
    if keep_export:
        result["duckdb_queries"] = duckdb_queries(parquet)
    os.remove(parquet)
    result["image_listings"] = time_image_listings(catalogue, check_listings)
    return result, catalogue


def fmt_rate(frames, seconds):
    return f"{frames / seconds:,.0f}" if seconds > 0 else "-"


def results_markdown(meta, sizes, extras):
    """RESULTS.md: the per-step table per size, how cost grows, the targets, the baselines."""
    lines = [
        "# City-scale benchmark results",
        "",
        f"`python3 bench/city.py{meta['command']}` on {meta['machine']}, {meta['date']}, {meta['version']}.",
        "Synthetic Pit30M: " + f"{PIT30M_TRIPS:,} trips at 10 Hz over ~50 km2 around Pittsburgh, Jan 2017 - Feb 2018; "
        "camera and LiDAR rows 10:1 (seven cameras, one LiDAR). Figures are wall time, frames/s, each process's peak RSS, "
        "catalogue bytes per frame.",
        "",
        "## Per step",
        "",
        "| frames | trips | ingest | sun | weather (warm cache) | ingest + sun + weather | export parquet | peak RSS (max) | catalogue bytes/frame |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in sizes:
        pipeline = r["ingest"]["wall"] + r["sun"]["wall"] + r["weather"]["wall"]
        rss = max(r[s]["rss"] for s in ("ingest", "sun", "weather", "export"))
        cell = lambda s: f"{r[s]['wall']:.1f} s ({fmt_rate(r['frames'], r[s]['wall'])}/s)"  # noqa: E731
        lines.append(f"| {r['frames']:,} | {r['trips']:,} | {cell('ingest')} | {cell('sun')} | {cell('weather')} | "
                     f"{pipeline:.1f} s | {cell('export')} | {rss:.0f} MiB | {r['bytes_per_frame']:.0f} |")
    lines += ["", "## Queries (docs/queries.sql), seconds, all rows fetched", "",
              f"The paged listings ({', '.join(PAGED)}) return a page of 10,000 rows: their first page here, "
              "every page in the next table.", ""]
    names = list(sizes[0]["queries"])
    lines.append("| frames | " + " | ".join(names) + " |")
    lines.append("|---:|" + "---:|" * len(names))
    for r in sizes:
        lines.append(f"| {r['frames']:,} | " + " | ".join(f"{r['queries'][n]:.2f}" for n in names) + " |")
    if sizes[0].get("walks"):
        lines += ["", "Every page of the paged listings, walked as the recipe says (each after the last row's key): "
                  "rows and seconds for the whole listing, the same rows as the reference's single listing (checked):",
                  "", "| frames | " + " | ".join(PAGED) + " |", "|---:|" + "---:|" * len(PAGED)]
        for r in sizes:
            lines.append(f"| {r['frames']:,} | " + " | ".join(
                f"{r['walks'][n]['rows']:,} rows, {r['walks'][n]['seconds']:.2f} s" for n in PAGED) + " |")
    if sizes[0].get("image_listings"):
        lines += ["", "The city has no image rows (no model runs on its frames), so the listings that read them "
                  f"({', '.join(IMAGE_LISTINGS)}) were timed again after export with a synthetic image row for every "
                  "camera frame (`fill_image_rows`: mean occlusion 10 %, 37 % of frames above 10 %, one in 500 with five "
                  "pedestrians or more): their first page; "
                  "at the first size also every page of those the reference has, the same rows as the reference "
                  "over `labels` (checked), and that reference's time:", "",
                  "| frames | image rows | " + " | ".join(f"{n} first page" for n in IMAGE_LISTINGS) + " |",
                  "|---:|---:|" + "---:|" * len(IMAGE_LISTINGS)]
        for r in sizes:
            listing = r["image_listings"]
            lines.append(f"| {r['frames']:,} | {listing['image_rows']:,} | " + " | ".join(
                f"{listing['first_page'][n]['rows']:,} rows, {listing['first_page'][n]['seconds']:.3f} s"
                for n in IMAGE_LISTINGS) + " |")
        walks = sizes[0]["image_listings"]["walks"]
        for n in IMAGE_LISTINGS:
            if n in walks:
                lines.append(f"\nEvery page of {n} at {sizes[0]['frames']:,} frames: {walks[n]['rows']:,} rows, "
                             f"{walks[n]['seconds']:.2f} s; the reference over `labels`: {walks[n]['reference_s']:.2f} s.")
    reference = list(sizes[0].get("reference_queries", {}))
    if reference:
        lines += ["", "The aggregate recipes read `label_cells`. The recipes as they were before it, all over "
                  "`labels` (bench/recipes_over_labels.sql), in the same run, with the same answers (checked); "
                  "seconds, today's in brackets:", "",
                  "| frames | " + " | ".join(reference) + " |", "|---:|" + "---:|" * len(reference)]
        for r in sizes:
            lines.append(f"| {r['frames']:,} | " + " | ".join(
                f"{r['reference_queries'][n]:.2f} ({r['queries'][n]:.3f})" for n in reference) + " |")
    duck = sizes[-1].get("duckdb_queries")
    if duck:
        cells = " | ".join("n/a" if duck.get(n) is None else f"{duck[n]:.2f}" for n in names)
        lines += ["", f"The same recipes with DuckDB over the {sizes[-1]['frames']:,}-frame Parquet export "
                  "(`drivemeta export`; columnar, both cores; SQLite's `avg(boolean)` and `strftime` translated; n/a: "
                  "the recipe joins a stage table, which the export does not carry):", "",
                  "| frames | " + " | ".join(names) + " |", "|---:|" + "---:|" * len(names),
                  f"| {sizes[-1]['frames']:,} | {cells} |"]
    lines += ["", "## How cost grows", "", "Seconds per million frames (flat = linear) and peak RSS per step:", "",
              "| frames | ingest s/M | sun s/M | weather s/M | export s/M | ingest RSS | sun RSS | weather RSS | export RSS |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sizes:
        per_m = lambda s: r[s]["wall"] / (r["frames"] / 1e6)  # noqa: E731
        lines.append(f"| {r['frames']:,} | {per_m('ingest'):.2f} | {per_m('sun'):.2f} | {per_m('weather'):.2f} | "
                     f"{per_m('export'):.2f} | {r['ingest']['rss']:.0f} MiB | {r['sun']['rss']:.0f} MiB | "
                     f"{r['weather']['rss']:.0f} MiB | {r['export']['rss']:.0f} MiB |")
    largest = sizes[-1]
    pipeline = largest["ingest"]["wall"] + largest["sun"]["wall"] + largest["weather"]["wall"]
    max_rss = max(r[s]["rss"] for r in sizes for s in ("ingest", "sun", "weather", "export"))
    timed = dict(largest["queries"])
    for name, page in largest.get("image_listings", {}).get("first_page", {}).items():
        timed[f"{name} (image rows)"] = page["seconds"]
    slowest = max(timed.items(), key=lambda kv: kv[1])
    scale_note = "" if largest["frames"] >= PIT30M_FRAMES else f" (this run's largest size is {largest['frames']:,} frames, not 30 million)"
    verdict = lambda ok: "met" if ok else "**missed**"  # noqa: E731
    lines += ["", f"## Targets at the largest size{scale_note}", "",
              "| target | measured | |", "|---|---:|---|",
              f"| ingest + sun + weather under {TARGET_PIPELINE_S} s | {pipeline:.0f} s | "
              f"{verdict(pipeline < TARGET_PIPELINE_S)}{'' if pipeline < TARGET_PIPELINE_S else f' by {pipeline - TARGET_PIPELINE_S:.0f} s'} |",
              f"| peak RSS under {TARGET_RSS_MIB} MB at every step | {max_rss:.0f} MiB | {verdict(max_rss * 1.048576 < TARGET_RSS_MIB)} |",
              f"| each query under {TARGET_QUERY_S} s | slowest: {slowest[0]} {slowest[1]:.1f} s | "
              f"{verdict(slowest[1] < TARGET_QUERY_S)}{'' if slowest[1] < TARGET_QUERY_S else f' by {slowest[1] - TARGET_QUERY_S:.1f} s'} |"]
    lines += ["", "## Side by side (same machine, same run)", "",
              "| step | frames | frames/s | drivemeta sun / it |", "|---|---:|---:|---:|"]
    first = sizes[0]
    sun_fps = first["frames"] / first["sun"]["wall"]
    lines.append(f"| drivemeta `run --stages sun` | {first['frames']:,} | {sun_fps:,.0f} | 1 |")
    if extras.get("pvlib_fps"):
        lines.append(f"| bench/sun_baseline.py (pvlib SPA, numpy, sqlite3) | {first['frames']:,} | {extras['pvlib_fps']:,.0f} | "
                     f"{sun_fps / extras['pvlib_fps']:.1f}x |")
    if extras.get("skyfield_fps"):
        lines.append(f"| bench/sun_skyfield.py (skyfield per frame, sqlite3), on {extras['skyfield_frames']:,} frames | "
                     f"{extras['skyfield_frames']:,} | {extras['skyfield_fps']:,.0f} | {sun_fps / extras['skyfield_fps']:.0f}x |")
    lines += ["", "## Once", ""]
    if extras.get("plan"):
        lines.append(f"- `run --stages weather --plan` with Open-Meteo over the {largest['frames']:,}-frame city: `{extras['plan']}`.")
    if extras.get("image_fps"):
        hours = PIT30M_FRAMES / extras["image_fps"] / 3600
        lines.append(f"- Image stage, demo tiny model (192x120 WebP, `fixtures/models/palette_labels_any_size.onnx`) on "
                     f"{extras['image_frames']:,} frames: {extras['image_fps']:,.0f} frames/s, peak RSS {extras['image_rss']:.0f} MiB; "
                     f"extrapolated to 30 million frames: {hours:.1f} h (**extrapolated**; a real model's cost is its own, "
                     "see `drivemeta model bench`).")
    lines.append("- Image stage with a real segmentation architecture, and the LiDAR stage (the city has no sweeps): "
                 "`bench/image.py --model segformer-vistas` and `bench/lidar.py`, figures and the 30-million-frame bill "
                 "in docs/performance.md.")
    for note in extras.get("notes", []):
        lines.append(f"- {note}")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the sizes 1, 3, 10, 30 million")
    parser.add_argument("--out", default=os.path.join(HERE, "out", "city"))
    parser.add_argument("--results", default=os.path.join(HERE, "RESULTS.md"))
    parser.add_argument("--drivemeta", default=os.path.join(ROOT, "target", "release", "drivemeta"))
    parser.add_argument("--skyfield-frames", type=int, default=20_000)
    parser.add_argument("--image-frames", type=int, default=2_000)
    parser.add_argument("--note", action="append", default=[], help="a line added to RESULTS.md")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    sizes = [max(100, int(size * args.scale)) for size in SIZES]
    results = []
    extras = {"notes": args.note}
    for i, frames in enumerate(sizes):
        print(f"city: {frames:,} frames ...", flush=True)
        result, catalogue = bench_size(frames, args, args.out, keep_export=i == len(sizes) - 1,
                                         check_listings=i == 0)
        results.append(result)
        if i == 0:
            started = time.perf_counter()
            subprocess.run([sys.executable, os.path.join(HERE, "sun_baseline.py"), catalogue], check=True,
                           stdout=subprocess.DEVNULL)
            extras["pvlib_fps"] = frames / (time.perf_counter() - started)
            extras["skyfield_frames"] = min(args.skyfield_frames, frames)
            extras["skyfield_fps"] = skyfield_sample(catalogue, extras["skyfield_frames"])
        if i == len(sizes) - 1:
            extras["plan"] = plan_requests(args.drivemeta, catalogue, args.out)
        for suffix in ("", "-wal", "-shm", ".checked", ".lock"):
            if os.path.exists(catalogue + suffix) and i < len(sizes) - 1:
                os.remove(catalogue + suffix)
        print(json.dumps(result), flush=True)
    extras["image_frames"] = args.image_frames
    extras["image_fps"], extras["image_rss"] = image_sample(args.drivemeta, args.out, args.image_frames)
    version = subprocess.run([args.drivemeta, "--version"], capture_output=True, text=True).stdout.strip()
    meta = {
        "command": "" if args.scale == 1.0 else f" --scale {args.scale}",
        "machine": f"{os.cpu_count()} CPUs",
        "date": time.strftime("%Y-%m-%d"),
        "version": version,
    }
    with open(args.results, "w") as f:
        f.write(results_markdown(meta, results, extras))
    print(f"wrote {args.results}")


if __name__ == "__main__":
    main()
