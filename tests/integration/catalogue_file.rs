//! What the SQLite catalogue file may be before drivemeta writes to it: damaged, reached
//! through hard links, on a read-only mount.

use std::process::Command;
use std::time::{Duration, Instant};

use crate::util::{TestCatalogue, assert_exit, stderr, stdout, synthetic_manifest};

/// A catalogue of 20,000 frames, and a manifest of 2,000 more (other trips).
fn ingested() -> (TestCatalogue, std::path::PathBuf) {
    let catalogue = TestCatalogue::new();
    let manifest = catalogue.write("m.csv", &synthetic_manifest(20_000, 7));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    // In the test's own folder: the tests of this file run at once in one process, and a
    // shared name let one remove the manifest another was ingesting.
    let more = catalogue.write("more.csv", &synthetic_manifest(2_000, 3).replace("trip-", "later-"));
    (catalogue, more)
}

/// Overwrites the cells of the root page of the frames' unique index (after a checkpoint, so
/// that the page is in the file itself, not the WAL): every new frame's insert reads it.
fn damage(catalogue: &TestCatalogue) {
    let connection = catalogue.connection();
    connection.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())).unwrap();
    let root: i64 = connection
        .query_row(
            "SELECT rootpage FROM sqlite_master WHERE type = 'index' AND tbl_name = 'frames' LIMIT 1",
            [],
            |row| row.get(0),
        )
        .unwrap();
    drop(connection);
    let page_size = page_size(catalogue);
    let mut bytes = std::fs::read(&catalogue.path).unwrap();
    // The cells lie at the page's end, whatever its size: all of it after the first 100 bytes.
    let (at, end) = (((root - 1) * page_size + 100) as usize, (root * page_size) as usize);
    bytes[at..end].fill(0xff);
    std::fs::write(&catalogue.path, bytes).unwrap();
}

fn page_size(catalogue: &TestCatalogue) -> i64 {
    catalogue.connection().query_row("PRAGMA page_size", [], |row| row.get(0)).unwrap()
}

/// A new catalogue has 16 KiB pages; one of SQLite's default 4 KiB (every catalogue made
/// before them) keeps its pages and takes new frames and stage rows as before.
#[test]
fn a_new_catalogue_has_16_kib_pages_and_an_older_one_keeps_its_own() {
    let (catalogue, more) = ingested();
    assert_eq!(page_size(&catalogue), 16_384);
    // The catalogue rebuilt with 4 KiB pages, as docs/catalogue.md converts the other way.
    catalogue
        .connection()
        .execute_batch("PRAGMA journal_mode = DELETE; PRAGMA page_size = 4096; VACUUM; PRAGMA journal_mode = WAL;")
        .unwrap();
    assert_eq!(page_size(&catalogue), 4096);
    assert_exit(&catalogue.run(&["ingest", more.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run", "--stages", "sun"]), 0);
    assert_eq!(page_size(&catalogue), 4096);
    let connection = catalogue.connection();
    let count = |sql: &str| -> i64 { connection.query_row(sql, [], |row| row.get(0)).unwrap() };
    assert_eq!((count("SELECT count(*) FROM frames"), count("SELECT count(*) FROM sun")), (22_000, 22_000));
}

#[test]
fn a_damaged_catalogue_is_refused_before_writing_and_failures_do_not_hang() {
    let (catalogue, more) = ingested();
    let whole = catalogue.run(&["catalogue", "check"]);
    assert_exit(&whole, 0);
    assert!(stdout(&whole).contains("whole (integrity_check)"), "{}", stdout(&whole));
    damage(&catalogue);

    // Checked first: refused, nothing written.
    let output = catalogue.run(&["ingest", more.to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("is damaged"), "{}", stderr(&output));
    assert!(stderr(&output).contains(".recover"), "{}", stderr(&output));
    let output = catalogue.run(&["run", "--stages", "sun"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("is damaged"), "{}", stderr(&output));

    // Unchecked (as a catalogue over the size limit would be): SQLite finds the damage when it
    // reads the page; the command fails at once with what to do, instead of waiting 60 s on
    // its own write lock to record the failure.
    let started = Instant::now();
    let output =
        catalogue.command(&["ingest", more.to_str().unwrap()]).env("DRIVEMETA_CHECK_UP_TO_MIB", "0").output().unwrap();
    assert_exit(&output, 1);
    assert!(started.elapsed() < Duration::from_secs(20), "took {:?}", started.elapsed());
    assert!(stderr(&output).contains("damaged"), "{}", stderr(&output));
    assert!(!stderr(&output).contains("locked"), "{}", stderr(&output));

    let check = catalogue.run(&["catalogue", "check"]);
    assert_exit(&check, 1);
    assert!(stdout(&check).contains("damaged; SQLite found:"), "{}", stdout(&check));
    assert!(stdout(&check).lines().count() >= 3, "{}", stdout(&check));
}

#[test]
fn a_catalogue_with_two_names_is_refused() {
    let (catalogue, more) = ingested();
    let other = catalogue.dir.path().join("other.sqlite");
    std::fs::hard_link(&catalogue.path, &other).unwrap();
    for args in [vec!["ingest", more.to_str().unwrap()], vec!["run", "--stages", "sun"]] {
        let output = catalogue.run(&args);
        assert_exit(&output, 1);
        assert!(stderr(&output).contains("has 2 names (hard links)"), "{args:?}: {}", stderr(&output));
    }
    std::fs::remove_file(&other).unwrap();
    assert_exit(&catalogue.run(&["run", "--stages", "sun"]), 0);
}

/// `drivemeta` on the catalogue file at `path` (a place other than a test catalogue's own).
fn drivemeta_on(path: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_drivemeta"))
        .arg("--catalogue")
        .arg(path)
        .args(["--progress", "log"])
        .args(args)
        .env_remove("DRIVEMETA_CATALOGUE")
        .env_remove("DRIVEMETA_CONFIG")
        .output()
        .unwrap()
}

/// A read-only bind mount of the catalogue's folder, unmounted when dropped; `None` where
/// this process may not mount (not root, or no CAP_SYS_ADMIN).
struct ReadOnlyMount(std::path::PathBuf);

impl ReadOnlyMount {
    fn of(folder: &std::path::Path) -> Option<ReadOnlyMount> {
        let target = tempfile::tempdir().unwrap().keep();
        let mount = |args: &[&str]| Command::new("mount").args(args).output().is_ok_and(|o| o.status.success());
        let (from, to) = (folder.to_str().unwrap().to_string(), target.to_str().unwrap().to_string());
        if !mount(&["--bind", &from, &to]) {
            crate::skips::skip("this process cannot mount a read-only folder (it needs root with CAP_SYS_ADMIN)");
            return None;
        }
        let mounted = ReadOnlyMount(target);
        assert!(mount(&["-o", "remount,bind,ro", &to]), "remounting {to} read-only");
        Some(mounted)
    }
}

impl Drop for ReadOnlyMount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).output();
    }
}

#[test]
fn on_a_read_only_mount_status_export_and_report_read_and_writers_say_why_not() {
    let (catalogue, more) = ingested();
    // Cleanly closed: no WAL waits, so the catalogue is opened immutable.
    catalogue.connection().query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())).unwrap();
    let Some(mount) = ReadOnlyMount::of(catalogue.dir.path()) else { return };
    let path = mount.0.join("catalogue.sqlite");
    let on_mount = |args: &[&str]| drivemeta_on(&path, args);
    let status = on_mount(&["status"]);
    assert_exit(&status, 0);
    assert!(stdout(&status).contains("20000 frames in 7 trips"), "{}", stdout(&status));
    let out = tempfile::tempdir().unwrap();
    let csv = out.path().join("labels.csv");
    let export = on_mount(&["export", "--format", "csv", "--out", csv.to_str().unwrap()]);
    assert_exit(&export, 0);
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 20_001);
    let report = out.path().join("report.html");
    assert_exit(&on_mount(&["report", "--out", report.to_str().unwrap()]), 0);
    assert_exit(&on_mount(&["catalogue", "check", "--quick"]), 0);
    for args in [vec!["ingest", more.to_str().unwrap()], vec!["run", "--stages", "sun"]] {
        let output = on_mount(&args);
        assert_exit(&output, 1);
        assert!(stderr(&output).contains("cannot be written here"), "{args:?}: {}", stderr(&output));
    }
    drop(mount);
}

/// A small tmpfs, unmounted when dropped; `None` where this process may not mount.
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(megabytes: u32) -> Option<SmallDisk> {
        let target = tempfile::tempdir().unwrap().keep();
        let size = format!("size={megabytes}m");
        let mounted = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &size, "tmpfs"])
            .arg(&target)
            .output()
            .is_ok_and(|o| o.status.success());
        if !mounted {
            crate::skips::skip("this process cannot mount a small tmpfs (it needs root with CAP_SYS_ADMIN)");
            return None;
        }
        Some(SmallDisk(target))
    }

    /// Fills what room is left with one file.
    fn fill(&self) {
        use std::io::Write;
        let mut file = std::fs::File::create(self.0.join("filler")).unwrap();
        let block = vec![0_u8; 64 * 1024];
        while file.write_all(&block).is_ok() {}
        let _ = file.sync_all();
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).output();
    }
}

/// On a full disk the commands that only read still read: status, export (to another disk)
/// and the report open the catalogue read-only, migrate nothing, and where SQLite's
/// shared-memory file cannot be made, read the file as it is. They used to fail with
/// "database or disk is full" or "disk I/O error".
#[test]
fn on_a_full_disk_status_export_and_report_read() {
    let Some(disk) = SmallDisk::mount(16) else { return };
    let path = disk.0.join("catalogue.sqlite");
    let drivemeta = |args: &[&str]| drivemeta_on(&path, args);
    let elsewhere = tempfile::tempdir().unwrap();
    let manifest = elsewhere.path().join("m.csv");
    std::fs::write(&manifest, synthetic_manifest(3_000, 3)).unwrap();
    assert_exit(&drivemeta(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_exit(&drivemeta(&["run", "--stages", "sun"]), 0);
    disk.fill();
    let status = drivemeta(&["status"]);
    assert_exit(&status, 0);
    assert!(stdout(&status).contains("3000 frames in 3 trips"), "{}", stdout(&status));
    let csv = elsewhere.path().join("labels.csv");
    assert_exit(&drivemeta(&["export", "--format", "csv", "--out", csv.to_str().unwrap()]), 0);
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 3_001);
    let report = elsewhere.path().join("report.html");
    assert_exit(&drivemeta(&["report", "--out", report.to_str().unwrap()]), 0);
    assert!(std::fs::metadata(&report).unwrap().len() > 10_000);
    drop(disk);
}

/// A writing command checks the file unless it is exactly as the last command that found it
/// whole left it: a run after a run does not check again; a write from outside drivemeta
/// (here another SQLite connection) makes the next one check, and damage is still found.
#[test]
fn a_catalogue_is_checked_again_only_once_something_else_wrote_it() {
    let (catalogue, more) = ingested();
    let seal = {
        let mut name = std::fs::canonicalize(&catalogue.path).unwrap().into_os_string();
        name.push(".checked");
        std::path::PathBuf::from(name)
    };
    assert!(seal.exists(), "the ingest found it whole and said so");
    let checked = |output: &std::process::Output| {
        let said = stderr(output);
        match (said.contains("quick_check before writing"), said.contains("not checked again")) {
            (true, false) => true,
            (false, true) => false,
            _ => panic!("{said}"),
        }
    };
    let run = || {
        let output = catalogue.run(&["-v", "run", "--stages", "sun"]);
        assert_exit(&output, 0);
        output
    };
    assert!(!checked(&run()), "as the ingest left it");
    assert!(!checked(&run()), "as the run before left it");

    // Another program writes: the next command checks, and records the file as it leaves it.
    catalogue.connection().execute_batch("CREATE TABLE outside (x); DROP TABLE outside;").unwrap();
    assert!(checked(&run()));
    assert!(!checked(&run()));

    // Damage with the modification time set back to what it was (as `cp -p` of an old copy
    // over the file would leave it): the change time tells, and it is found before writing.
    let sealed: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&seal).unwrap()).unwrap();
    assert!(sealed["wal"].is_null(), "closed: the log folded in ({sealed})");
    damage(&catalogue);
    let mtime_ns = sealed["main"]["mtime_ns"].as_i64().unwrap();
    let back = format!("@{}.{:09}", mtime_ns / 1_000_000_000, mtime_ns % 1_000_000_000);
    let touched = Command::new("touch").args(["-m", "-d", &back]).arg(&catalogue.path).status().unwrap();
    assert!(touched.success());
    let now = std::fs::metadata(&catalogue.path).unwrap();
    use std::os::unix::fs::MetadataExt;
    assert_eq!(now.mtime() * 1_000_000_000 + now.mtime_nsec(), mtime_ns, "only the change time differs");
    let output = catalogue.run(&["-v", "ingest", more.to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(checked(&output) && stderr(&output).contains("is damaged"), "{}", stderr(&output));
}
