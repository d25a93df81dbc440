//! What a stage makes of each frame of a batch ([`FrameOutcome`]), what a batch's write
//! recorded ([`Written`]), and how a whole batch goes wrong ([`BatchError`]); a panic on one
//! frame's file becomes that frame's failure ([`guarded`]).

use super::Frame;
use super::Value;

/// What became of one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameOutcome {
    /// The row, values in the order of its [`super::StageTable`]'s `columns`.
    Done { frame_id: i64, values: Vec<Value> },
    /// The frame could not be annotated; `retryable` says whether trying again can help
    /// (a timeout can; a corrupt file cannot).
    Failed { frame_id: i64, error: String, retryable: bool },
    /// Its inputs are not final yet (a weather archive's latest days): no row, and a
    /// retryable failure row with the reason that does not count as an attempt, so every
    /// later run tries again until they are.
    Waiting { frame_id: i64, reason: String },
}

impl FrameOutcome {
    pub fn frame_id(&self) -> i64 {
        match self {
            FrameOutcome::Done { frame_id, .. }
            | FrameOutcome::Failed { frame_id, .. }
            | FrameOutcome::Waiting { frame_id, .. } => *frame_id,
        }
    }
}

/// What a caught panic said (`panic!`'s text), for the failure it becomes.
pub fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}

/// Runs one frame's work, turning a panic (a reader's bug on a hostile file) into that
/// frame's permanent failure naming its file, so that the batch's other frames keep theirs.
pub fn guarded(frame: &Frame, work: impl FnOnce() -> FrameOutcome) -> FrameOutcome {
    catch_frame_panic(frame, work).unwrap_or_else(|failed| failed)
}

/// `work`'s result, or the failure of `frame` when it panics.
pub fn catch_frame_panic<R>(frame: &Frame, work: impl FnOnce() -> R) -> Result<R, FrameOutcome> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(work))
        .map_err(|panic| frame_panicked(frame, &panic_message(panic.as_ref())))
}

/// The failure of a frame whose work panicked with `message`.
pub fn frame_panicked(frame: &Frame, message: &str) -> FrameOutcome {
    FrameOutcome::Failed {
        frame_id: frame.frame_id,
        error: format!(
            "{}: drivemeta failed on this file ({message}); please report it with the file",
            frame.path.as_deref().unwrap_or("(no file)")
        ),
        retryable: false,
    }
}

/// What one write of outcomes recorded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Written {
    pub done: u64,
    pub failed: u64,
    /// Of `failed`, those a later run tries again (retryable; `status` counts them as pending
    /// until they run out of attempts).
    pub retryable: u64,
    pub waiting: u64,
}

/// A whole batch went wrong; the runner decides what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// Transient (network, overload): retried with backoff, then its frames recorded as
    /// retryable failures.
    #[error("{0}")]
    Retry(String),
    /// The stage cannot go on in this run (a daily API quota): it stops cleanly, its
    /// frames stay pending for the next run.
    #[error("{0}")]
    Stop(String),
    /// Every frame of the batch fails with this reason.
    #[error("{0}")]
    Fail(String),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::FrameKind;
    use crate::timescale::UtcNanos;

    #[test]
    fn a_panic_fails_its_own_frame_naming_the_file() {
        let frame = Frame {
            frame_id: 7,
            trip_pk: 1,
            trip_id: "t".into(),
            sensor: "velo".into(),
            kind: FrameKind::Lidar,
            time: UtcNanos(0),
            lat: None,
            lon: None,
            alt_m: None,
            heading_deg: None,
            path: Some("/data/x.pcd".into()),
            upstream: Vec::new(),
        };
        let outcome = guarded(&frame, || panic!("chunk size must be non-zero"));
        assert_eq!(
            outcome,
            FrameOutcome::Failed {
                frame_id: 7,
                error: "/data/x.pcd: drivemeta failed on this file (chunk size must be non-zero); please report it with the file"
                    .into(),
                retryable: false
            }
        );
        let done = FrameOutcome::Done { frame_id: 7, values: vec![] };
        assert_eq!(guarded(&frame, || done.clone()), done);
    }
}
