//! drivemeta annotates every sensor reading of a driving dataset with the conditions it was
//! captured in, and keeps the results in a SQL catalogue.
//!
//! How the modules map to the concepts (docs/architecture.md has the data flow, the contracts and
//! the layers: [`contract`] at the bottom, the catalogue and the stages over it, neither importing
//! the other's insides, the pipeline and the commands on top):
//!
//! | module | concept |
//! |---|---|
//! | [`contract`] | the vocabulary below the catalogue and the stages: frames, values, declared tables, outcomes, selections |
//! | [`commands`] | the CLI: one file per subcommand, exit codes, signals |
//! | [`ingest`] | manifests ([`ingest::manifest`]) and dataset folders ([`ingest::adapters`]) streamed into the catalogue |
//! | [`catalogue`] | the SQLite file or PostgreSQL database behind one interface per stage run ([`catalogue::StageStore`], a module per backend): schema (migrations, then the stages' declared tables and the `labels` view), frames, stage rows, failures, runs, leases, the shared weather cache, status, copy, read-only streaming for export and report; all SQL |
//! | [`pipeline`] | the configured pipeline: which stages a run runs, each built with the services it needs from the catalogue |
//! | [`runner`] | claiming pending frames, bounded concurrency, retries, progress, cancellation |
//! | [`retry`] | exponential backoff with jitter (runner and HTTP providers) |
//! | [`stage`] | the [`stage::Stage`] trait, [`stage::TABLES`] (the one list of stages, by their declared tables), one module per stage |
//! | [`solar`] | pure solar geometry: SPA, refraction, camera angles |
//! | [`projection`] | pure UTM <-> WGS84 (Krüger series) |
//! | [`timescale`] | UTC nanoseconds, RFC 3339, GPS time, TT/UT1 |
//! | [`weather`] | weather parsers (Open-Meteo, ISD, Dark Sky), UV estimate, hourly attachment |
//! | [`model`] | model cards, the ONNX Runtime, checked models with session pools |
//! | [`vision`] | pure image work: decoding, model inputs, per-class pixel shares |
//! | [`lidar`] | LiDAR sweeps: readers, range images, calibration and 3D boxes |
//! | [`npz`] | numpy .npy/.npz arrays (Pit30M's indexes and LiDAR sweeps) |
//! | [`limits`] | what an untrusted file may make drivemeta read or allocate; reading frame files |
//! | [`export`] | labels to Parquet / CSV, streamed and atomic |
//! | [`report`] | the HTML report of SVG pictures |
//! | [`config`] | the TOML configuration file |
//! | [`json`] | JSON values with numbers as Rust prints them (recorded stage parameters, model cards) |
//! | [`progress`] | progress bars or periodic log lines |

pub mod catalogue;
pub mod commands;
pub mod config;
pub mod contract;
pub mod export;
pub mod ingest;
pub mod json;
pub mod lidar;
pub mod limits;
pub mod model;
pub mod npz;
pub mod pipeline;
pub mod progress;
pub mod projection;
pub mod report;
pub mod retry;
pub mod runner;
pub mod setting;
pub mod solar;
pub mod stage;
pub mod timescale;
pub mod vision;
pub mod weather;

#[cfg(test)]
pub(crate) mod test_skips;
