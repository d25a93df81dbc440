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

/// The skipped tests, each once with its reasons (a test may skip for several, or for one
/// several times), in the order they first skipped.
fn by_test(lines: &[String]) -> Vec<(String, Vec<String>)> {
    let mut tests: Vec<(String, Vec<String>)> = Vec::new();
    for line in lines {
        let (test, reason) = line.split_once(": ").unwrap_or((line.as_str(), ""));
        match tests.iter_mut().find(|(name, _)| name == test) {
            Some((_, reasons)) if !reasons.iter().any(|r| r == reason) => reasons.push(reason.to_string()),
            Some(_) => {}
            None => tests.push((test.to_string(), vec![reason.to_string()])),
        }
    }
    tests
}

extern "C" fn print_skipped() {
    use std::io::Write;
    let skipped = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    if skipped.is_empty() {
        return;
    }
    let tests = by_test(&skipped);
    let mut err = std::io::stderr().lock();
    let _ = writeln!(err, "\n{} test(s) above did not really run (counted as passed), and why:", tests.len());
    for (test, reasons) in &tests {
        let _ = writeln!(err, "  SKIPPED {test}: {}", reasons.join("; "));
    }
    let _ = writeln!(
        err,
        "(what they need: tests/requirements.txt from PyPI, tests/debian-packages.txt from Debian, which .ci/run \
         installs; see the README's \"Two commands\")\n"
    );
}

#[cfg(test)]
mod tests {
    use super::by_test;

    #[test]
    fn each_skipped_test_is_counted_once_with_its_reasons() {
        let lines: Vec<String> =
            ["a: no duckdb", "b: no chromium", "a: no polars", "a: no duckdb"].iter().map(|l| l.to_string()).collect();
        let tests = by_test(&lines);
        assert_eq!(tests.len(), 2);
        assert_eq!(tests[0], ("a".to_string(), vec!["no duckdb".to_string(), "no polars".to_string()]));
        assert_eq!(tests[1].0, "b");
    }
}
