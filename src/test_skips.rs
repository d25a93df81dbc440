//! Tests that could not really run, said where a newcomer sees it: libtest counts a test that
//! returns early as passed, so each one that skips records why ([`skip`]), and when the test
//! binary exits the list is printed after libtest's own summary. Compiled into the library's
//! unit tests and (by path) into the integration test binary.

use std::sync::{Mutex, Once};

static SKIPPED: Mutex<Vec<String>> = Mutex::new(Vec::new());
static AT_EXIT: Once = Once::new();

/// Records that the running test (named after its thread, as libtest names them) did not
/// really run, and why.
pub fn skip(reason: impl std::fmt::Display) {
    let test = std::thread::current().name().unwrap_or("a test").to_string();
    let line = format!("{test}: {reason}");
    eprintln!("skipping: {reason}");
    AT_EXIT.call_once(|| {
        // SAFETY: registers a plain `extern "C"` function with no arguments.
        unsafe { libc::atexit(print_skipped) };
    });
    let mut skipped = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    if !skipped.contains(&line) {
        skipped.push(line);
    }
}

extern "C" fn print_skipped() {
    use std::io::Write;
    let skipped = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    if skipped.is_empty() {
        return;
    }
    let mut err = std::io::stderr().lock();
    let _ = writeln!(err, "\n{} test(s) above did not really run (counted as passed), and why:", skipped.len());
    for line in skipped.iter() {
        let _ = writeln!(err, "  SKIPPED {line}");
    }
    let _ = writeln!(err, "(CI installs what they need: see .ci/run and the README's \"Two commands\")\n");
}
