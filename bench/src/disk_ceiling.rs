//! The disk's own ceiling for an ingest run, measured in the same run: how long this filesystem
//! takes to make the bytes the server wrote durable when nothing else is done with them. Durable
//! ingest cannot beat it, so `bench ingest` reports each format's rate as a fraction of it.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Bytes this process has caused to be written to storage so far (Linux `/proc/self/io`
/// `write_bytes`); `None` where the kernel does not say.
pub fn written_bytes() -> Option<u64> {
    let io = std::fs::read_to_string("/proc/self/io").ok()?;
    io.lines()
        .find_map(|l| l.strip_prefix("write_bytes:"))
        .and_then(|v| v.trim().parse().ok())
}

/// Seconds to write `bytes` into a new file under `dir` in `chunks` equal appends, each followed
/// by `fdatasync` (as the log makes each acknowledged batch durable).
pub fn durable_write_seconds(dir: &Path, bytes: u64, chunks: u64) -> std::io::Result<f64> {
    let chunks = chunks.max(1);
    let chunk = usize::try_from(bytes.div_ceil(chunks))
        .unwrap_or(usize::MAX)
        .max(1);
    // Incompressible-looking content, so no layer below can shortcut zeros.
    let buf: Vec<u8> = (0..chunk)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let path = dir.join("disk-ceiling.tmp");
    let mut f = File::create(&path)?;
    let t0 = Instant::now();
    let mut left = bytes;
    while left > 0 {
        let n = usize::try_from(left).unwrap_or(usize::MAX).min(buf.len());
        f.write_all(&buf[..n])?;
        f.sync_data()?;
        left -= n as u64;
    }
    let secs = t0.elapsed().as_secs_f64();
    drop(f);
    std::fs::remove_file(&path)?;
    Ok(secs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_the_bytes_durably_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let before = written_bytes();
        durable_write_seconds(dir.path(), 3 << 20, 3).unwrap();
        if let (Some(b), Some(a)) = (before, written_bytes()) {
            assert!(a >= b + (3 << 20), "{b} -> {a}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn written_bytes_grows_when_this_process_writes_durably() {
        let Some(before) = written_bytes() else {
            eprintln!("skipped: /proc/self/io is not available here");
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let mut f = File::create(dir.path().join("x")).unwrap();
        f.write_all(&vec![7u8; 1 << 20]).unwrap();
        f.sync_all().unwrap();
        let after = written_bytes().unwrap();
        assert!(after >= before + (1 << 20), "{before} -> {after}");
    }
}
