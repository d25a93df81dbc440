//! How fast the cheap steps could be at best, over the frames of a catalogue
//! (`bench/bounds.py` runs it beside drivemeta's own steps and prints each step over its bound):
//!
//! 1. **ingest**: the catalogue's `frames` rows, already in memory, written by a bare rusqlite
//!    loop into a fresh file, 32 rows a statement and one transaction per 10,000 rows, with
//!    the same table (its checks, unique key and foreign keys) and settings (WAL,
//!    `synchronous = NORMAL`); and the same into a table without the checks, which says what
//!    they cost;
//! 2. **sun**: the sun's position by `solar::Ephemeris` (what the sun stage computes per
//!    frame) over the frames' times and positions, on one thread and on `--threads`;
//! 3. **weather**: the Dark Sky cache loaded and looked up (`weather_at`) at every frame, on one
//!    thread and on `--threads`.
//!
//! 4. **the stages' rows**: the catalogue's `sun` and `weather` rows written by the same bare
//!    loop into the same file after the frames (their foreign keys not enforced, as drivemeta's
//!    stage writer does not enforce them), and again into a copy of each table without its
//!    checks. Then, each into a fresh file of its own, alternated: the rows as they are, and
//!    with each text column of a fixed set of values (a category, checked as `x = 'a' OR
//!    ...`) stored as the value's index (`INTEGER CHECK (x BETWEEN 0 AND n - 1)`): what
//!    storing the categories as small integers would save.
//!
//! Reading the frames, parsing the manifest and the cache's files are outside every bound.
//! Prints one JSON object. Usage:
//!     bounds --catalogue FILE [--darksky DIR] [--threads N] [--rounds R]

use std::path::{Path, PathBuf};
use std::time::Instant;

use drivemeta::solar::{Atmosphere, Ephemeris};
use drivemeta::timescale::{Ut1JulianDate, UtcNanos};
use drivemeta::weather::providers::{DarkSkyCache, WeatherProvider};
use rusqlite::Connection;

/// Where and when a frame is: what the sun and the weather are computed from.
struct FrameRow {
    time_ns: i64,
    lat: Option<f64>,
    lon: Option<f64>,
    alt_m: Option<f64>,
}

fn read_frames(catalogue: &Path) -> rusqlite::Result<Vec<FrameRow>> {
    let connection = Connection::open_with_flags(catalogue, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let mut statement = connection.prepare("SELECT time_ns, lat, lon, alt_m FROM frames ORDER BY frame_id")?;
    let rows = statement
        .query_map([], |row| {
            Ok(FrameRow { time_ns: row.get(0)?, lat: row.get(1)?, lon: row.get(2)?, alt_m: row.get(3)? })
        })?
        .collect::<rusqlite::Result<Vec<_>>>()?;
    Ok(rows)
}

/// Removes a scratch database and its companion files.
fn remove_database(file: &Path) {
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", file.display()));
    }
}

/// drivemeta's settings for a fresh file, with the page size of the catalogue measured (16 KiB
/// for a catalogue made by a build since 2026-12-25, 4 KiB before): the bound writes the
/// same pages.
fn settings(page_size: i64, foreign_keys: bool) -> String {
    let foreign_keys = if foreign_keys { "ON" } else { "OFF" };
    format!(
        "PRAGMA page_size = {page_size}; PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;
         PRAGMA cache_size = -32000; PRAGMA foreign_keys = {foreign_keys};"
    )
}

/// Seconds to write `frames` into a fresh file, after `parents` (the trips and sensors its
/// foreign keys check, as drivemeta does), with drivemeta's settings.
fn write_frames(
    file: &Path,
    page_size: i64,
    frames: &TableRows,
    parents: &[(&str, TableRows)],
) -> rusqlite::Result<f64> {
    remove_database(file);
    let mut connection = Connection::open(file)?;
    connection.execute_batch(&settings(page_size, true))?;
    for (name, rows) in parents {
        write_rows(&mut connection, name, rows, false)?;
    }
    write_rows(&mut connection, "frames", frames, true)
}

/// A table's `CREATE TABLE`, its column names and all its rows, as the catalogue has them.
#[derive(Clone)]
struct TableRows {
    create: String,
    columns: Vec<String>,
    rows: Vec<Vec<rusqlite::types::Value>>,
}

fn read_table(catalogue: &Path, name: &str) -> rusqlite::Result<Option<TableRows>> {
    let connection = Connection::open_with_flags(catalogue, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let create: Option<String> = connection
        .query_row("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?", [name], |row| row.get(0))
        .ok();
    let Some(create) = create else { return Ok(None) };
    let mut statement = connection.prepare(&format!("SELECT * FROM {name}"))?;
    let columns: Vec<String> = statement.column_names().map(str::to_string).collect();
    let count = columns.len();
    let rows = statement
        .query_map([], |row| (0..count).map(|i| row.get::<_, rusqlite::types::Value>(i)).collect())?
        .collect::<rusqlite::Result<Vec<Vec<_>>>>()?;
    Ok(Some(TableRows { create, columns, rows }))
}

/// Seconds to write `table`'s rows into `connection` (its table made first), `ROWS` a
/// statement, 10,000 a transaction.
fn write_rows(connection: &mut Connection, table: &str, rows: &TableRows, timed: bool) -> rusqlite::Result<f64> {
    const ROWS: usize = 32;
    connection.execute_batch(&rows.create)?;
    let row = format!("({})", vec!["?"; rows.columns.len()].join(", "));
    let insert = |n: usize| {
        format!("INSERT INTO {table} ({}) VALUES {}", rows.columns.join(", "), vec![row.as_str(); n].join(", "))
    };
    let (many, one) = (insert(ROWS), insert(1));
    let started = Instant::now();
    for batch in rows.rows.chunks(10_000) {
        let transaction = connection.transaction()?;
        for group in batch.chunks(ROWS) {
            let full = group.len() == ROWS;
            let mut statement = transaction.prepare_cached(if full { &many } else { &one })?;
            for part in group.chunks(if full { ROWS } else { 1 }) {
                let values: Vec<&dyn rusqlite::ToSql> =
                    part.iter().flatten().map(|v| v as &dyn rusqlite::ToSql).collect();
                statement.execute(values.as_slice())?;
            }
        }
        transaction.commit()?;
    }
    Ok(if timed { started.elapsed().as_secs_f64() } else { 0.0 })
}

/// `create` (a `CREATE TABLE`) with every `CHECK (...)` clause removed.
fn without_checks(create: &str) -> Result<String, String> {
    let mut text = create.to_string();
    while let Some(start) = text.find(" CHECK (") {
        let group = start + " CHECK ".len();
        let end = group + balanced(&text[group..]).ok_or("unbalanced CHECK")?;
        text.replace_range(start..end, "");
    }
    Ok(text)
}

/// The text columns of `create` checked against a fixed set of values (`x = 'a' OR x = 'b'`
/// or `x IN ('a', 'b')`), each with its values in the order written.
fn categories_of(create: &str) -> Vec<(String, Vec<String>)> {
    let mut found = Vec::new();
    let mut rest = create;
    while let Some(at) = rest.find(" TEXT CHECK (") {
        let column = rest[..at].split_whitespace().last().unwrap_or_default().trim_start_matches([',', '(']);
        let check_start = at + " TEXT CHECK ".len();
        let check_len = balanced(&rest[check_start..]).unwrap_or(rest.len() - check_start);
        let check = &rest[check_start..check_start + check_len];
        if !check.contains("length(") && check.contains('\'') {
            let values = check.split('\'').skip(1).step_by(2).map(str::to_string).collect();
            found.push((column.to_string(), values));
        }
        rest = &rest[check_start + check_len..];
    }
    found
}

/// The length of the parenthesised group `text` starts with.
fn balanced(text: &str) -> Option<usize> {
    let mut depth = 0;
    for (i, c) in text.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => {
                depth -= 1;
                if depth == 0 {
                    return Some(i + 1);
                }
            }
            _ => {}
        }
    }
    None
}

/// Seconds to write `rows` as table `name` into a fresh `file` of their own, with
/// drivemeta's settings, their foreign keys not checked (the parents are not there).
fn write_alone(file: &Path, page_size: i64, name: &str, rows: &TableRows) -> rusqlite::Result<f64> {
    remove_database(file);
    let mut connection = Connection::open(file)?;
    connection.execute_batch(&settings(page_size, false))?;
    write_rows(&mut connection, name, rows, true)
}

/// `table` with each of `categories` stored as its value's index, as table `name`.
fn categories_as_integers(
    table: &TableRows,
    categories: &[(String, Vec<String>)],
    name: &str,
) -> Result<TableRows, String> {
    let mut create = table.create.clone();
    let mut indexes = Vec::new();
    for (column, values) in categories {
        let start = create.find(&format!("{column} TEXT CHECK (")).ok_or("category column not found")?;
        let check = start + column.len() + " TEXT CHECK ".len();
        let end = check + balanced(&create[check..]).ok_or("unbalanced CHECK")?;
        create.replace_range(
            start..end,
            &format!("{column} INTEGER CHECK ({column} BETWEEN 0 AND {})", values.len() - 1),
        );
        let index = table.columns.iter().position(|c| c == column).ok_or("category column not selected")?;
        indexes.push((index, values));
    }
    let first_name = create.find("TABLE ").ok_or("not a CREATE TABLE")? + "TABLE ".len();
    let old_name_end = first_name + create[first_name..].find([' ', '(']).ok_or("no table name")?;
    create.replace_range(first_name..old_name_end, name);
    let mut rows = table.rows.clone();
    for row in &mut rows {
        for (index, values) in &indexes {
            if let rusqlite::types::Value::Text(text) = &row[*index] {
                let code = values.iter().position(|v| v == text).ok_or_else(|| format!("{text}: not a category"))?;
                row[*index] = rusqlite::types::Value::Integer(code as i64);
            }
        }
    }
    Ok(TableRows { create, columns: table.columns.clone(), rows })
}

/// `work` over `frames` split across `threads`; seconds, and the count it returned summed.
fn on_threads(frames: &[FrameRow], threads: usize, work: impl Fn(&[FrameRow]) -> usize + Sync) -> (f64, usize) {
    let started = Instant::now();
    let chunk = frames.len().div_ceil(threads.max(1)).max(1);
    let done = std::thread::scope(|scope| {
        let work = &work;
        let workers: Vec<_> = frames.chunks(chunk).map(|part| scope.spawn(move || work(part))).collect();
        workers.into_iter().map(|w| w.join().expect("worker")).sum()
    });
    (started.elapsed().as_secs_f64(), done)
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (mut catalogue, mut darksky, mut threads, mut rounds) = (None, None, 2usize, 3usize);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--catalogue" => catalogue = args.next().map(PathBuf::from),
            "--darksky" => darksky = args.next().map(PathBuf::from),
            "--threads" => threads = args.next().ok_or("--threads N")?.parse()?,
            "--rounds" => rounds = args.next().ok_or("--rounds R")?.parse()?,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let catalogue = catalogue.ok_or("--catalogue FILE is required")?;
    let frames = read_frames(&catalogue)?;
    let page_size: i64 = Connection::open_with_flags(&catalogue, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?
        .query_row("PRAGMA page_size", [], |row| row.get(0))?;
    let table = |name: &str| -> Result<TableRows, Box<dyn std::error::Error>> {
        Ok(read_table(&catalogue, name)?.ok_or_else(|| format!("{name}: no such table"))?)
    };
    let rows = table("frames")?;
    let parents = [("trips", table("trips")?), ("sensors", table("sensors")?)];
    let scratch = std::env::temp_dir().join(format!("drivemeta-bounds-{}.sqlite", std::process::id()));

    // Without the checks: the same columns and unique key, every CHECK clause removed.
    let unchecked = TableRows { create: without_checks(&rows.create)?, ..rows.clone() };
    let mut ingest = Vec::new();
    let mut ingest_unchecked = Vec::new();
    for _ in 0..rounds {
        ingest.push(write_frames(&scratch, page_size, &rows, &parents)?);
        ingest_unchecked.push(write_frames(&scratch, page_size, &unchecked, &parents)?);
    }
    drop((rows, unchecked));
    // The stages' rows, written bare after the frames (the last round's file), with the
    // foreign keys not enforced, as drivemeta's stage writer does not (it looks for deleted
    // frames once a batch, and only after another connection committed: see
    // `catalogue::sqlite::writer::deleted_frames`).
    let mut stage_rows = serde_json::Map::new();
    {
        let mut connection = Connection::open(&scratch)?;
        connection
            .execute_batch("PRAGMA synchronous = NORMAL; PRAGMA cache_size = -32000; PRAGMA foreign_keys = OFF;")?;
        for parent in ["runs", "stage_configs"] {
            if let Some(rows) = read_table(&catalogue, parent)? {
                write_rows(&mut connection, parent, &rows, false)?;
            }
        }
        for stage in ["sun", "weather"] {
            if let Some(mut rows) = read_table(&catalogue, stage)?.filter(|t| !t.rows.is_empty()) {
                let seconds = write_rows(&mut connection, stage, &rows, true)?;
                // Again into a table without its checks, under another name.
                let unchecked = format!("{stage}_unchecked");
                let without_its_checks = without_checks(&rows.create)?.replacen(stage, &unchecked, 1);
                let checked = std::mem::replace(&mut rows.create, without_its_checks);
                let without = write_rows(&mut connection, &unchecked, &rows, true)?;
                // The table as the catalogue has it, for the categories' comparison.
                rows.create = checked;
                let mut report = serde_json::json!({ "rows": rows.rows.len(), "write_s": seconds, "write_without_checks_s": without });
                let categories = categories_of(&rows.create);
                if !categories.is_empty() {
                    // The rows as they are and with their categories as integers, each into a
                    // fresh file of its own (no foreign keys checked), alternated.
                    let coded = categories_as_integers(&rows, &categories, stage)?;
                    let alone =
                        std::env::temp_dir().join(format!("drivemeta-bounds-{}-alone.sqlite", std::process::id()));
                    let (mut as_text, mut as_integers) = (Vec::new(), Vec::new());
                    for _ in 0..rounds {
                        as_text.push(write_alone(&alone, page_size, stage, &rows)?);
                        as_integers.push(write_alone(&alone, page_size, stage, &coded)?);
                    }
                    remove_database(&alone);
                    report["categories"] =
                        categories.iter().map(|(column, _)| column.as_str()).collect::<Vec<_>>().into();
                    report["alone_as_text_s"] = median(as_text).into();
                    report["alone_categories_as_integers_s"] = median(as_integers).into();
                }
                stage_rows.insert(stage.into(), report);
            }
        }
    }
    remove_database(&scratch);

    let sun = |part: &[FrameRow]| -> usize {
        let mut ephemeris = Ephemeris::new();
        part.iter()
            .filter_map(|f| {
                let time = Ut1JulianDate::from_utc(UtcNanos(f.time_ns));
                ephemeris.sun_position(time, f.lat?, f.lon?, f.alt_m.unwrap_or(0.0), Atmosphere::default()).ok()
            })
            .map(|position| usize::from(position.altitude_deg > -90.0))
            .sum()
    };
    let sun_one: Vec<f64> = (0..rounds).map(|_| on_threads(&frames, 1, sun).0).collect();
    let sun_all: Vec<f64> = (0..rounds).map(|_| on_threads(&frames, threads, sun).0).collect();

    let mut weather = serde_json::Value::Null;
    if let Some(dir) = &darksky {
        let started = Instant::now();
        let cache = DarkSkyCache::load(dir, 10.0)?;
        let load_s = started.elapsed().as_secs_f64();
        let lookup = |part: &[FrameRow]| -> usize {
            part.iter()
                .filter_map(|f| cache.weather_at(f.lat?, f.lon?, f.time_ns as f64 / 1e9).ok())
                .map(|answer| usize::from(answer.values[0].is_some()))
                .sum()
        };
        let one: Vec<f64> = (0..rounds).map(|_| on_threads(&frames, 1, lookup).0).collect();
        let all: Vec<f64> = (0..rounds).map(|_| on_threads(&frames, threads, lookup).0).collect();
        weather = serde_json::json!({
            "load_s": load_s,
            "lookup_one_thread_s": median(one),
            "lookup_s": median(all),
            "answered": on_threads(&frames, threads, lookup).1,
        });
    }
    let report = serde_json::json!({
        "frames": frames.len(),
        "threads": threads,
        "rounds": rounds,
        "ingest_s": median(ingest),
        "ingest_without_checks_s": median(ingest_unchecked),
        "sun_one_thread_s": median(sun_one),
        "sun_s": median(sun_all),
        "weather": weather,
        "stage_rows": stage_rows,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
