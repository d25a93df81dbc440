#!/usr/bin/env python3
"""Offline weather for the demo trips (fixtures/demo): Dark Sky Time Machine responses (SI
units, one per cell and UTC day, as in Pit30M's darksky_api_cache.zip) and a NOAA ISD
global-hourly CSV for Pittsburgh International (KPIT, 72520094823), both in the real formats
(see ../shared/datasets/weather for real samples) with made-up, smooth values.

    python3 scripts/gen_fixture_weather.py      # writes fixtures/demo/weather/
"""
import json
import math
import os

OUT = os.path.join("fixtures", "demo", "weather")
CELL = (40.44, -79.99)
DAYS = {  # UTC midnight -> (mean temperature C, has uvIndex)
    1498003200: (21.0, True),   # 2017-06-21 (the dawn trip)
    1512432000: (-1.0, False),  # 2017-12-05 (the noon trip): no uvIndex, so drivemeta computes it
}


def darksky():
    os.makedirs(os.path.join(OUT, "darksky"), exist_ok=True)
    for midnight, (mean, has_uv) in DAYS.items():
        hours = []
        for h in range(24):
            hour = {
                "time": midnight + 3600 * h,
                "temperature": round(mean + 4 * math.sin((h - 9) / 24 * 2 * math.pi), 2),
                "humidity": round(0.6 + 0.01 * h, 2),
                "cloudCover": round(0.1 + 0.03 * h, 2),
                "windSpeed": round(2 + 0.1 * h, 2),
                "visibility": 16.09,
                "precipIntensity": 0.0 if h < 18 else 0.5,
            }
            if has_uv:
                hour["uvIndex"] = max(0, round(8 * math.sin((h - 10) / 14 * math.pi)))
            hours.append(hour)
        response = {"latitude": CELL[0], "longitude": CELL[1], "timezone": "America/New_York", "offset": -5,
                    "hourly": {"summary": "fixture", "data": hours}, "flags": {"units": "si"}}
        with open(os.path.join(OUT, "darksky", f"{CELL[0]}_{CELL[1]}_{midnight}.json"), "w") as f:
            json.dump(response, f, indent=1)


def isd():
    os.makedirs(os.path.join(OUT, "isd"), exist_ok=True)
    header = ["STATION", "DATE", "SOURCE", "LATITUDE", "LONGITUDE", "ELEVATION", "NAME", "REPORT_TYPE", "CALL_SIGN",
              "QUALITY_CONTROL", "WND", "CIG", "VIS", "TMP", "DEW", "SLP", "AA1", "GF1"]
    rows = []

    def row(date, report, tmp, dew, vis, wind="270,1,N,0041,1", aa1="01,0000,9,5", gf1="03,99,1,99,9,99,9,99999,9,99,9,99,9"):
        rows.append(["72520094823", date, "7", "40.4846", "-80.2144", "366.7", "PITTSBURGH INTERNATIONAL AIRPORT, PA US",
                     report, "KPIT ", "V030", wind, "22000,5,9,N", vis, tmp, dew, "10160,5", aa1, gf1])

    row("2017-06-21T08:51:00", "FM-15", "+0178,5", "+0150,5", "016093,5,N,5")
    row("2017-06-21T09:51:00", "FM-15", "+0183,5", "+0152,5", "012875,5,N,5")
    row("2017-06-21T10:00:00", "SOD  ", "+0250,5", "+0100,5", "999999,9,9,9")  # a daily summary: ignored
    row("2017-06-21T10:13:00", "FM-16", "+9999,9", "+0153,5", "008047,5,N,5")  # special report, no temperature
    row("2017-06-21T10:51:00", "FM-15", "+0190,5", "+0155,5", "011265,3,N,5")  # visibility flagged erroneous
    row("2017-02-14T21:51:00", "FM-15", "+0061,5", "-0039,5", "016093,5,N,5", aa1="01,0003,9,5")
    row("2017-02-14T22:51:00", "FM-15", "+0050,5", "-0044,5", "014484,5,N,5", gf1="08,99,1,99,9,99,9,99999,9,99,9,99,9")
    with open(os.path.join(OUT, "isd", "72520094823.csv"), "w") as f:
        f.write(",".join(f'"{h}"' for h in header) + "\n")
        for r in rows:
            f.write(",".join(f'"{v}"' for v in r) + "\n")


if __name__ == "__main__":
    darksky()
    isd()
    print(f"wrote {OUT}")
