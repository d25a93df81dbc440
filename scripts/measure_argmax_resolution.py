#!/usr/bin/env python3
"""The error of taking a segmentation model's argmax at its output resolution, as the image
stage does, against upsampling its logits to the frame first, as Hugging Face's
`post_process_semantic_segmentation` does (bilinear, align_corners=False, then argmax), both
against the true occlusion share. Writes docs/data/argmax_resolution.csv and prints the
tables docs/image.md quotes.

    python3 -m pip install numpy pillow
    python3 scripts/measure_argmax_resolution.py      # from the repository root, ../shared beside it

No trained segmentation weights nor ground-truth masks can be had on this machine, so:

- **The truth** is a label map drawn at full resolution: the dynamic-object boxes of the
  three KITTI object frames in ../shared (their `label_2` boxes, 1242x375), and 300 seeded
  Pit30M-size scenes (1920x1200) of cars and pedestrians standing on a ground plane, seen by
  a roof camera 2 m up with a 1000 px focal length (a pedestrian 1.7 m tall at 4-60 m is
  28-425 px tall, its legs 2-21 px wide; a car 1.5 m tall at 6-80 m is 19-250 px), drawn far
  to near.
- **The model** is an ideal one at output stride s: its logit for class c at an output pixel
  is the share of that pixel's s x s block of frame pixels that c covers, the most a model
  whose output has 1/s of the resolution can know (plus a seeded jitter of 1e-4 that breaks
  exact ties, which a real model's logits never have). A real model adds its own errors to both
  readings alike; what this measures is the part the reading adds.
- **Stage** (drivemeta): argmax per output pixel, each output pixel standing for its s x s
  frame pixels (clipped at the frame's edge). **Upsampled**: the logits bilinearly upsampled
  to the frame, argmax per frame pixel.

The occlusion share is the frame's share of pixels of dynamic classes (car, pedestrian).
Errors are in percentage points of the frame, and relative to the object's true area for
single objects of a given size placed at every offset against the stride grid.
"""

import csv
import os

import numpy as np
from PIL import Image, ImageDraw

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
OUT = os.path.join(ROOT, "docs", "data", "argmax_resolution.csv")

BACKGROUND, CAR, PERSON = 0, 1, 2
CLASSES = 3
# KITTI's dynamic classes, as tests/integration/image.rs counts them.
KITTI_DYNAMIC = {"Car": CAR, "Van": CAR, "Truck": CAR, "Tram": CAR,
                 "Pedestrian": PERSON, "Person_sitting": PERSON, "Cyclist": PERSON}


def block_shares(labels, stride):
    """The ideal model's logits: per output pixel, each class's share of its block (the
    frame's edge clips the last blocks, as the model's padding does)."""
    h, w = labels.shape
    out_h, out_w = -(-h // stride), -(-w // stride)
    padded = np.full((out_h * stride, out_w * stride), -1, dtype=np.int16)
    padded[:h, :w] = labels
    blocks = padded.reshape(out_h, stride, out_w, stride)
    inside = (blocks >= 0).sum(axis=(1, 3)).astype(np.float32)
    shares = np.stack([(blocks == c).sum(axis=(1, 3)) / inside for c in range(CLASSES)]).astype(np.float32)
    # Shares of a block are often exactly tied (2 of 4 pixels); a real model's logits never
    # are. A seeded jitter far below one pixel's share breaks the ties at random instead of
    # always towards the first class (which would bias the stage's reading by itself).
    jitter = np.random.default_rng(shares.size).uniform(0, 1e-4, shares.shape).astype(np.float32)
    return shares + jitter, inside


def stage_reading(shares, inside):
    """drivemeta: argmax per output pixel, counted for the frame
    pixels it stands for."""
    best = shares.argmax(axis=0)
    return np.array([inside[best == c].sum() for c in range(CLASSES)])


def bilinear_axis(values, size, axis):
    """torch.nn.functional.interpolate(mode="bilinear", align_corners=False) along one axis."""
    n = values.shape[axis]
    source = (np.arange(size) + 0.5) * (n / size) - 0.5
    source = np.clip(source, 0, None)
    low = np.minimum(np.floor(source).astype(int), n - 1)
    high = np.minimum(low + 1, n - 1)
    weight = (source - low).astype(np.float32)
    shape = [1] * values.ndim
    shape[axis] = size
    weight = weight.reshape(shape)
    return np.take(values, low, axis=axis) * (1 - weight) + np.take(values, high, axis=axis) * weight


def upsampled_reading(shares, h, w):
    """Hugging Face: the logits upsampled to the frame, argmax per frame pixel."""
    full = bilinear_axis(bilinear_axis(shares, h, 1), w, 2)
    best = full.argmax(axis=0)
    return np.bincount(best.ravel(), minlength=CLASSES)[:CLASSES]


def readings(labels, stride):
    """(true, stage, upsampled) pixel counts per class."""
    h, w = labels.shape
    shares, inside = block_shares(labels, stride)
    truth = np.bincount(labels.ravel(), minlength=CLASSES)[:CLASSES]
    return truth, stage_reading(shares, inside), upsampled_reading(shares, h, w)


def draw_person(draw, x, foot, height):
    """A pedestrian `height` px tall standing at (x, foot): head, torso, arms, two legs."""
    u = height
    head = 0.13 * u
    draw.ellipse([x - head / 2, foot - u, x + head / 2, foot - u + head], fill=PERSON)
    draw.rectangle([x - 0.14 * u, foot - u + head, x + 0.14 * u, foot - 0.48 * u], fill=PERSON)
    for side in (-1, 1):
        arm = x + side * 0.17 * u
        draw.rectangle([arm - 0.03 * u, foot - u + head + 0.02 * u, arm + 0.03 * u, foot - 0.5 * u], fill=PERSON)
        leg = x + side * 0.065 * u
        draw.rectangle([leg - 0.045 * u, foot - 0.48 * u, leg + 0.045 * u, foot], fill=PERSON)


def draw_car(draw, x, ground, height, width):
    """A car `height` px tall and `width` wide on the ground at `ground`: body and cabin."""
    draw.rectangle([x - width / 2, ground - 0.6 * height, x + width / 2, ground - 0.1 * height], fill=CAR)
    for side in (-1, 1):
        wheel = x + side * 0.33 * width
        draw.ellipse([wheel - 0.2 * height, ground - 0.35 * height, wheel + 0.2 * height, ground], fill=CAR)
    draw.polygon([(x - 0.42 * width, ground - 0.6 * height), (x - 0.3 * width, ground - height),
                  (x + 0.3 * width, ground - height), (x + 0.42 * width, ground - 0.6 * height)], fill=CAR)


def street_scene(rng, width=1920, height=1200, focal=1000.0, camera_m=2.0):
    """Cars and pedestrians on a ground plane, far to near, as a roof camera sees them."""
    image = Image.new("L", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(image)
    horizon = height * 0.5
    objects = [("car", rng.uniform(6, 80)) for _ in range(rng.poisson(6))]
    objects += [("person", rng.uniform(4, 60)) for _ in range(rng.poisson(4))]
    for kind, distance in sorted(objects, key=lambda o: -o[1]):
        x = width / 2 + focal * rng.uniform(-12, 12) / distance
        ground = horizon + focal * camera_m / distance
        if kind == "car":
            draw_car(draw, x, ground, focal * 1.5 / distance, focal * rng.uniform(1.8, 4.5) / distance)
        else:
            draw_person(draw, x, ground, focal * 1.7 / distance)
    return np.asarray(image, dtype=np.int16)


def kitti_frames():
    """The KITTI object frames' dynamic boxes, filled, at the frames' own size."""
    folder = os.path.join(SHARED, "datasets", "kitti", "object", "training")
    frames = []
    for name in sorted(os.listdir(os.path.join(folder, "label_2"))):
        stem = name.split(".")[0]
        with Image.open(os.path.join(folder, "image_2", stem + ".png")) as photo:
            width, height = photo.size
        labels = np.zeros((height, width), dtype=np.int16)
        with open(os.path.join(folder, "label_2", name)) as f:
            for line in f:
                parts = line.split()
                if parts and parts[0] in KITTI_DYNAMIC:
                    left, top, right, bottom = (float(v) for v in parts[4:8])
                    labels[int(round(top)):int(round(bottom)) + 1, int(round(left)):int(round(right)) + 1] = \
                        KITTI_DYNAMIC[parts[0]]
        frames.append((f"kitti {stem}", labels))
    return frames


def dynamic(counts):
    return counts[CAR] + counts[PERSON]


def main():
    rows = []
    strides = (4, 8)
    # Whole frames: the KITTI boxes, and the street scenes.
    rng = np.random.default_rng(20261220)
    scenes = [(f"scene {i:03d}", street_scene(rng)) for i in range(300)]
    for name, labels in kitti_frames() + scenes:
        pixels = labels.size
        for stride in strides:
            truth, stage, upsampled = readings(labels, stride)
            rows.append({"case": name, "stride": stride, "true_pct": 100 * dynamic(truth) / pixels,
                         "stage_pct": 100 * dynamic(stage) / pixels, "upsampled_pct": 100 * dynamic(upsampled) / pixels})
    # Single pedestrians and cars by size, at every offset against the stride grid.
    for kind in ("person", "car"):
        for size in (8, 12, 16, 24, 32, 48, 64, 128, 256):
            for stride in strides:
                for offset in range(stride):
                    for offset_y in range(stride):
                        image = Image.new("L", (size * 5 + 16, size + 16), BACKGROUND)
                        draw = ImageDraw.Draw(image)
                        x, foot = 8 + size * 2.5 + offset, 8 + size + offset_y
                        if kind == "person":
                            draw_person(draw, x, foot, size)
                        else:
                            draw_car(draw, x, foot, size, size * 2.5)
                        labels = np.asarray(image, dtype=np.int16)
                        truth, stage, upsampled = readings(labels, stride)
                        rows.append({"case": f"{kind} {size} px offset {offset},{offset_y}", "stride": stride,
                                     "true_px": int(dynamic(truth)), "stage_px": int(dynamic(stage)),
                                     "upsampled_px": int(dynamic(upsampled))})
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    fields = ["case", "stride", "true_pct", "stage_pct", "upsampled_pct", "true_px", "stage_px", "upsampled_px"]
    with open(OUT, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in row.items()})
    print(summary(rows))


def summary(rows):
    lines = ["Whole frames: occlusion share error in percentage points of the frame (reading - truth)", "",
             "| frames | stride | true share, mean | stage: bias / mean abs / max abs | upsampled: bias / mean abs / max abs |",
             "|---|---:|---:|---:|---:|"]
    for group, test in (("KITTI object 000000-000002 (boxes)", lambda c: c.startswith("kitti")),
                        ("300 street scenes, 1920x1200", lambda c: c.startswith("scene"))):
        for stride in (4, 8):
            chosen = [r for r in rows if test(r["case"]) and r["stride"] == stride]
            true = np.array([r["true_pct"] for r in chosen])
            cells = []
            for key in ("stage_pct", "upsampled_pct"):
                error = np.array([r[key] for r in chosen]) - true
                cells.append(f"{error.mean():+.4f} / {np.abs(error).mean():.4f} / {np.abs(error).max():.4f}")
            lines.append(f"| {group} | {stride} | {true.mean():.2f} % | {cells[0]} | {cells[1]} |")
    lines += ["", "Single objects: pixel count error relative to the true area, mean over every offset (max abs)", "",
              "| object | height px | stride 4: stage | stride 4: upsampled | stride 8: stage | stride 8: upsampled |",
              "|---|---:|---:|---:|---:|---:|"]
    for kind in ("person", "car"):
        for size in (8, 12, 16, 24, 32, 48, 64, 128, 256):
            cells = []
            for stride in (4, 8):
                chosen = [r for r in rows if r["case"].startswith(f"{kind} {size} px") and r["stride"] == stride]
                for key in ("stage_px", "upsampled_px"):
                    error = np.array([(r[key] - r["true_px"]) / r["true_px"] for r in chosen])
                    cells.append(f"{100 * error.mean():+.1f} % ({100 * np.abs(error).max():.1f} %)")
            lines.append(f"| {kind} | {size} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
