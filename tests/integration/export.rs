//! `drivemeta export`: typed Parquet and CSV read back by the Rust reader and by DuckDB, bad
//! requests refused with nothing written, interrupted exports leaving no file. On SQLite and
//! PostgreSQL catalogues.

use std::process::Stdio;

use arrow_array::Array;
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int64Type, TimestampNanosecondType};
use arrow_schema::{DataType, TimeUnit};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rusqlite::types::Value;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture, stderr, stdout, synthetic_manifest};

fn annotated_demo(db: Db) -> Option<TestCatalogue> {
    let catalogue = TestCatalogue::on(db)?;
    let manifest = fixture("demo/manifest.csv");
    let backfill = fixture("demo/backfill.jsonl");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run"]), 0);
    Some(catalogue)
}

fn parquet_has_proper_types_and_the_same_values(db: Db) {
    let Some(catalogue) = annotated_demo(db) else { return };
    let out = catalogue.dir.path().join("labels.parquet");
    let output = catalogue.run(&["export", "--format", "parquet", "--out", out.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("wrote 70 rows"), "{}", stdout(&output));

    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&out).unwrap()).unwrap();
    let schema = reader.schema().clone();
    let expect_type = |name: &str, data_type: DataType| {
        assert_eq!(schema.field_with_name(name).unwrap().data_type(), &data_type, "{name}");
    };
    expect_type("frame_id", DataType::Int64);
    expect_type("time_utc", DataType::Timestamp(TimeUnit::Nanosecond, Some("UTC".into())));
    expect_type("sun_in_fov", DataType::Boolean);
    expect_type("sun_altitude_deg", DataType::Float64);
    expect_type("trip_id", DataType::Utf8);
    expect_type("lidar_points", DataType::Int64);
    assert_eq!(schema.fields().len(), 36);
    let batches: Vec<_> = reader.build().unwrap().map(Result::unwrap).collect();
    let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
    assert_eq!(rows, 70);

    let expected = catalogue.query(
        "SELECT l.frame_id, f.time_ns, l.sun_altitude_deg, l.sun_in_fov FROM labels l JOIN frames f USING (frame_id)
         ORDER BY frame_id",
    );
    let batch = &batches[0];
    let ids = batch.column_by_name("frame_id").unwrap().as_primitive::<Int64Type>();
    let times = batch.column_by_name("time_utc").unwrap().as_primitive::<TimestampNanosecondType>();
    let altitude = batch.column_by_name("sun_altitude_deg").unwrap().as_primitive::<Float64Type>();
    let in_fov = batch.column_by_name("sun_in_fov").unwrap().as_boolean();
    for (i, row) in expected.iter().enumerate().take(batch.num_rows()) {
        assert_eq!(Value::Integer(ids.value(i)), row[0]);
        assert_eq!(Value::Integer(times.value(i)), row[1]);
        assert_eq!(Value::Real(altitude.value(i)), row[2]);
        match &row[3] {
            Value::Null => assert!(in_fov.is_null(i)),
            Value::Integer(v) => assert_eq!(in_fov.value(i), *v != 0),
            other => panic!("{other:?}"),
        }
    }
    // Stage columns not computed yet are nulls, not zeros.
    let weather = batch.column_by_name("temperature_c").unwrap();
    assert_eq!(weather.null_count(), batch.num_rows());

    // The same file through DuckDB (PyPI), as an analyst would read it.
    let script = format!(
        "import duckdb\nprint(duckdb.sql(\"SELECT typeof(time_utc), typeof(sun_in_fov), count(*), count(temperature_c), \
         CAST(min(time_utc) AS VARCHAR) FROM '{}' GROUP BY ALL\").fetchall())",
        out.display()
    );
    match std::process::Command::new("python3").args(["-c", &script]).output() {
        Ok(result) if result.status.success() => {
            let text = String::from_utf8_lossy(&result.stdout);
            assert!(text.contains("'TIMESTAMP WITH TIME ZONE'") || text.contains("'TIMESTAMPTZ_NS'"), "{text}");
            assert!(text.contains("'BOOLEAN', 70, 0, '2017-02-14 22:40:00+00'"), "{text}");
        }
        other if std::env::var_os("CI").is_some() => panic!("DuckDB check needs `pip install duckdb`: {other:?}"),
        _ => crate::skips::skip("the DuckDB read-back of the Parquet file: `pip install duckdb` to run it (CI does)"),
    }
}

/// pyarrow (as pandas and Dask read Parquet) sees every column's min and max, the real-valued
/// ones included, so filters prune row groups; and they are the catalogue's.
fn pyarrow_sees_min_and_max_of_every_column(db: Db) {
    let Some(catalogue) = annotated_demo(db) else { return };
    let out = catalogue.dir.path().join("labels.parquet");
    assert_exit(&catalogue.run(&["export", "--out", out.to_str().unwrap()]), 0);
    let script = format!(
        "import json, pyarrow.parquet as pq\n\
         f = pq.ParquetFile('{}')\n\
         out = {{}}\n\
         for g in range(f.metadata.num_row_groups):\n\
         \x20   for i in range(f.metadata.num_columns):\n\
         \x20       c = f.metadata.row_group(g).column(i)\n\
         \x20       s = c.statistics\n\
         \x20       if s.null_count < c.num_values:\n\
         \x20           out[c.path_in_schema] = [c.physical_type, s.has_min_max, str(s.min) if s.has_min_max else None, \
                                             str(s.max) if s.has_min_max else None]\n\
         print(json.dumps(out))",
        out.display()
    );
    let result = match std::process::Command::new("python3").args(["-c", &script]).output() {
        Ok(result) if result.status.success() => result,
        other if std::env::var_os("CI").is_some() => panic!("the pyarrow check needs `pip install pyarrow`: {other:?}"),
        _ => return crate::skips::skip("the pyarrow statistics check: `pip install pyarrow` to run it (CI does)"),
    };
    let columns: serde_json::Value = serde_json::from_slice(&result.stdout).unwrap();
    let columns = columns.as_object().unwrap();
    let doubles: Vec<&String> = columns.iter().filter(|(_, c)| c[0] == "DOUBLE").map(|(name, _)| name).collect();
    assert!(doubles.len() >= 9, "{doubles:?}");
    for (name, column) in columns {
        assert_eq!(column[1], true, "{name}: {column}");
    }
    for name in ["lat", "unix_time", "sun_altitude_deg", "sun_camera_angle_deg"] {
        let row = &catalogue.query(&format!("SELECT min({name}), max({name}) FROM labels"))[0];
        let expected: Vec<f64> = row
            .iter()
            .map(|v| match v {
                Value::Real(x) => *x,
                other => panic!("{name}: {other:?}"),
            })
            .collect();
        let seen: Vec<f64> = (2..4).map(|i| columns[name][i].as_str().unwrap().parse().unwrap()).collect();
        assert_eq!(seen, expected, "{name}");
    }
}

fn csv_with_a_filter_and_chosen_columns(db: Db) {
    let Some(catalogue) = annotated_demo(db) else { return };
    let out = catalogue.dir.path().join("images.csv");
    let output = catalogue.run(&[
        "export",
        "--format",
        "csv",
        "--out",
        out.to_str().unwrap(),
        "--where",
        "kind = 'image' AND trip_id LIKE '2017-06%'",
        "--columns",
        "frame_id,time_utc,sun_in_fov,heading_deg,temperature_c",
    ]);
    assert_exit(&output, 0);
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "frame_id,time_utc,sun_in_fov,heading_deg,temperature_c");
    assert_eq!(lines.len(), 16);
    assert_eq!(lines[1], "1,2017-06-21T10:00:00.000000000Z,true,60,");
}

fn bad_requests_write_nothing(db: Db) {
    let Some(catalogue) = annotated_demo(db) else { return };
    let out = catalogue.dir.path().join("out.csv");
    let path = out.to_str().unwrap();
    let output = catalogue.run(&["export", "--format", "csv", "--out", path, "--columns", "frame_id,sun_angle"]);
    assert_exit(&output, 1);
    assert!(
        stderr(&output).contains("unknown column(s) sun_angle; labels has: frame_id, trip_id"),
        "{}",
        stderr(&output)
    );
    // Refused before the first row: no progress line ("export: 0/0 frames ... stopped").
    assert!(!stderr(&output).contains("export:"), "{}", stderr(&output));
    // A column twice would make a Parquet file pyarrow and pandas cannot read.
    let parquet = catalogue.dir.path().join("out.parquet");
    let output = catalogue.run(&[
        "export",
        "--format",
        "parquet",
        "--out",
        parquet.to_str().unwrap(),
        "--columns",
        "frame_id,temperature_c,frame_id",
    ]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("--columns names frame_id twice"), "{}", stderr(&output));
    assert!(!parquet.exists());
    let output = catalogue.run(&["export", "--format", "csv", "--out", path, "--where", "sun_altitude_deg < < 3"]);
    assert_exit(&output, 1);
    let refused = if catalogue.is_postgres() {
        "invalid --where expression: syntax error at or near \"<\""
    } else {
        "invalid --where expression: near \"<\": syntax error"
    };
    assert!(stderr(&output).contains(refused), "{}", stderr(&output));
    // A second statement cannot sneak in, and the catalogue is read-only anyway.
    let output = catalogue.run(&["export", "--format", "csv", "--out", path, "--where", "1); DROP TABLE frames; --"]);
    assert_exit(&output, 1);
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 70);
    assert!(!out.exists());

    std::fs::write(&out, "keep me").unwrap();
    let output = catalogue.run(&["export", "--format", "csv", "--out", path]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("exists; pass --force to replace it"), "{}", stderr(&output));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep me");
    assert_exit(&catalogue.run(&["export", "--format", "csv", "--out", path, "--force"]), 0);
    assert!(std::fs::read_to_string(&out).unwrap().starts_with("frame_id,trip_id"));
}

fn an_interrupted_export_leaves_no_file(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("big.csv", &synthetic_manifest(300_000, 4));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let out = catalogue.dir.path().join("big.csv.out");
    let child = catalogue
        .command(&["export", "--format", "csv", "--out", out.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let partial = catalogue.dir.path().join(format!(".big.csv.out.partial-{}", child.id()));
    let started = std::time::Instant::now();
    while !partial.exists() {
        assert!(started.elapsed().as_secs() < 30, "export never started writing");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    let output = child.wait_with_output().unwrap();
    if output.status.code() == Some(0) {
        // It finished before the signal arrived: then the file is complete.
        eprintln!("export finished before the interrupt");
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 300_001);
        return;
    }
    assert_exit(&output, 130);
    assert!(stderr(&output).contains("export interrupted; nothing was written under the final name"));
    assert!(!out.exists() && !partial.exists());
}

fn dash_writes_to_standard_output(db: Db) {
    let Some(catalogue) = annotated_demo(db) else { return };
    let args = |format| {
        vec!["export", "--format", format, "--out", "-", "--where", "kind = 'image' AND trip_id LIKE '2017-06%'"]
    };
    let csv = catalogue.run(&args("csv"));
    assert_exit(&csv, 0);
    let text = stdout(&csv);
    assert!(text.starts_with("frame_id,trip_id,"), "{text}");
    assert_eq!(text.lines().count(), 16, "the header and the 15 rows, nothing else: {text}");
    assert!(stderr(&csv).contains("wrote 15 rows to standard output"), "{}", stderr(&csv));
    let parquet = catalogue.run(&args("parquet"));
    assert_exit(&parquet, 0);
    assert!(parquet.stdout.starts_with(b"PAR1") && parquet.stdout.ends_with(b"PAR1"), "{} bytes", parquet.stdout.len());
    // The same rows as a file export gives.
    let file = catalogue.dir.path().join("same.parquet");
    let mut to_file = args("parquet");
    to_file[4] = file.to_str().unwrap();
    assert_exit(&catalogue.run(&to_file), 0);
    assert_eq!(std::fs::read(&file).unwrap().len(), parquet.stdout.len());
    assert!(!catalogue.dir.path().join("-").exists(), "no file named '-'");
}

on_both_catalogues!(
    dash_writes_to_standard_output,
    parquet_has_proper_types_and_the_same_values,
    pyarrow_sees_min_and_max_of_every_column,
    csv_with_a_filter_and_chosen_columns,
    bad_requests_write_nothing,
    an_interrupted_export_leaves_no_file,
);

#[test]
fn the_format_comes_from_the_extension_unless_given() {
    let catalogue = TestCatalogue::new();
    let manifest = catalogue.write("one.csv", "trip_id,sensor,time,lat,lon\nq,cam,2020-01-01T12:00:00Z,40.4,-79.9\n");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let dir = catalogue.dir.path();
    let csv = dir.join("labels.CSV");
    assert_exit(&catalogue.run(&["export", "--out", csv.to_str().unwrap()]), 0);
    assert!(std::fs::read_to_string(&csv).unwrap().starts_with("frame_id,"));
    let parquet = dir.join("labels.parquet");
    assert_exit(&catalogue.run(&["export", "--out", parquet.to_str().unwrap()]), 0);
    assert_eq!(&std::fs::read(&parquet).unwrap()[..4], b"PAR1");
    let unknown = dir.join("labels.out");
    let output = catalogue.run(&["export", "--out", unknown.to_str().unwrap()]);
    assert_exit(&output, 64);
    assert!(stderr(&output).contains("--format parquet or --format csv"), "{}", stderr(&output));
    assert!(!unknown.exists());
    assert_exit(&catalogue.run(&["export", "--out", "-"]), 64);
    assert_exit(&catalogue.run(&["export", "--format", "csv", "--out", unknown.to_str().unwrap()]), 0);
}
