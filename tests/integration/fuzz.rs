//! A bounded fuzz run over every parser that reads untrusted bytes (issue #17): manifests
//! (CSV, JSON Lines), LiDAR sweeps (PCD, KITTI `.bin`, `.npz`, `.npz.lz4`), numpy arrays,
//! camera images (JPEG, PNG, WebP), Dark Sky JSON, NOAA ISD CSV and station lists, Open-Meteo
//! JSON, image and LiDAR model cards.
//!
//! Each target starts from real samples (the fixtures) and small hand-made ones, mutated by a
//! seeded generator (bit flips, boundary bytes, numbers swapped for huge or zero ones,
//! truncation, spliced and repeated slices), for a bounded time and number of cases so that
//! it runs in CI on every push. A target must never panic (abort, overflow, index out of
//! bounds) and must stay within the limits whatever the bytes claim; each parser's `Err` is
//! the expected answer to garbage. An input that makes one panic is written to
//! `target/fuzz-crashes/` and the test fails naming it: add it to `tests/data/fuzz/` (its
//! file name starts with the target's name), where every run replays it first.

use std::path::Path;
use std::time::{Duration, Instant};

use drivemeta::limits::InputLimits;
use drivemeta::timescale::TimeBase;

use crate::util::fixture;

/// xorshift64*: deterministic, so a failure reproduces from the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Values that break parsers that trust what they read.
const NUMBERS: [&str; 9] =
    ["0", "-1", "100000000000000", "1152921504606846976", "18446744073709551615", "NaN", "1e308", "-0", "4294967296"];
const BYTES: [u8; 10] = [0, 0xff, 0x7f, 0x80, b'\n', b'"', b'{', b',', b' ', 0xfe];

/// One to four mutations of `seed`.
fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(bytes.len() + 1);
        match rng.below(7) {
            0 if !bytes.is_empty() => {
                let i = at.min(bytes.len() - 1);
                bytes[i] ^= 1 << rng.below(8);
            }
            1 if !bytes.is_empty() => {
                let i = at.min(bytes.len() - 1);
                bytes[i] = BYTES[rng.below(BYTES.len())];
            }
            2 => {
                // A run of digits becomes a boundary number.
                let start = (at..bytes.len()).find(|&i| bytes[i].is_ascii_digit());
                if let Some(start) = start {
                    let end = (start..bytes.len()).find(|&i| !bytes[i].is_ascii_digit()).unwrap_or(bytes.len());
                    bytes.splice(start..end, NUMBERS[rng.below(NUMBERS.len())].bytes());
                }
            }
            3 => bytes.truncate(at),
            4 if !bytes.is_empty() => {
                // A slice of the input, inserted elsewhere (duplicate headers, keys, lines).
                let from = rng.below(bytes.len());
                let len = rng.below(64.min(bytes.len() - from) + 1);
                let slice: Vec<u8> = bytes[from..from + len].to_vec();
                let at = at.min(bytes.len());
                bytes.splice(at..at, slice);
            }
            5 => {
                let at = at.min(bytes.len());
                bytes.splice(at..at, NUMBERS[rng.below(NUMBERS.len())].bytes());
            }
            _ => {
                // Random bytes over a stretch.
                for _ in 0..rng.below(16) {
                    if bytes.is_empty() {
                        break;
                    }
                    let i = rng.below(bytes.len());
                    bytes[i] = rng.next() as u8;
                }
            }
        }
    }
    bytes
}

/// Runs `parse` on the regression inputs kept for `target`, then on mutations of `seeds`
/// until `cases` or `budget` runs out. A panic fails the test, naming the saved input.
fn fuzz(target: &str, seeds: &[Vec<u8>], cases: usize, budget: Duration, parse: impl Fn(&[u8])) {
    let kept = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz");
    let mut inputs: Vec<Vec<u8>> = std::fs::read_dir(&kept)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&format!("{target}-")))
        .map(|e| std::fs::read(e.path()).unwrap())
        .collect();
    inputs.extend(seeds.iter().cloned());
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ target.len() as u64);
    let started = Instant::now();
    let mut ran = 0;
    for case in 0..cases + inputs.len() {
        let input = match inputs.get(case) {
            Some(kept) => kept.clone(),
            None => mutate(&seeds[rng.below(seeds.len())], &mut rng),
        };
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(&input))).is_err() {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-crashes");
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join(format!("{target}-{case}.bin"));
            std::fs::write(&path, &input).unwrap();
            panic!("{target}: case {case} panicked; input saved to {}", path.display());
        }
        ran += 1;
        if case >= inputs.len() && started.elapsed() > budget {
            break;
        }
    }
    eprintln!("fuzz {target}: {ran} inputs in {:.1}s", started.elapsed().as_secs_f64());
}

/// Cases per target, and the time each may take (CI: a few seconds a target). A longer hunt:
/// `DRIVEMETA_FUZZ_CASES=1000000 DRIVEMETA_FUZZ_SECONDS=600 cargo test --test integration fuzz::`.
static CASES: std::sync::LazyLock<usize> = std::sync::LazyLock::new(|| {
    std::env::var("DRIVEMETA_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(10_000)
});
static BUDGET: std::sync::LazyLock<Duration> = std::sync::LazyLock::new(|| {
    Duration::from_secs_f64(std::env::var("DRIVEMETA_FUZZ_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(4.0))
});

fn read(relative: &str) -> Vec<u8> {
    std::fs::read(fixture(relative)).unwrap()
}

#[test]
fn manifests() {
    let dir = tempfile::tempdir().unwrap();
    let csv = read("demo/manifest.csv");
    let jsonl = read("demo/backfill.jsonl");
    for (target, name, seeds) in [("csv", "m.csv", vec![csv]), ("jsonl", "m.jsonl", vec![jsonl])] {
        let path = dir.path().join(name);
        fuzz(target, &seeds, *CASES / 3, *BUDGET, |bytes| {
            std::fs::write(&path, bytes).unwrap();
            if let Ok(mut reader) = drivemeta::ingest::manifest::ManifestReader::open(&path, TimeBase::Unix) {
                while let Some(row) = reader.next_row() {
                    if row.is_err() {
                        break;
                    }
                }
            }
        });
    }
}

#[test]
fn sweeps() {
    let limits = InputLimits::default();
    let kitti: Vec<u8> = (0..64).flat_map(|i| [i as f32, 1.0, -2.5, 0.5]).flat_map(f32::to_le_bytes).collect();
    let mut binary_pcd =
        b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\nPOINTS 4\nDATA binary\n"
            .to_vec();
    binary_pcd.extend((0..16).flat_map(|i| (i as f32).to_le_bytes()));
    let small_ascii =
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n"
            .to_vec();
    let pcd = read("lidar/pit30m_04_every20.pcd");
    let lz4 = read("lidar/pit30m_04_every20.npz.lz4");
    let npz = {
        let mut decoder = lz4_flex::frame::FrameDecoder::new(&lz4[..]);
        let mut out = Vec::new();
        std::io::Read::read_to_end(&mut decoder, &mut out).unwrap();
        out
    };
    fuzz("pcd", &[small_ascii, binary_pcd, pcd], *CASES, *BUDGET, |b| {
        let _ = drivemeta::lidar::sweep::parse_sweep("x.pcd", b, &limits);
    });
    fuzz("kitti", &[kitti], *CASES, *BUDGET, |b| {
        let _ = drivemeta::lidar::sweep::parse_sweep("x.bin", b, &limits);
    });
    fuzz("npz", std::slice::from_ref(&npz), *CASES / 3, *BUDGET, |b| {
        let _ = drivemeta::lidar::sweep::parse_sweep("x.npz", b, &limits);
    });
    fuzz("lz4", &[lz4], *CASES / 3, *BUDGET, |b| {
        let _ = drivemeta::lidar::sweep::parse_sweep("x.npz.lz4", b, &limits);
    });
    // The .npy inside: its header (a Python literal) and its data.
    let npy = {
        let mut archive = zip::ZipArchive::new(std::io::Cursor::new(&npz)).unwrap();
        let mut entry = archive.by_name("points.npy").unwrap();
        let mut out = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut out).unwrap();
        out.truncate(4096);
        out
    };
    fuzz("npy", &[npy], *CASES, *BUDGET, |b| {
        if let Ok(array) = drivemeta::npz::NpyArray::parse(b, "fuzz") {
            let _ = array.flat_f32();
        }
    });
}

#[test]
fn images() {
    let webp = read("demo/cameras/000000.night.webp");
    let image = image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([(x * 9) as u8, (y * 13) as u8, 99]));
    let encode = |format| {
        let mut out = std::io::Cursor::new(Vec::new());
        image.write_to(&mut out, format).unwrap();
        out.into_inner()
    };
    let (png, jpeg) = (encode(image::ImageFormat::Png), encode(image::ImageFormat::Jpeg));
    fuzz("image", &[webp, png, jpeg], *CASES / 2, *BUDGET, |b| {
        let _ = drivemeta::vision::decode::decode(b);
    });
}

#[test]
fn weather_responses() {
    let darksky = read("demo/weather/darksky/40.44_-79.99_1498003200.json");
    let isd = read("demo/weather/isd/72520094823.csv");
    let history = b"\"USAF\",\"WBAN\",\"STATION NAME\",\"CTRY\",\"STATE\",\"ICAO\",\"LAT\",\"LON\",\"ELEV(M)\",\"BEGIN\",\"END\"\n\
        \"725200\",\"94823\",\"PITTSBURGH\",\"US\",\"PA\",\"KPIT\",\"+40.485\",\"-080.214\",\"+0366.7\",\"19420101\",\"20250831\"\n"
        .to_vec();
    let open_meteo = r#"[{"latitude":40.5,"longitude":-80.0,"utc_offset_seconds":0,
        "hourly_units":{"time":"unixtime","temperature_2m":"°C","wind_speed_10m":"km/h","precipitation":"mm"},
        "hourly":{"time":[1483228800,1483232400],"temperature_2m":[-2.5,null],"wind_speed_10m":[3.1,2.9],"precipitation":[0,0.2]}},
        {"latitude":40.5,"longitude":-79.75,"utc_offset_seconds":3600,"hourly_units":{"time":"iso8601","temperature_2m":"°F"},
        "hourly":{"time":["2017-01-01T01:00","2017-01-01T02:00"],"temperature_2m":[30,31]}}]"#
        .as_bytes()
        .to_vec();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    fuzz("darksky", &[darksky], *CASES / 2, *BUDGET, |b| {
        let _ = drivemeta::weather::darksky::parse(&text(b), "fuzz");
    });
    fuzz("isd", &[isd], *CASES / 2, *BUDGET, |b| {
        let _ = drivemeta::weather::isd::parse_csv(&text(b));
    });
    fuzz("isd-history", &[history], *CASES, *BUDGET, |b| {
        let _ = drivemeta::weather::isd_archive::parse_history(&text(b));
    });
    fuzz("open-meteo", &[open_meteo], *CASES, *BUDGET, |b| {
        if let Ok(series) = drivemeta::weather::open_meteo::parse(&text(b)) {
            for location in series {
                let _ = drivemeta::weather::open_meteo::missing_hours(&location.hours, 17_167);
            }
        }
    });
    fuzz("retry-after", &[b"120".to_vec(), b"Sun, 06 Nov 1994 08:49:37 GMT".to_vec()], *CASES, *BUDGET, |b| {
        let _ = drivemeta::weather::open_meteo::retry_after_s(&text(b), 784_111_777.0);
    });
}

#[test]
fn model_cards() {
    let cards: Vec<Vec<u8>> =
        ["models/palette_logits_nchw.toml", "models/palette_boxes.toml", "models/palette_masks.toml"]
            .iter()
            .map(|c| read(c))
            .collect();
    let lidar = vec![read("models/tiny_range_logits.toml")];
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    fuzz("card", &cards, *CASES / 2, *BUDGET, |b| {
        let _ = drivemeta::model::Card::parse(&text(b), false, "fuzz");
    });
    fuzz("lidar-card", &lidar, *CASES / 2, *BUDGET, |b| {
        let _ = drivemeta::lidar::card::CheckedLidarCard::parse(&text(b));
    });
}
