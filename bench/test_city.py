#!/usr/bin/env python3
"""Unit tests of the city benchmark's generator and result writer (run by the integration
test `bench_smoke`, and by hand: python3 bench/test_city.py)."""
import csv
import os
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import city  # noqa: E402


class Generator(unittest.TestCase):
    def test_rows_trips_proportions_and_extent(self):
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, "m.csv")
            days = city.generate(path, 22_000, 3, seed=1)
            with open(path) as f:
                rows = list(csv.DictReader(f))
        self.assertEqual(len(rows), 22_000)
        self.assertEqual(len({r["trip_id"] for r in rows}), 3)
        lidar = sum(r["kind"] == "lidar" for r in rows) / len(rows)
        self.assertAlmostEqual(lidar, 1 / 11, delta=0.01)
        self.assertEqual({r["sensor"] for r in rows if r["kind"] == "image"}, set(city.CAMERAS))
        for r in rows:
            self.assertLessEqual(abs(float(r["lat"]) - city.LAT0), city.HALF_LAT + 0.001)
            self.assertLessEqual(abs(float(r["lon"]) - city.LON0), city.HALF_LON + 0.001)
            self.assertTrue(city.START <= float(r["time"]) < city.END)
        # Cameras carry a heading, sweeps do not; times within a trip step by 0.1 s.
        self.assertTrue(all(r["heading_deg"] for r in rows if r["kind"] == "image"))
        self.assertFalse(any(r["heading_deg"] for r in rows if r["kind"] == "lidar"))
        first = [float(r["time"]) for r in rows if r["trip_id"] == "city-00000"][:3]
        self.assertAlmostEqual(first[1] - first[0], 0.1, places=3)
        self.assertTrue(days)
        self.assertTrue(all(city.START // 86400 <= d <= city.END // 86400 for d in days))

    def test_pit30m_sizes(self):
        self.assertEqual(city.trips_for(30_000_000), 1_343)
        self.assertEqual(city.trips_for(1_000_000), 45)
        self.assertEqual(city.trips_for(10), 1)

    def test_same_seed_same_city(self):
        with tempfile.TemporaryDirectory() as folder:
            a, b = os.path.join(folder, "a.csv"), os.path.join(folder, "b.csv")
            city.generate(a, 5_000, 2, seed=7)
            city.generate(b, 5_000, 2, seed=7)
            with open(a) as first, open(b) as second:
                self.assertEqual(first.read(), second.read())


class Results(unittest.TestCase):
    def size(self, frames, pipeline_s, query_s):
        step = {"wall": pipeline_s / 3, "rss": 90.0}
        return {"frames": frames, "trips": city.trips_for(frames), "ingest": step, "sun": step, "weather": step,
                "export": {"wall": 1.0, "rss": 70.0, "bytes": 1}, "bytes_per_frame": 300.0,
                "queries": {"low_sun_share_per_trip": query_s, "sun_in_camera_view": 0.5}}

    def test_tables_and_verdicts(self):
        meta = {"command": "", "machine": "2 CPUs", "date": "2026-12-14", "version": "drivemeta 0.1.0"}
        extras = {"pvlib_fps": 100_000.0, "skyfield_fps": 2_000.0, "skyfield_frames": 5_000, "plan": "x need 3 requests",
                  "image_fps": 500.0, "image_frames": 100, "image_rss": 50.0, "notes": ["a note"]}
        sizes = [self.size(1_000_000, 12.0, 0.4), self.size(30_000_000, 700.0, 12.5)]
        text = city.results_markdown(meta, sizes, extras)
        self.assertIn("| 30,000,000 | 1,343 |", text)
        self.assertIn("**missed** by 460 s", text)          # 700 s > 240 s
        self.assertIn("low_sun_share_per_trip 12.5 s | **missed** by 10.5 s", text)
        self.assertIn("| peak RSS under 1000 MB at every step | 90 MiB | met |", text)
        # The sun rows: 1,000,000 frames in 4 s, against the baselines' rates.
        self.assertIn("| drivemeta `run --stages sun` | 1,000,000 | 250,000 | 1 |", text)
        self.assertIn("| 1,000,000 | 100,000 | 2.5x |", text)
        self.assertIn("| 5,000 | 2,000 | 125x |", text)
        self.assertIn("**extrapolated**", text)
        self.assertIn("- a note", text)
        # Under the targets: met.
        text = city.results_markdown(meta, [self.size(30_000_000, 230.0, 1.5)], extras)
        self.assertNotIn("missed", text)
        # A listing's first page over the synthetic image rows counts among the queries.
        slow = self.size(30_000_000, 230.0, 1.5)
        slow["image_listings"] = {"image_rows": 27, "fill_s": 1.0, "walks": {}, "first_page": {
            "custom_occlusion_group": {"rows": 27, "seconds": 2.5},
            "rainy_night_occluded_frames": {"rows": 3, "seconds": 0.1},
            "crowded_crossing_frames": {"rows": 2, "seconds": 0.2}}}
        text = city.results_markdown(meta, [slow], extras)
        self.assertIn("| 30,000,000 | 27 | 27 rows, 2.500 s | 3 rows, 0.100 s | 2 rows, 0.200 s |", text)
        self.assertIn("slowest: custom_occlusion_group (image rows) 2.5 s | **missed** by 0.5 s", text)
        self.assertIn("(this run's largest size", city.results_markdown(meta, [self.size(1_000, 1.0, 0.1)], extras))

    def test_queries_are_read_from_the_docs(self):
        names = [name for name, _ in city.queries()]
        self.assertIn("low_sun_share_per_trip", names)
        self.assertTrue(all(sql.upper().startswith("SELECT") for _, sql in city.queries()))


if __name__ == "__main__":
    unittest.main()
