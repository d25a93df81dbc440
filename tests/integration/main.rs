//! drivemeta's integration tests: one binary, shared helpers in `util`.

mod cli;
mod sun_oracle;
mod util;
