#!/usr/bin/env python3
"""Oracle for the quality stage: its statistics computed independently with numpy and
scipy on images decoded by Pillow, written to tests/data/quality_oracle.csv.

    python3 -m pip install numpy pillow scipy
    python3 scripts/oracle_quality.py            # from the repository root, ../shared beside it

Definitions (src/stage/quality/measure.rs says the same in Rust):
- luma: BT.601 in 8-bit fixed point, (77 R + 150 G + 29 B + 128) >> 8;
- exposure: mean luma; % of pixels with luma < 16 and > 239;
- sharpness: population variance of the 4-neighbour Laplacian over interior pixels;
- motion blur: with E(d) the summed squared neighbour differences along direction d, the
  larger of 1 - min/max within (0, 90 degrees) and within (45, 135 degrees), a pair with
  both 0 counting 0; empty when every E is 0 (a flat frame);
- glare: 4-connected components (scipy.ndimage.label) of pixels with luma >= 250 covering at
  least ceil(0.0005 * pixels) pixels: their % of the frame and their count.

The rows cover real images (KITTI PNGs, the Pit30M site's JPEGs, the Cityscapes palette
PNG, the demo's WebP frames) and synthetic PNGs with known properties that this script
writes to tests/data/quality/ (a sun disc with a specular point, a dark ramp, a horizontal
streak). Pillow and drivemeta decode PNG and WebP alike (lossless, or both libwebp); JPEG
decoders differ by a count or two per pixel, so the test compares JPEG rows with
tolerances (see tests/integration/quality.rs).
"""

import csv
import math
import os
import sys

import numpy as np
from PIL import Image
from scipy import ndimage

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "datasets")

REAL = [
    "kitti/object/training/image_2/000000.png",
    "kitti/object/training/image_2/000001.png",
    "kitti/object/training/image_2/000002.png",
    "pit30m/hero_bg.jpg",
    "pit30m/hero_bg2.jpg",
    "cityscapes/demo.png",
]
DEMO = ["fixtures/demo/cameras/000005.night.webp"] + [
    f"fixtures/demo/2017-06-21-dawn-0f3a/cameras/front/{i:06d}.day.webp" for i in (0, 7)
]


def luma_of(rgb):
    rgb = rgb.astype(np.uint32)
    return ((77 * rgb[..., 0] + 150 * rgb[..., 1] + 29 * rgb[..., 2] + 128) >> 8).astype(np.int64)


def statistics(y):
    h, w = y.shape
    n = float(w * h)
    row = {
        "luma_mean": y.mean(),
        "underexposed_pct": 100.0 * (y < 16).sum() / n,
        "overexposed_pct": 100.0 * (y > 239).sum() / n,
    }
    c = y[1:-1, 1:-1]
    lap = y[:-2, 1:-1] + y[2:, 1:-1] + y[1:-1, :-2] + y[1:-1, 2:] - 4 * c
    row["sharpness"] = lap.astype(np.float64).var()
    dx = y[1:-1, 2:] - c
    dy = y[2:, 1:-1] - c
    d45 = y[2:, 2:] - c
    d135 = y[2:, :-2] - c
    e = [int((dx**2).sum()), int((dy**2).sum()), int((d45**2).sum()), int((d135**2).sum())]

    def anisotropy(a, b):
        return 0.0 if max(a, b) == 0 else 1.0 - min(a, b) / max(a, b)

    row["motion_blur"] = "" if max(e) == 0 else max(anisotropy(e[0], e[1]), anisotropy(e[2], e[3]))
    labels, count = ndimage.label(y >= 250)  # default structure: 4-connected
    sizes = np.bincount(labels.ravel())[1:] if count else np.array([], dtype=np.int64)
    minimum = max(1, math.ceil(0.0005 * n))
    glare = sizes[sizes >= minimum]
    row["glare_pct"] = 100.0 * glare.sum() / n
    row["glare_blobs"] = int(len(glare))
    row["width"], row["height"] = w, h
    return row


def synthetic(name):
    """The synthetic frames (RGB uint8), also written by the integration test."""
    w, h = 240, 150
    yy, xx = np.mgrid[0:h, 0:w]
    if name == "synthetic_sun.png":
        # Sky-blue frame, a saturated disc (the sun) of radius 18 and a specular point.
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[...] = (110, 160, 220)
        sun = (xx - 180) ** 2 + (yy - 40) ** 2 <= 18**2
        speck = (xx - 50) ** 2 + (yy - 110) ** 2 <= 2**2
        rgb[sun | speck] = (255, 255, 255)
        return rgb
    if name == "synthetic_dark.png":
        # A night frame: a ramp from 0 to 63 across.
        v = (xx * 64 // w).astype(np.uint8)
        return np.repeat(v[..., None], 3, axis=2)
    if name == "synthetic_streak.png":
        # Seeded noise, each pixel the mean of 9 along its row (horizontal motion).
        rng = np.random.default_rng(7)
        noise = rng.integers(40, 216, size=(h, w)).astype(np.float64)
        kernel = np.ones(9) / 9
        streak = np.apply_along_axis(lambda r: np.convolve(r, kernel, mode="same"), 1, noise)
        v = np.clip(np.round(streak), 0, 255).astype(np.uint8)
        return np.repeat(v[..., None], 3, axis=2)
    raise ValueError(name)


SYNTHETIC = ["synthetic_sun.png", "synthetic_dark.png", "synthetic_streak.png"]


def main():
    rows = []
    for name in REAL:
        path = os.path.join(SHARED, name)
        if not os.path.exists(path):
            sys.exit(f"{path} is missing: this script needs ../shared/datasets")
        rows.append(("shared:" + name, np.asarray(Image.open(path).convert("RGB"))))
    for name in DEMO:
        rows.append(("repo:" + name, np.asarray(Image.open(os.path.join(ROOT, name)).convert("RGB"))))
    for name in SYNTHETIC:
        rgb = synthetic(name)
        out = os.path.join(ROOT, "tests", "data", "quality", name)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        Image.fromarray(rgb).save(out)
        rows.append(("repo:tests/data/quality/" + name, rgb))
    fields = ["image", "luma_mean", "underexposed_pct", "overexposed_pct", "sharpness", "motion_blur",
              "glare_pct", "glare_blobs", "width", "height"]
    out = os.path.join(ROOT, "tests", "data", "quality_oracle.csv")
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        for image, rgb in rows:
            stats = statistics(luma_of(rgb))
            writer.writerow([image] + [repr(float(stats[k])) if isinstance(stats[k], float) else stats[k]
                                       for k in fields[1:]])
    print(f"wrote {out} ({len(rows)} images)")


if __name__ == "__main__":
    main()
