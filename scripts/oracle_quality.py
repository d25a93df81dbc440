#!/usr/bin/env python3
"""Oracle for the quality stage: its statistics computed independently with numpy and
scipy on images decoded by Pillow, written to tests/data/quality_oracle.csv.

    python3 -m pip install numpy pillow scipy
    python3 scripts/oracle_quality.py            # from the repository root, ../shared beside it
    python3 scripts/oracle_quality.py --round-trip

--round-trip writes nothing: it codes each real image as lossy WebP (Pillow, quality 85)
and prints how far each statistic lands from the original's, measured on the WebP's Y plane
(as the stage does) and on the luma of its RGB (the other way to read it). docs/quality.md
quotes the table.

Definitions (src/stage/quality/measure.rs says the same in Rust):
- luma: BT.601 in 8-bit fixed point, (77 R + 150 G + 29 B + 128) >> 8; of a lossy WebP (a
  file with a "VP8 " chunk), its own Y plane stretched from video range,
  round(255 (Y - 16) / 219) clamped to 0..255, the plane decoded by the libwebp that
  Pillow's wheel ships (through ctypes: Pillow itself only gives RGB);
- exposure: mean luma; % of pixels with luma < 16 and > 239;
- sharpness: population variance of the 4-neighbour Laplacian over interior pixels;
- motion blur: with E(d) the summed squared neighbour differences along direction d, the
  larger of 1 - min/max within (0, 90 degrees) and within (45, 135 degrees), a pair with
  both 0 counting 0; empty when every E is 0 (a flat frame);
- glare: 4-connected components (scipy.ndimage.label) of pixels with luma >= 250 covering at
  least ceil(0.0005 * pixels) pixels: their % of the frame and their count.

The rows cover real images (KITTI PNGs, the Pit30M site's JPEGs, the Cityscapes palette
PNG, the demo's lossy WebP frames) and synthetic frames with known properties that this
script writes to tests/data/quality/ (a sun disc with a specular point, as PNG and as lossy
WebP; a dark ramp, as PNG and as lossless WebP; a horizontal streak). Pillow and drivemeta
decode PNG and WebP alike (lossless, or both libwebp, whose VP8 decoding is exact); JPEG
decoders differ by a count or two per pixel, so the test compares JPEG rows with
tolerances (see tests/integration/quality.rs).
"""

import ctypes
import csv
import functools
import glob
import io
import math
import os
import struct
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


def luma_of_video_y(y):
    """round(255 x / 219) of x = Y - 16, halves up, in integers: floor((510 x + 219) / 438)."""
    x = y.astype(np.int64) - 16
    return np.clip((510 * x + 219) // 438, 0, 255)


def is_lossy_webp(data):
    """A RIFF WEBP file whose chunks include "VP8 " (lossy; "VP8L" is lossless)."""
    if data[:4] != b"RIFF" or data[8:12] != b"WEBP":
        return False
    at = 12
    while at + 8 <= len(data):
        tag, size = data[at:at + 4], struct.unpack("<I", data[at + 4:at + 8])[0]
        if tag == b"VP8 ":
            return True
        at += 8 + size + (size & 1)
    return False


@functools.cache
def libwebp():
    """The libwebp in Pillow's wheel (else the system's), loaded once."""
    import PIL

    libs = os.path.join(os.path.dirname(os.path.dirname(PIL.__file__)), "pillow.libs")
    found = glob.glob(os.path.join(libs, "libwebp-*.so*")) or glob.glob(os.path.join(os.path.dirname(PIL.__file__),
                                                                                      "*libwebp*"))
    lib = ctypes.CDLL(found[0] if found else "libwebp.so")
    lib.WebPDecodeYUV.restype = ctypes.POINTER(ctypes.c_uint8)
    return lib


def webp_y_plane(data):
    """The Y plane of a lossy WebP."""
    lib = libwebp()
    w, h, stride, uv_stride = (ctypes.c_int() for _ in range(4))
    u, v = ctypes.POINTER(ctypes.c_uint8)(), ctypes.POINTER(ctypes.c_uint8)()
    y = lib.WebPDecodeYUV(data, len(data), ctypes.byref(w), ctypes.byref(h), ctypes.byref(u), ctypes.byref(v),
                          ctypes.byref(stride), ctypes.byref(uv_stride))
    if not y:
        raise ValueError("libwebp could not decode the file")
    plane = np.ctypeslib.as_array(y, shape=(h.value, stride.value))[:, :w.value].copy()
    lib.WebPFree(y)
    return plane


def luma_of_file(path):
    with open(path, "rb") as f:
        data = f.read()
    if is_lossy_webp(data):
        return luma_of_video_y(webp_y_plane(data))
    return luma_of(np.asarray(Image.open(path).convert("RGB")))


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
# Re-encodings of two of them, and how: the lossy one is measured on its Y plane, the
# lossless one on its RGB (which is the PNG's, exactly).
WEBP = {"synthetic_sun.webp": ("synthetic_sun.png", {"quality": 90}),
        "synthetic_dark_lossless.webp": ("synthetic_dark.png", {"lossless": True})}


def round_trip():
    columns = ["luma_mean", "underexposed_pct", "overexposed_pct", "sharpness", "motion_blur", "glare_pct",
               "glare_blobs"]
    errors = {"Y plane": {c: [] for c in columns + ["pixel"]}, "RGB": {c: [] for c in columns + ["pixel"]}}
    for name in REAL:
        path = os.path.join(SHARED, name)
        rgb = np.asarray(Image.open(path).convert("RGB"))
        original = luma_of(rgb)
        coded = io.BytesIO()
        Image.fromarray(rgb).save(coded, "WEBP", quality=85)
        data = coded.getvalue()
        ways = {"Y plane": luma_of_video_y(webp_y_plane(data)),
                "RGB": luma_of(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))}
        want = statistics(original)
        for way, luma in ways.items():
            got = statistics(luma)
            errors[way]["pixel"].append(float(np.abs(luma - original).mean()))
            for c in columns:
                if want[c] == "" or got[c] == "":
                    continue
                error = abs(float(got[c]) - float(want[c]))
                errors[way][c].append(100.0 * error / float(want[c]) if c == "sharpness" else error)
    units = {"pixel": "luma, per pixel", "sharpness": "sharpness, % of the original's"}
    print(f"Lossy WebP (q85) of {len(REAL)} real images: the mean (largest) distance from the original's statistic")
    print()
    print("| statistic | Y plane (the stage) | luma of RGB |")
    print("|---|---:|---:|")
    for c in ["pixel"] + columns:
        cells = [f"{np.mean(errors[w][c]):.3f} ({np.max(errors[w][c]):.3f})" for w in ("Y plane", "RGB")]
        print(f"| {units.get(c, c)} | {cells[0]} | {cells[1]} |")


def main():
    if "--round-trip" in sys.argv[1:]:
        round_trip()
        return
    rows = []
    for name in REAL:
        path = os.path.join(SHARED, name)
        if not os.path.exists(path):
            sys.exit(f"{path} is missing: this script needs ../shared/datasets")
        rows.append(("shared:" + name, path))
    for name in DEMO:
        rows.append(("repo:" + name, os.path.join(ROOT, name)))
    for name in SYNTHETIC:
        out = os.path.join(ROOT, "tests", "data", "quality", name)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        Image.fromarray(synthetic(name)).save(out)
        rows.append(("repo:tests/data/quality/" + name, out))
    for name, (source, options) in WEBP.items():
        out = os.path.join(ROOT, "tests", "data", "quality", name)
        Image.fromarray(synthetic(source)).save(out, "WEBP", **options)
        rows.append(("repo:tests/data/quality/" + name, out))
    fields = ["image", "luma_mean", "underexposed_pct", "overexposed_pct", "sharpness", "motion_blur",
              "glare_pct", "glare_blobs", "width", "height"]
    out = os.path.join(ROOT, "tests", "data", "quality_oracle.csv")
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        for image, path in rows:
            stats = statistics(luma_of_file(path))
            writer.writerow([image] + [repr(float(stats[k])) if isinstance(stats[k], float) else stats[k]
                                       for k in fields[1:]])
    print(f"wrote {out} ({len(rows)} images)")


if __name__ == "__main__":
    main()
