//! Torn, truncated and bit-flipped files are rejected with an error naming file and section.

mod common;
use common::*;
use safeauto_index::{Index, IndexError, IndexParams};
use std::path::Path;

fn built(dir: &Path) -> (std::path::PathBuf, Vec<u8>) {
    let p = dir.join("c.sai");
    build_small(&p, &data(500, 3), &IndexParams::default());
    let bytes = std::fs::read(&p).unwrap();
    (p, bytes)
}

fn section_range(idx: &Index, name: &str, bytes_len: usize) -> (usize, usize) {
    // Sections are laid out in table order; find this one's offset by its length and order.
    let sizes = idx.section_bytes();
    let mut at = 0usize;
    let table_end = 24 + 32 * sizes.len();
    at += table_end.div_ceil(64) * 64;
    for (n, len) in sizes {
        if n == name {
            return (at, at + len as usize);
        }
        at = (at + len as usize).div_ceil(64) * 64;
    }
    panic!("no section {name} in {bytes_len} bytes");
}

#[test]
fn truncated_file_names_file_and_section() {
    let dir = tempfile::tempdir().unwrap();
    let (p, bytes) = built(dir.path());
    for cut in [bytes.len() - 1, bytes.len() / 2, 30, 10] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        match Index::open(&p).unwrap_err() {
            IndexError::Truncated { path, section, .. } => {
                assert_eq!(path, p);
                assert!(!section.is_empty());
            }
            e => panic!("cut at {cut}: unexpected {e}"),
        }
    }
    std::fs::write(&p, b"").unwrap();
    assert!(matches!(
        Index::open(&p).unwrap_err(),
        IndexError::BadMagic { .. } | IndexError::Truncated { .. }
    ));
}

#[test]
fn bad_magic_version_and_table() {
    let dir = tempfile::tempdir().unwrap();
    let (p, bytes) = built(dir.path());
    let mut b = bytes.clone();
    b[0] = b'X';
    std::fs::write(&p, &b).unwrap();
    assert!(matches!(
        Index::open(&p).unwrap_err(),
        IndexError::BadMagic { .. }
    ));
    // Format 1 (level 0 as CSR) is refused by number, not misread.
    let mut b = bytes.clone();
    b[8] = 1;
    std::fs::write(&p, &b).unwrap();
    assert!(matches!(
        Index::open(&p).unwrap_err(),
        IndexError::UnsupportedVersion {
            found: 1,
            supported: 2,
            ..
        }
    ));
    let mut b = bytes.clone();
    b[8] = 99;
    std::fs::write(&p, &b).unwrap();
    assert!(matches!(
        Index::open(&p).unwrap_err(),
        IndexError::UnsupportedVersion { found: 99, .. }
    ));
    let mut b = bytes.clone();
    b[40] ^= 1; // inside the section table
    std::fs::write(&p, &b).unwrap();
    assert!(matches!(
        Index::open(&p).unwrap_err(),
        IndexError::Checksum {
            section: "section_table",
            ..
        }
    ));
}

#[test]
fn flipped_bits_are_caught_by_open_or_verify_naming_the_section() {
    let dir = tempfile::tempdir().unwrap();
    let (p, bytes) = built(dir.path());
    let idx = Index::open(&p).unwrap();
    let names: Vec<String> = idx.section_bytes().into_iter().map(|(n, _)| n).collect();
    for name in names {
        let (a, e) = section_range(&idx, &name, bytes.len());
        if a == e {
            continue;
        }
        let mut b = bytes.clone();
        b[(a + e) / 2] ^= 0x10;
        let p2 = dir.path().join(format!("{name}.sai"));
        std::fs::write(&p2, &b).unwrap();
        let err = match Index::open(&p2) {
            Err(e) => e,
            Ok(opened) => {
                // Opened (O(1) checks passed): searching must not panic, verify must fail.
                let q = opened
                    .vector(0)
                    .map(|v| v.to_vec())
                    .unwrap_or_else(|| vec![0.0; DIM]);
                let _ = opened.search(&q, 10, 32, None);
                opened.verify().unwrap_err()
            }
        };
        match err {
            IndexError::Checksum { path, section, .. }
            | IndexError::Corrupt { path, section, .. } => {
                assert_eq!(path, p2);
                assert_eq!(section, name, "flip in {name} blamed on {section}");
            }
            e => panic!("flip in {name}: unexpected {e}"),
        }
    }
    // The pristine file verifies.
    std::fs::write(&p, &bytes).unwrap();
    Index::open_verified(&p).unwrap();
}
