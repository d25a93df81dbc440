//! Hive-partitioned exports: a folder of Parquet files with one folder level per partition
//! key, `trip_id=<id>/part-0.parquet` or `year=2017/month=6/part-<trip>.parquet`, which DuckDB,
//! Polars, pyarrow and pandas read as one dataset and prune by those keys (a filter on a trip
//! or a month opens only its files).
//!
//! The export goes trip by trip (each trip's rows come from the frames' trip index, so there
//! is no sort of the whole catalogue), a file open at a time per month of the trip, so memory
//! is bounded by a row group per open file whatever the catalogue holds. Like a one-file
//! export it is atomic: the folder is written under a temporary name and renamed into place
//! only when complete. A partition key is not repeated inside its files, as Hive and Spark
//! write them: readers take it from the path (and pandas, through pyarrow, refuses a
//! `trip_id` that is both: "Unable to merge: Field trip_id has incompatible types").

use std::collections::BTreeMap;
use std::collections::btree_map::Entry;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use super::{
    BATCH_ROWS, ColumnType, ExportError, ExportRequest, Format, Output, ParquetSink, Plan, Sink, is_stdout, plan,
    temporary_path,
};
use crate::catalogue::CatalogueReader;
use crate::contract::ValueRef;

/// What the folders split the rows by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PartitionBy {
    /// `trip_id=<id>/`: one folder per trip.
    Trip,
    /// `year=<yyyy>/month=<m>/`, by the frame's UTC time; one file per trip inside.
    Month,
}

/// A partition value as a folder name's part: bytes other than letters, digits and `-_.~`
/// percent-encoded (as Hive and Spark write them; the readers decode them).
pub fn encode_value(value: &str) -> String {
    let mut out = String::with_capacity(value.len());
    for byte in value.bytes() {
        if byte.is_ascii_alphanumeric() || b"-_.~".contains(&byte) {
            out.push(byte as char);
        } else {
            out.push_str(&format!("%{byte:02X}"));
        }
    }
    out
}

/// The longest file or folder name most filesystems take (NAME_MAX).
const NAME_MAX: usize = 255;

/// The file name of a trip's part in a month's folder: `part-<encoded trip id>.parquet`, or
/// where that is longer than a name may be, the id's start and a hash of the whole (the trip
/// id is a column of the file itself, so the name only has to be unique).
fn month_part_name(encoded: &str) -> String {
    let name = format!("part-{encoded}.parquet");
    if name.len() <= NAME_MAX {
        return name;
    }
    use sha2::Digest;
    let digest = sha2::Sha256::digest(encoded.as_bytes());
    let hash: String = digest.iter().take(12).map(|b| format!("{b:02x}")).collect();
    let start: String = encoded.chars().take(120).collect();
    format!("part-{start}-{hash}.parquet")
}

/// The UTC year and month of a time in nanoseconds.
fn year_month(time_ns: i64) -> (i32, u32) {
    use chrono::Datelike;
    let time = chrono::DateTime::from_timestamp(time_ns.div_euclid(1_000_000_000), 0).unwrap_or_default();
    (time.year(), time.month())
}

/// Exports `request` as a hive-partitioned folder at `request.out`; returns the rows and
/// files written.
pub fn export_partitioned(
    request: &ExportRequest,
    by: PartitionBy,
    cancel: &AtomicBool,
    mut progress: impl FnMut(u64, u64),
) -> Result<(u64, u64), ExportError> {
    if request.format != Format::Parquet {
        return Err(ExportError::Partitioned("--partition-by writes Parquet files (drop --format csv)"));
    }
    if is_stdout(&request.out) {
        return Err(ExportError::Partitioned("--partition-by writes a folder: give its path as --out, not -"));
    }
    if request.out.exists() && !request.force {
        return Err(ExportError::Exists(request.out.clone()));
    }
    let mut reader = CatalogueReader::open(&request.catalogue)?;
    let mut plan = plan(request, &mut reader)?;
    if by == PartitionBy::Trip
        && let Some(at) = plan.columns.iter().position(|(name, _)| *name == "trip_id")
    {
        plan.columns.remove(at);
        plan.select.remove(at);
    }
    let total = reader.integer(&plan.count_sql)? as u64;
    let mut trips: Vec<String> = Vec::new();
    reader.for_each_row("SELECT trip_id FROM trips ORDER BY trip_id", |row| {
        if let ValueRef::Text(id) = row[0] {
            trips.push(String::from_utf8_lossy(id).into_owned());
        }
        Ok::<_, ExportError>(())
    })?;

    if by == PartitionBy::Trip
        && let Some(long) = trips.iter().find(|trip| "trip_id=".len() + encode_value(trip).len() > NAME_MAX)
    {
        // The folder's name is the trip id the readers give each row: it cannot be cut short
        // or hashed without giving them another id. Refused before anything is written.
        let start: String = long.chars().take(40).collect();
        return Err(ExportError::PartitionKeyTooLong {
            key: format!("{start}..."),
            bytes: long.len(),
            max: NAME_MAX - "trip_id=".len(),
        });
    }
    let temporary = temporary_path(&request.out);
    let _ = std::fs::remove_dir_all(&temporary);
    let written = write_partitions(&mut reader, &plan, by, &trips, &temporary, cancel, |done| progress(done, total));
    let (rows, files) = match written {
        Ok(counts) => counts,
        Err(error) => {
            let _ = std::fs::remove_dir_all(&temporary);
            return Err(error);
        }
    };
    let write_error = |e: std::io::Error| ExportError::Write { path: request.out.clone(), message: e.to_string() };
    if request.out.exists() {
        // --force: the old export moves aside first, so that the name always holds a whole one.
        let old = temporary.with_extension("old");
        std::fs::rename(&request.out, &old).map_err(write_error)?;
        std::fs::rename(&temporary, &request.out).map_err(write_error)?;
        let _ = if old.is_dir() { std::fs::remove_dir_all(&old) } else { std::fs::remove_file(&old) };
    } else {
        std::fs::rename(&temporary, &request.out).map_err(write_error)?;
    }
    Ok((rows, files))
}

/// One partition file being written.
struct OpenFile {
    sink: Box<dyn Sink>,
    path: PathBuf,
    rows: u64,
}

fn open_file(path: PathBuf, columns: &[(&'static str, ColumnType)]) -> Result<OpenFile, ExportError> {
    let write_error = |message: String| ExportError::Write { path: path.clone(), message };
    if let Some(folder) = path.parent() {
        std::fs::create_dir_all(folder).map_err(|e| write_error(e.to_string()))?;
    }
    let file = File::create(&path).map_err(|e| write_error(e.to_string()))?;
    let sink = ParquetSink::new(Output::File(file), columns).map_err(write_error)?;
    Ok(OpenFile { sink: Box::new(sink), path, rows: 0 })
}

fn close_file(file: OpenFile) -> Result<(), ExportError> {
    let path = file.path;
    file.sink.finish().map_err(|message| ExportError::Write { path, message })
}

fn write_partitions(
    reader: &mut CatalogueReader,
    plan: &Plan,
    by: PartitionBy,
    trips: &[String],
    folder: &Path,
    cancel: &AtomicBool,
    mut progress: impl FnMut(u64),
) -> Result<(u64, u64), ExportError> {
    std::fs::create_dir_all(folder)
        .map_err(|e| ExportError::Write { path: folder.to_path_buf(), message: e.to_string() })?;
    let (mut rows, mut files) = (0_u64, 0_u64);
    for trip in trips {
        if cancel.load(Ordering::Relaxed) {
            return Err(ExportError::Interrupted);
        }
        let quoted = trip.replace('\'', "''");
        let filter = plan.filter.as_deref().map(|f| format!(" AND ({f})")).unwrap_or_default();
        // The frame's nanoseconds first: the month a row goes to.
        let sql = format!(
            "SELECT (SELECT time_ns FROM frames WHERE frames.frame_id = labels.frame_id), {} FROM labels \
             WHERE labels.trip_id = '{quoted}'{filter} ORDER BY labels.frame_id",
            plan.select.join(", ")
        );
        let encoded = encode_value(trip);
        let mut open: BTreeMap<(i32, u32), OpenFile> = BTreeMap::new();
        let result = reader.for_each_row(&sql, |row| {
            let key = match by {
                PartitionBy::Trip => (0, 0),
                PartitionBy::Month => match row[0] {
                    ValueRef::Integer(ns) => year_month(ns),
                    _ => (0, 0),
                },
            };
            let file = match open.entry(key) {
                Entry::Occupied(open) => open.into_mut(),
                Entry::Vacant(slot) => {
                    let path = match by {
                        PartitionBy::Trip => folder.join(format!("trip_id={encoded}")).join("part-0.parquet"),
                        PartitionBy::Month => folder
                            .join(format!("year={}", key.0))
                            .join(format!("month={}", key.1))
                            .join(month_part_name(&encoded)),
                    };
                    slot.insert(open_file(path, &plan.columns)?)
                }
            };
            file.sink.push(&row[1..]).map_err(|message| ExportError::Write { path: file.path.clone(), message })?;
            file.rows += 1;
            rows += 1;
            if file.rows.is_multiple_of(BATCH_ROWS as u64) {
                file.sink.flush_batch().map_err(|message| ExportError::Write { path: file.path.clone(), message })?;
            }
            if rows.is_multiple_of(BATCH_ROWS as u64) {
                progress(rows);
                if cancel.load(Ordering::Relaxed) {
                    return Err(ExportError::Interrupted);
                }
            }
            Ok(())
        });
        for (_, file) in std::mem::take(&mut open) {
            files += 1;
            close_file(file)?;
        }
        result?;
        progress(rows);
    }
    Ok((rows, files))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partition_values_are_safe_folder_names() {
        assert_eq!(encode_value("2017-06-21-dawn-0f3a"), "2017-06-21-dawn-0f3a");
        assert_eq!(encode_value("a b/c=d%"), "a%20b%2Fc%3Dd%25");
        assert_eq!(encode_value(".."), "..");
        assert_eq!(encode_value("é"), "%C3%A9");
    }

    #[test]
    fn long_trip_ids_make_short_unique_file_names() {
        let long = "x".repeat(300);
        let (a, b) = (month_part_name(&long), month_part_name(&format!("{long}y")));
        assert!(a.len() <= NAME_MAX && b.len() <= NAME_MAX, "{} {}", a.len(), b.len());
        assert_ne!(a, b);
        assert_eq!(month_part_name("trip-1"), "part-trip-1.parquet");
    }

    #[test]
    fn months_are_utc() {
        // 2017-06-30T23:59:59Z and one second later.
        assert_eq!(year_month(1_498_867_199_000_000_000), (2017, 6));
        assert_eq!(year_month(1_498_867_200_000_000_000), (2017, 7));
        assert_eq!(year_month(-1), (1969, 12));
    }
}
