//! Limits on what an untrusted file may make drivemeta read or allocate, checked from what
//! the file says about itself (its size, a header's point count or image dimensions) before
//! the memory is taken. A file past a limit, or a path that is not a regular file (a
//! directory, a FIFO that would block the run, a device such as `/dev/zero` that never
//! ends), fails its own frame for good with the reason; the run goes on.
//!
//! The defaults fit every real camera and LiDAR with room to spare (a 100 MP image, a
//! 10-million-point sweep) and keep a worker's memory to a few hundred MiB whatever a file
//! claims. `[limits]` in the configuration file changes them.

use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InputLimits {
    /// Bytes of one frame file (an image, a sweep).
    pub max_file_bytes: u64,
    /// Bytes a compressed sweep (`.npz.lz4`, `.npz`) may expand to.
    pub max_decompressed_bytes: u64,
    /// Points of one sweep.
    pub max_points: u64,
    /// Pixels (width x height) of one image.
    pub max_pixels: u64,
}

impl Default for InputLimits {
    fn default() -> Self {
        InputLimits {
            max_file_bytes: 512 << 20,
            // 10 million points of x, y, z and intensity as float32 are 160 MB.
            max_decompressed_bytes: 256 << 20,
            max_points: 10_000_000,
            max_pixels: 100_000_000,
        }
    }
}

impl InputLimits {
    pub fn validate(&self) -> anyhow::Result<()> {
        for (name, value) in [
            ("max_file_bytes", self.max_file_bytes),
            ("max_decompressed_bytes", self.max_decompressed_bytes),
            ("max_points", self.max_points),
            ("max_pixels", self.max_pixels),
        ] {
            anyhow::ensure!(value > 0, "limits.{name} must be at least 1");
        }
        Ok(())
    }
}

/// Why a file was not read: `retryable` when a later run may find it (missing, unreadable),
/// not when the path is no regular file or the file is over a limit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct FileError {
    pub message: String,
    pub retryable: bool,
}

/// Reads a whole regular file of at most `max_bytes` bytes (`limits.max_file_bytes`).
/// Never blocks on a FIFO and never reads more than `max_bytes + 1` bytes, whatever the
/// file's size says (a file growing meanwhile, `/proc`).
pub fn read_regular_file(path: &Path, max_bytes: u64) -> Result<Vec<u8>, FileError> {
    let name = path.display();
    let retryable = |message: String| FileError { message, retryable: true };
    let refused = |message: String| FileError { message, retryable: false };
    let metadata = std::fs::metadata(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => retryable(format!("{name}: file not found")),
        _ => retryable(format!("{name}: cannot read: {e}")),
    })?;
    if metadata.is_dir() {
        return Err(refused(format!("{name}: is a directory, not a file")));
    }
    if !metadata.is_file() {
        return Err(refused(format!("{name}: is not a regular file (a FIFO, socket or device)")));
    }
    if metadata.len() > max_bytes {
        return Err(refused(format!(
            "{name}: {} bytes is over the limit of {max_bytes} (limits.max_file_bytes)",
            metadata.len()
        )));
    }
    // O_NONBLOCK: should the path become a FIFO after the check, opening it does not wait.
    let file = {
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path)
    }
    .map_err(|e| retryable(format!("{name}: cannot read: {e}")))?;
    let mut bytes = Vec::with_capacity(metadata.len() as usize);
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| retryable(format!("{name}: cannot read: {e}")))?;
    if bytes.len() as u64 > max_bytes {
        return Err(refused(format!("{name}: longer than the limit of {max_bytes} bytes (limits.max_file_bytes)")));
    }
    Ok(bytes)
}

/// Why [`read_to_end_capped`] stopped: callers tell a hostile size (permanent, named as
/// such) from a damaged stream by the variant, not by the message.
#[derive(Debug, thiserror::Error)]
pub enum CappedReadError {
    #[error(
        "{what} expands past the limit of {max_bytes} bytes (limits.max_decompressed_bytes); a damaged or hostile file"
    )]
    OverLimit { what: String, max_bytes: u64 },
    #[error("{what}: {source}")]
    Read { what: String, source: std::io::Error },
}

/// Reads `reader` to its end, refusing to go past `max_bytes` (a decompression bomb). The
/// buffer grows by a quarter at a time, not by doubling, so that memory stays near what was
/// read (a doubling `Vec` would hold up to twice `max_bytes` just before refusing).
pub fn read_to_end_capped(mut reader: impl Read, max_bytes: u64, what: &str) -> Result<Vec<u8>, CappedReadError> {
    let max = usize::try_from(max_bytes).unwrap_or(usize::MAX);
    let mut out: Vec<u8> = Vec::new();
    let mut chunk = vec![0_u8; 64 << 10];
    loop {
        let n = match reader.read(&mut chunk) {
            Ok(0) => return Ok(out),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(source) => return Err(CappedReadError::Read { what: what.to_string(), source }),
        };
        if out.len().saturating_add(n) > max {
            return Err(CappedReadError::OverLimit { what: what.to_string(), max_bytes });
        }
        if out.capacity() - out.len() < n {
            out.reserve_exact((out.len() / 4).max(1 << 20).min(max - out.len()).max(n));
        }
        out.extend_from_slice(&chunk[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regular_files_within_the_limit_only() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a.bin");
        std::fs::write(&file, [7_u8; 100]).unwrap();
        assert_eq!(read_regular_file(&file, 100).unwrap().len(), 100);
        let over = read_regular_file(&file, 99).unwrap_err();
        assert!(!over.retryable && over.message.contains("100 bytes is over the limit of 99"), "{over:?}");
        let missing = read_regular_file(&dir.path().join("none"), 100).unwrap_err();
        assert!(missing.retryable && missing.message.contains("file not found"), "{missing:?}");
        let directory = read_regular_file(dir.path(), 100).unwrap_err();
        assert!(!directory.retryable && directory.message.contains("is a directory"), "{directory:?}");
        // A device that never ends, and a FIFO with no writer: refused at once.
        let zero = read_regular_file(Path::new("/dev/zero"), 100).unwrap_err();
        assert!(!zero.retryable && zero.message.contains("not a regular file"), "{zero:?}");
        let fifo = dir.path().join("fifo");
        let c_path = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c_path.as_ptr(), 0o600) }, 0);
        let fifo = read_regular_file(&fifo, 100).unwrap_err();
        assert!(!fifo.retryable && fifo.message.contains("not a regular file"), "{fifo:?}");
    }

    #[test]
    fn decompression_stops_at_the_limit() {
        assert_eq!(read_to_end_capped(&[1_u8; 10][..], 10, "x").unwrap().len(), 10);
        let refused = read_to_end_capped(std::io::repeat(0).take(1 << 30), 1000, "the LZ4 frame").unwrap_err();
        assert!(matches!(refused, CappedReadError::OverLimit { max_bytes: 1000, .. }), "{refused:?}");
        assert!(refused.to_string().contains("the LZ4 frame expands past the limit of 1000 bytes"), "{refused}");
    }
}
