//! The pipeline's vocabulary: what the catalogue and the stages both speak, below them both.
//! It imports neither (nor anything above the pure modules), so that the catalogue can build
//! its schema from the stages' declarations while the stages know nothing of databases.
//!
//! | module | what |
//! |---|---|
//! | [`frame`] | a frame: one sensor reading with its time, place and file |
//! | [`value`] | one SQL value of a stage row, and a value of a row read back |
//! | [`check`] | a table's declared `CHECK` conditions, evaluated on each row where its batch is made |
//! | [`table`] | a stage's declared table: columns, `labels` names, rollup measures, upstream needs |
//! | [`outcome`] | what became of each frame of a batch, and how a batch goes wrong |
//! | [`selection`] | which frames a stage run works on, and a read-only walk over its pending frames |

pub mod check;
pub mod frame;
pub mod outcome;
pub mod selection;
pub mod table;
pub mod value;

pub use check::RowChecks;
pub use frame::{Frame, FrameKind};
pub use outcome::{BatchError, FrameOutcome, Written, catch_frame_panic, frame_panicked, guarded, panic_message};
pub use selection::{PendingFrames, PendingPosition, PendingScan, Selection, StoreError};
pub use table::{
    Aggregate, Column, ColumnRef, Index, Label, LabelType, Measure, Need, RowBuilder, Shown, SqlType, StageTable, Test,
};
pub use value::{Value, ValueRef};
