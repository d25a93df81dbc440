//! Printing a command's output without panicking when nobody reads it any more.
//!
//! `println!` panics (exit 101) when standard output is a pipe whose reader has gone:
//! `drivemeta status | head -1`, `... | true`. Unix tools stop writing and end quietly; so do
//! these: after the first broken pipe nothing more is printed and the command ends with its
//! own exit code (a run's summary still decides it). Any other write error (a full disk under
//! `> status.txt`) is kept and turns the exit code into an error at the end, with its reason.

use std::io::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once standard output cannot be written to: nothing more is tried.
static CLOSED: AtomicBool = AtomicBool::new(false);
/// The first write error other than a broken pipe.
static FAILED: Mutex<Option<String>> = Mutex::new(None);

/// Prints a line to standard output, as `println!`, for the [`say!`] macro.
pub fn line(args: std::fmt::Arguments<'_>) {
    if CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    let written = out.write_fmt(args).and_then(|()| out.write_all(b"\n")).and_then(|()| out.flush());
    if let Err(error) = written {
        note_failure(&error);
    }
}

/// Records a failed write to standard output: a broken pipe ends the output quietly; any
/// other error is reported at the end.
fn note_failure(error: &std::io::Error) {
    CLOSED.store(true, Ordering::Relaxed);
    if error.kind() != std::io::ErrorKind::BrokenPipe {
        FAILED.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(|| error.to_string());
    }
}

/// The first write error other than a broken pipe, if any.
pub fn failure() -> Option<String> {
    FAILED.lock().unwrap_or_else(|e| e.into_inner()).clone()
}
