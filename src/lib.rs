pub mod solar;
pub mod timescale;
