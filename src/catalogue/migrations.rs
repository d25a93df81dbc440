//! The catalogue's migrations, embedded in the binary: each backend's folder (`migrations/`,
//! `migrations_pg/`) read when drivemeta is compiled (`include_str!`) and made into sqlx's
//! migrations as `sqlx::migrate!` makes them (the version and description from the file's
//! name `<VERSION>_<DESCRIPTION>.sql`, the checksum of its text), so that a catalogue
//! migrated by either opens the same: a unit test compares them with sqlx's own reading of
//! each folder.
//!
//! Not that macro: it is a procedural macro over sqlx's drivers, which cargo then builds a
//! second time for the compiler (the bundled SQLite and the TLS libraries' C code with them),
//! for each build profile.

use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};

/// A migration file: its name, and its text.
pub(super) type File = (&'static str, &'static str);

/// `&[File]` of each named file in `folder` (relative to the repository's root). A file in
/// the folder that is not named fails the test below.
macro_rules! embedded {
    ($folder:literal: $($file:literal),* $(,)?) => {
        &[$(($file, include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/", $folder, "/", $file)))),*]
    };
}
pub(super) use embedded;

/// The migrator of `files`, as `sqlx::migrate!` would make it from their folder.
pub(super) fn migrator(files: &[File]) -> Migrator {
    Migrator::with_migrations(files.iter().map(|&(name, sql)| migration(name, sql)).collect())
}

/// One file's migration: `<VERSION>_<DESCRIPTION>.sql`, read as sqlx reads a folder.
fn migration(name: &str, sql: &'static str) -> Migration {
    let (version, rest) = name.split_once('_').expect("a migration is named <VERSION>_<DESCRIPTION>.sql");
    let version = version.parse().expect("a migration's name starts with its version");
    let migration_type = MigrationType::from_filename(rest);
    let description = rest.trim_end_matches(migration_type.suffix()).replace('_', " ");
    let no_tx = sql.starts_with("-- no-transaction");
    Migration::new(version, description.into(), migration_type, sql.into_sql_str(), no_tx)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    #[test]
    fn the_embedded_migrations_are_sqlxs_own_reading_of_each_folder() {
        let folders: [(&str, &[File]); 2] = [
            ("migrations", crate::catalogue::sqlite::open::MIGRATIONS),
            ("migrations_pg", crate::catalogue::postgres::MIGRATIONS),
        ];
        for (folder, files) in folders {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(folder);
            let by_sqlx = sqlx::migrate::resolve_blocking(&path).unwrap();
            let ours = migrator(files);
            let ours: Vec<&Migration> = ours.iter().collect();
            assert_eq!(ours.len(), by_sqlx.len(), "{folder}: every file is embedded, once");
            for (mine, (theirs, file)) in ours.into_iter().zip(&by_sqlx) {
                let what = format!("{folder}: {}", file.display());
                assert_eq!(mine.version, theirs.version, "{what}");
                assert_eq!(mine.description, theirs.description, "{what}");
                assert_eq!(mine.migration_type, theirs.migration_type, "{what}");
                assert_eq!(mine.sql.as_str(), theirs.sql.as_str(), "{what}");
                assert_eq!(mine.checksum, theirs.checksum, "{what}");
                assert_eq!(mine.no_tx, theirs.no_tx, "{what}");
            }
        }
    }
}
