//! Timing of the quality stage's parts on whole frames (bench/quality.py runs it), single
//! threaded:
//!
//! 1. decode: the frame's file read (from the page cache, after a first pass) and decoded to
//!    RGB (the stage's reader, decoder and buffer reuse), as `model bench` times decoding;
//! 2. measure: luma, exposure, sharpness, motion blur and glare of the decoded frame.
//!
//! Prints one JSON object: the median seconds per frame of each, over `--rounds` passes.
//! Usage: quality_bench [--rounds R] FRAME...

use std::time::Instant;

use drivemeta::limits::read_regular_file;
use drivemeta::stage::quality::measure::{DEFAULT_THRESHOLDS, luma_of_rgb, measure};
use drivemeta::vision::decode::decode_into;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let (mut rounds, mut files) = (3, Vec::new());
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--rounds" => rounds = args.next().unwrap_or_default().parse()?,
            _ => {
                std::fs::read(&arg)?; // into the page cache, as the stage finds it after ingest
                files.push(std::path::PathBuf::from(arg));
            }
        }
    }
    anyhow::ensure!(!files.is_empty(), "usage: quality_bench [--rounds R] FRAME...");
    let (mut decode_s, mut measure_s) = (Vec::new(), Vec::new());
    let (mut pixels, mut luma) = (Vec::new(), Vec::new());
    let mut checksum = 0.0;
    for _ in 0..rounds {
        let (mut decode_total, mut measure_total) = (0.0, 0.0);
        for path in &files {
            let started = Instant::now();
            let bytes = read_regular_file(path, u64::MAX).map_err(|e| anyhow::anyhow!(e.message))?;
            let image = decode_into(&bytes, std::mem::take(&mut pixels), u64::MAX)?;
            let decoded = Instant::now();
            luma_of_rgb(&image.pixels, &mut luma);
            let quality = measure(&luma, image.width as usize, image.height as usize, &DEFAULT_THRESHOLDS);
            measure_total += decoded.elapsed().as_secs_f64();
            decode_total += (decoded - started).as_secs_f64();
            checksum += quality.sharpness;
            pixels = image.into_pixels();
        }
        decode_s.push(decode_total / files.len() as f64);
        measure_s.push(measure_total / files.len() as f64);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "{}",
        serde_json::json!({
            "frames": files.len(),
            "rounds": rounds,
            "decode_s": median(decode_s),
            "measure_s": median(measure_s),
            "checksum": checksum,
        })
    );
    Ok(())
}
