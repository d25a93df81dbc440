#!/usr/bin/env python3
"""The image stage as a team would script it: Pillow + onnxruntime + numpy + sqlite3.

For each frame: decode with Pillow, resize to 300x300 (bilinear), run the SSD detector, keep
boxes scoring >= 0.4 of COCO's dynamic classes, rasterise them over the frame with numpy, and
write the occlusion percentage to SQLite (one commit per 16 frames). Sequential, as such
scripts are; onnxruntime uses all cores for inference (its default).

    python3 bench/image_baseline.py MODEL OUT.sqlite FRAME...
Prints one JSON line: frames, seconds (excluding the session start), frames_per_s.
"""
import json
import sqlite3
import sys
import time

import numpy as np
import onnxruntime as ort
from PIL import Image

DYNAMIC = {1, 2, 3, 4, 6, 7, 8}  # person, bicycle, car, motorcycle, bus, train, truck
MIN_SCORE = 0.4


def main():
    model, out, frames = sys.argv[1], sys.argv[2], sys.argv[3:]
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    db = sqlite3.connect(out)
    db.execute("CREATE TABLE IF NOT EXISTS image (path TEXT PRIMARY KEY, occlusion_pct REAL)")
    started = time.perf_counter()
    for i, path in enumerate(frames):
        image = Image.open(path).convert("RGB")
        width, height = image.size
        tensor = np.asarray(image.resize((300, 300), Image.BILINEAR), dtype=np.uint8)[None]
        boxes, classes, scores, count = session.run(
            ["detection_boxes:0", "detection_classes:0", "detection_scores:0", "num_detections:0"],
            {"image_tensor:0": tensor},
        )
        mask = np.zeros((height, width), dtype=bool)
        for k in range(int(count[0])):
            if scores[0, k] >= MIN_SCORE and int(classes[0, k]) in DYNAMIC:
                y0, x0, y1, x1 = boxes[0, k]
                mask[int(round(y0 * height)):int(round(y1 * height)), int(round(x0 * width)):int(round(x1 * width))] = True
        db.execute("INSERT OR REPLACE INTO image VALUES (?, ?)", (path, 100.0 * mask.mean()))
        if i % 16 == 15:
            db.commit()
    db.commit()
    seconds = time.perf_counter() - started
    print(json.dumps({"frames": len(frames), "seconds": seconds, "frames_per_s": len(frames) / seconds}))


if __name__ == "__main__":
    main()
