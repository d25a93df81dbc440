//! drivemeta's integration tests: one binary, shared helpers in `util`.

mod adapters;
mod bench_smoke;
mod catalogue_file;
mod cells;
mod cli;
mod crash;
mod export;
mod fleet;
mod fuzz;
mod image;
mod layers;
mod lidar;
mod lidar_accuracy;
mod lidar_camera;
mod open_meteo;
mod open_meteo_trust;
mod postgres;
mod quality;
mod queries;
mod report;
#[path = "../../src/test_skips.rs"]
mod skips;
mod sun_oracle;
mod util;
mod utm_oracle;
mod weather;
