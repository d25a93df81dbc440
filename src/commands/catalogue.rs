//! `drivemeta catalogue copy SRC DST`: move a catalogue between SQLite and PostgreSQL;
//! `drivemeta catalogue check`: whether a SQLite catalogue's pages and indexes are whole;
//! `drivemeta catalogue cells`: recompute `label_cells`;
//! `drivemeta catalogue migrate`: upgrade a catalogue to this binary's schema.

use super::{Cli, exit};
use crate::catalogue::{Catalogue, Location};

#[derive(Debug, clap::Args)]
pub struct CatalogueArgs {
    #[command(subcommand)]
    pub command: CatalogueCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum CatalogueCommand {
    /// Copy every table of a catalogue into a new, empty one: a SQLite file into PostgreSQL
    /// (postgres://user@host/db) to share it among workers, or back into a SQLite file to
    /// export or report from it. Keys and results are kept as they are.
    Copy {
        /// The catalogue to copy: a SQLite file or a postgres:// URL.
        #[arg(value_parser = super::location_parser())]
        source: Location,
        /// The new catalogue: a SQLite file that does not exist yet, or an empty PostgreSQL database.
        #[arg(value_parser = super::location_parser())]
        destination: Location,
    },
    /// Check that every page and index of the (SQLite) catalogue is whole: SQLite's
    /// integrity_check, which reads the whole file (about 1.5 s per million frames when it is
    /// cached, more from disk). Exits 0 when whole, 1 with the problems found. Writing commands
    /// check a catalogue of up to 256 MiB themselves before they start.
    Check {
        /// SQLite's quick_check: pages and records, without matching indexes to tables.
        #[arg(long)]
        quick: bool,
    },
    /// Upgrade the catalogue to this drivemeta's schema (its migrations and the stages'
    /// declared columns). The commands that write (ingest, run) do it themselves; those that
    /// only read (status, export, report, the listings) never do, and refuse an older catalogue.
    Migrate,
    /// Recompute the label_cells rollup (counts and sums per trip, UTC hour and kind that the
    /// aggregate recipes read) for the trips whose frames changed: what every command that
    /// writes does before it ends, here for a catalogue whose last writer was killed. Queries
    /// are exact either way; this makes them fast again.
    Cells {
        /// Recompute every trip: after rows were inserted into a SQLite catalogue's tables by
        /// hand, which no trigger sees (updates and deletions are seen).
        #[arg(long)]
        all: bool,
    },
}

pub async fn execute(cli: &Cli, args: &CatalogueArgs) -> anyhow::Result<u8> {
    match &args.command {
        CatalogueCommand::Cells { all } => {
            let catalogue = Catalogue::open(&cli.catalogue).await?;
            if *all {
                catalogue.mark_all_cells_stale().await?;
            }
            let trips = catalogue.refresh_cells().await?;
            catalogue.close().await;
            say!("label_cells: recomputed the cells of {trips} trips");
            Ok(exit::OK)
        }
        CatalogueCommand::Migrate => {
            let catalogue = Catalogue::open_existing(&cli.catalogue).await?;
            let version = catalogue.schema_version().await?;
            catalogue.close().await;
            say!("{}: schema version {version}, up to date", cli.catalogue);
            Ok(exit::OK)
        }
        CatalogueCommand::Check { quick } => {
            let catalogue = Catalogue::open_for_checking(&cli.catalogue).await?;
            let problems = catalogue.check(*quick, 100).await?;
            catalogue.close().await;
            if problems == ["ok"] {
                // The next writing command need not check it again while it stays so.
                catalogue.record_found_whole();
                say!("{}: whole ({})", cli.catalogue, if *quick { "quick_check" } else { "integrity_check" });
                return Ok(exit::OK);
            }
            say!("{}: damaged; SQLite found:", cli.catalogue);
            for problem in &problems {
                say!("  {problem}");
            }
            say!(
                "Restore it from a backup, or salvage what SQLite can still read: sqlite3 {} .recover | sqlite3 NEW.sqlite",
                cli.catalogue
            );
            Ok(exit::ERROR)
        }
        CatalogueCommand::Copy { source, destination } => {
            let exists = |location: &Location| location.sqlite_file().is_some_and(|file| file.exists());
            anyhow::ensure!(source.is_postgres() || exists(source), "no catalogue at {source}");
            anyhow::ensure!(
                !exists(destination),
                "{destination} exists; copy into a new file (or an empty PostgreSQL database)"
            );
            let from = Catalogue::open(source).await?;
            let to = Catalogue::open(destination).await?;
            let mut last_table = String::new();
            let counts = from
                .copy_into(&to, |table, rows| {
                    if table != last_table || rows % 200_000 == 0 {
                        tracing::info!(table, rows, "copying");
                        last_table = table.to_string();
                    }
                })
                .await?;
            let total: u64 = counts.iter().map(|(_, n)| n).sum();
            for (table, rows) in counts.iter().filter(|(_, n)| *n > 0) {
                say!("{table}: {rows} rows");
            }
            say!("copied {total} rows from {} to {}", from.location(), to.location());
            from.close().await;
            to.close().await;
            Ok(exit::OK)
        }
    }
}
