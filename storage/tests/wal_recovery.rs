//! Log recovery never guesses: a torn tail (an append cut short) is cut; damage anywhere else,
//! in any header field or in the body of the first, a middle or the last record, keeps the
//! collection closed with an error naming the file, the offset and the intact records around it,
//! and leaves the file byte for byte as it was.

mod common;

use std::fs;

use common::{expected, log_path, make, rows};
use safeauto_storage::wal::{self, Format, HEADER, MAGIC};
use safeauto_storage::{Store, StoreError};

const BATCHES: usize = 10;
const PER: usize = 5;

/// The header fields of a version-2 record and the offset of one byte inside each.
const FIELDS: [(&str, usize); 6] = [
    ("magic", 1),
    ("length", 5),
    ("lsn", 9),
    ("crc", 17),
    ("header crc", 21),
    ("body", HEADER + 7),
];

#[test]
fn damage_in_every_field_of_the_first_a_middle_and_the_last_record_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, PER);
    let log = log_path(&coll);
    let pristine = fs::read(&log).unwrap();
    let s = wal::scan(&pristine, 0);
    assert_eq!(s.format, Format::V2);
    assert_eq!(s.records.len(), BATCHES);
    assert!(s.damage.is_empty() && s.torn.is_none());
    for pos in [0, BATCHES / 2, BATCHES - 1] {
        let rec = s.records[pos];
        for (field, at) in FIELDS {
            let mut bytes = pristine.clone();
            bytes[rec.offset as usize + at] ^= 0x10;
            fs::write(&log, &bytes).unwrap();
            match Store::open(&coll) {
                Err(StoreError::WalCorrupt {
                    path,
                    offset,
                    damaged_bytes,
                    intact_before,
                    intact_after,
                    ..
                }) => {
                    let what = format!("record {pos}, {field}");
                    assert_eq!(path, log, "{what}");
                    assert_eq!(offset, rec.offset, "{what}");
                    assert_eq!(damaged_bytes, rec.len, "{what}");
                    assert_eq!(intact_before, pos, "{what}");
                    assert_eq!(intact_after, BATCHES - 1 - pos, "{what}");
                }
                Err(e) => panic!("record {pos}, {field}: wrong error {e}"),
                Ok(_) => panic!("record {pos}, {field}: a damaged log opened"),
            }
            assert_eq!(
                fs::read(&log).unwrap(),
                bytes,
                "record {pos}, {field}: file changed"
            );
        }
    }
    fs::write(&log, &pristine).unwrap();
    let c = Store::open(&coll).unwrap();
    assert_eq!(rows(&c), expected(BATCHES, PER, &[]));
}

#[test]
fn a_length_that_points_past_the_end_cannot_swallow_the_records_behind_it() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, PER);
    let log = log_path(&coll);
    let mut bytes = fs::read(&log).unwrap();
    let rec = wal::scan(&bytes, 0).records[3];
    bytes[rec.offset as usize + 4..rec.offset as usize + 8]
        .copy_from_slice(&(1u32 << 29).to_le_bytes());
    fs::write(&log, &bytes).unwrap();
    match Store::open(&coll) {
        Err(StoreError::WalCorrupt { intact_after, .. }) => assert_eq!(intact_after, 6),
        other => panic!("expected corruption, got {:?}", other.err()),
    }
    assert_eq!(fs::read(&log).unwrap().len(), bytes.len());
}

#[test]
fn torn_tails_are_cut_and_the_log_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, PER);
    let log = log_path(&coll);
    let pristine = fs::read(&log).unwrap();
    let last = wal::scan(&pristine, 0).records[BATCHES - 1];
    // Every prefix of the last record: a crash at any byte of its append.
    // Every byte of the header, then a stride through the body (each open fsyncs).
    for cut in (1..last.len).filter(|c| *c <= HEADER as u64 + 8 || c % 29 == 0) {
        fs::write(&log, &pristine[..(last.offset + cut) as usize]).unwrap();
        let c = Store::open(&coll).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        assert_eq!(c.read().len(), (BATCHES - 1) * PER, "cut at {cut}");
        drop(c);
        assert_eq!(
            fs::metadata(&log).unwrap().len(),
            last.offset,
            "cut at {cut}"
        );
    }
    // Zeros after the last record (a file extended without its data by a power loss).
    let mut zeros = pristine.clone();
    zeros.extend(std::iter::repeat_n(0u8, 4096));
    fs::write(&log, &zeros).unwrap();
    let c = Store::open(&coll).unwrap();
    assert_eq!(rows(&c), expected(BATCHES, PER, &[]));
    // Writes after a cut tail follow the last intact record and survive a reopen.
    c.upsert(common::batch(99, 2)).unwrap();
    drop(c);
    let c = Store::open(&coll).unwrap();
    assert_eq!(c.read().len(), BATCHES * PER + 2);
    assert!(wal::scan(&fs::read(&log).unwrap(), 0).torn.is_none());
}

#[test]
fn bytes_after_the_last_record_that_no_append_writes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 3, PER);
    let log = log_path(&coll);
    let pristine = fs::read(&log).unwrap();
    // A short tail that does not begin like a record header, and a full garbage header.
    for tail in [&b"junk"[..], &[0xAB; 40][..]] {
        let mut bytes = pristine.clone();
        bytes.extend_from_slice(tail);
        fs::write(&log, &bytes).unwrap();
        match Store::open(&coll) {
            Err(StoreError::WalCorrupt {
                offset,
                intact_before,
                intact_after,
                ..
            }) => {
                assert_eq!(offset, pristine.len() as u64);
                assert_eq!((intact_before, intact_after), (3, 0));
            }
            other => panic!("tail {tail:?}: expected corruption, got {:?}", other.err()),
        }
    }
    // A tail that is the start of a record header is a torn append.
    let mut bytes = pristine.clone();
    bytes.extend_from_slice(&MAGIC[..3]);
    fs::write(&log, &bytes).unwrap();
    assert_eq!(Store::open(&coll).unwrap().read().len(), 3 * PER);
}

/// A log as the store wrote it before record format 2, from the records of a version-2 log.
fn as_v1(v2: &[u8]) -> Vec<u8> {
    let s = wal::scan(v2, 0);
    s.records
        .iter()
        .flat_map(|r| wal::frame_v1(r.lsn, r.body(v2)))
        .collect()
}

#[test]
fn a_version_1_log_opens_and_is_rewritten_as_version_2() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, PER);
    let log = log_path(&coll);
    let v1 = as_v1(&fs::read(&log).unwrap());
    assert_eq!(wal::scan(&v1, 0).format, Format::V1);
    assert_eq!(wal::scan(&v1, 0).records.len(), BATCHES);
    // A torn version-1 tail is still cut.
    let mut torn = v1.clone();
    torn.extend_from_slice(&wal::frame_v1(11, b"partial body")[..20]);
    fs::write(&log, &torn).unwrap();
    let c = Store::open(&coll).unwrap();
    assert_eq!(rows(&c), expected(BATCHES, PER, &[]));
    c.upsert(common::batch(50, 1)).unwrap();
    drop(c);
    let now = fs::read(&log).unwrap();
    assert_eq!(now[..4], MAGIC);
    let s = wal::scan(&now, 0);
    assert_eq!((s.format, s.records.len()), (Format::V2, BATCHES + 1));
    assert_eq!(Store::open(&coll).unwrap().read().len(), BATCHES * PER + 1);
}

#[test]
fn damage_in_a_version_1_log_is_refused_too() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, PER);
    let log = log_path(&coll);
    let v1 = as_v1(&fs::read(&log).unwrap());
    let recs = wal::scan(&v1, 0).records;
    // Record 4's body, and its length field pointing past the end (the case version 1 cannot
    // tell from a torn tail by its header alone: the records after it decide).
    for at in [wal::HEADER_V1 + 3, 1] {
        let mut bytes = v1.clone();
        let o = recs[4].offset as usize;
        if at == 1 {
            bytes[o..o + 4].copy_from_slice(&(1u32 << 29).to_le_bytes());
        } else {
            bytes[o + at] ^= 0x01;
        }
        fs::write(&log, &bytes).unwrap();
        match Store::open(&coll) {
            Err(StoreError::WalCorrupt {
                offset,
                intact_after,
                ..
            }) => assert_eq!((offset, intact_after), (recs[4].offset, 5), "byte {at}"),
            other => panic!("byte {at}: expected corruption, got {:?}", other.err()),
        }
        assert_eq!(fs::read(&log).unwrap(), bytes, "byte {at}: file changed");
    }
}

/// A flipped byte mid-log, in terms any version of the store understands: 10 acknowledged batches,
/// one byte flipped in the middle of the log, reopen. Either every acknowledged row is there or
/// the collection refuses to open; the log is never shortened.
#[test]
fn a_flipped_byte_mid_log_never_silently_drops_acknowledged_writes() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), BATCHES, 50);
    let log = log_path(&coll);
    let mut bytes = fs::read(&log).unwrap();
    let len = bytes.len();
    bytes[len * 4 / 10] ^= 0x04;
    fs::write(&log, &bytes).unwrap();
    if let Ok(c) = Store::open(&coll) {
        assert_eq!(c.read().len(), BATCHES * 50, "acknowledged rows lost");
    }
    assert_eq!(fs::read(&log).unwrap().len(), len, "the log was cut");
}
