//! Timing of the quality stage's parts on whole frames (bench/quality.py runs it), single
//! threaded, each frame's file read from the page cache (after a first pass):
//!
//! 1. decode: the file read and decoded to RGB (the stage's reader, decoder and buffer
//!    reuse), as `model bench` times decoding: the decode bound of every camera stage;
//! 2. luma decode: the file read and decoded as far as the quality stage goes (a lossy
//!    WebP to its Y plane, anything else to RGB);
//! 3. measure: luma, exposure, sharpness, motion blur and glare of that decoded frame.
//!
//! Prints one JSON object: the median seconds per frame of each, over `--rounds` passes.
//! Usage: quality_bench [--rounds R] FRAME...

use std::time::Instant;

use drivemeta::limits::read_regular_file;
use drivemeta::stage::quality::measure::{DEFAULT_THRESHOLDS, luma_of_source, measure};
use drivemeta::vision::decode::{LumaBuffers, decode_into, decode_luma_source};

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
    let read = |path: &std::path::Path| read_regular_file(path, u64::MAX).map_err(|e| anyhow::anyhow!(e.message));
    let (mut decode_s, mut luma_decode_s, mut measure_s) = (Vec::new(), Vec::new(), Vec::new());
    let (mut pixels, mut buffers, mut luma) = (Vec::new(), LumaBuffers::new(), Vec::new());
    let mut checksum = 0.0;
    for _ in 0..rounds {
        let (mut decode_total, mut luma_decode_total, mut measure_total) = (0.0, 0.0, 0.0);
        for path in &files {
            let started = Instant::now();
            let image = decode_into(&read(path)?, std::mem::take(&mut pixels), u64::MAX)?;
            decode_total += started.elapsed().as_secs_f64();
            pixels = image.into_pixels();

            let started = Instant::now();
            let source = decode_luma_source(&read(path)?, &mut buffers, u64::MAX)?;
            let decoded = Instant::now();
            let (width, height, luma) = luma_of_source(source, &mut luma);
            let quality = measure(luma, width as usize, height as usize, &DEFAULT_THRESHOLDS);
            measure_total += decoded.elapsed().as_secs_f64();
            luma_decode_total += (decoded - started).as_secs_f64();
            checksum += quality.sharpness;
        }
        decode_s.push(decode_total / files.len() as f64);
        luma_decode_s.push(luma_decode_total / files.len() as f64);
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
            "luma_decode_s": median(luma_decode_s),
            "measure_s": median(measure_s),
            "checksum": checksum,
        })
    );
    Ok(())
}
