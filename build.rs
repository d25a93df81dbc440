//! Rebuilds when a migration is added or changed: `sqlx::migrate!` embeds `migrations/` and
//! `migrations_pg/` at
//! compile time, and without this a new migration file would not trigger a rebuild.

fn main() {
    println!("cargo:rerun-if-changed=migrations");
    println!("cargo:rerun-if-changed=migrations_pg");
}
