#!/usr/bin/env python3
"""Camera frames for the demo (fixtures/demo): small synthetic street scenes painted in the
palette of the generated test models (scripts/gen_tiny_models.py), so the bundled demo model
(fixtures/models/palette_labels_any_size.onnx) labels them sensibly: sky, buildings, trees,
road, red cars driving across, a yellow pedestrian, orange traffic cones on the noon trip
(a construction zone), and one blank white frame per trip (Pit30M has such frames).

Writes every camera path of fixtures/demo/manifest.csv and backfill.jsonl as 192x120 WebP
(quality 85, Pit30M's aspect ratio and encoding). Deterministic.

    python3 scripts/gen_demo_images.py
"""
import csv
import json
import os

from PIL import Image, ImageDraw

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO = os.path.join(ROOT, "fixtures", "demo")
WIDTH, HEIGHT = 192, 120
SKY, BUILDING, VEGETATION, ROAD = (100, 150, 255), (90, 60, 40), (0, 160, 0), (128, 128, 128)
CAR, PERSON, CONE = (255, 0, 0), (255, 255, 0), (255, 128, 0)


def camera_paths():
    """(trip, index within the trip, relative path) of every camera frame of the demo."""
    rows = []
    with open(os.path.join(DEMO, "manifest.csv")) as f:
        rows += [(r["trip_id"], r["path"]) for r in csv.DictReader(f) if r["path"].endswith(".webp")]
    with open(os.path.join(DEMO, "backfill.jsonl")) as f:
        rows += [(r["trip_id"], r["path"]) for r in map(json.loads, f) if r.get("path", "").endswith(".webp")]
    seen = {}
    out = []
    for trip, path in rows:
        index = seen.get(trip, 0)
        seen[trip] = index + 1
        out.append((trip, index, path))
    return out


def scene(trip, index):
    if index == 7:
        return Image.new("RGB", (WIDTH, HEIGHT), (254, 254, 254))
    image = Image.new("RGB", (WIDTH, HEIGHT), SKY)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 30, 70, 60], fill=BUILDING)
    draw.rectangle([130, 38, WIDTH, 60], fill=VEGETATION)
    draw.rectangle([0, 60, WIDTH, HEIGHT], fill=ROAD)
    # Traffic: cars come closer (bigger) and drift across as the trip goes on.
    cars = 1 + (index % 3) + (2 if "noon" in trip else 0)
    for k in range(cars):
        size = 14 + 3 * ((index + 2 * k) % 5)
        x = (17 + 37 * k + 9 * index) % (WIDTH - size)
        y = 66 + (k % 2) * 18
        draw.rectangle([x, y, x + size, y + size * 0.6], fill=CAR)
    if index % 4 == 1:
        draw.rectangle([150, 52, 156, 80], fill=PERSON)
    if "noon" in trip:
        for k in range(3 + index % 3):
            x = 8 + 22 * k
            draw.polygon([(x, 112), (x + 5, 92), (x + 10, 112)], fill=CONE)
    return image


def main():
    for trip, index, path in camera_paths():
        target = os.path.join(DEMO, path)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        scene(trip, index).save(target, quality=85, method=6)
        print("wrote", os.path.relpath(target, ROOT))


if __name__ == "__main__":
    main()
