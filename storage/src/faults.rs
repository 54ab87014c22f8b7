//! Fault points: with the `failpoints` feature, a test makes a named step fail as a full disk
//! would (`fail::cfg("wal.append", "return")`); without the feature they compile to nothing.
//!
//! Points: `wal.append` (`return(partial)` writes half the record first), `segment.write`,
//! `atomic.write`, `atomic.rename`, `collection.create`, and the background compaction's steps:
//! `compaction.segment` (sealed, no segment yet), `compaction.manifest` (segment written, not
//! committed), `compaction.log_removal` (committed, the sealed log not yet removed); see
//! `collection/compaction.rs`.

/// Fail the enclosing `io::Result` function with ENOSPC when the named point is armed.
macro_rules! fault {
    ($name:literal) => {
        #[cfg(feature = "failpoints")]
        fail::fail_point!($name, |_| Err(std::io::Error::from_raw_os_error(28)));
    };
}

pub(crate) use fault;
