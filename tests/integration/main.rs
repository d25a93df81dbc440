//! drivemeta's integration tests: one binary, shared helpers in `util`.

mod sun_oracle;
