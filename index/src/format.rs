//! The index file format (little-endian, one file per generation):
//!
//! ```text
//! 0   magic "SAFEIDX\0"            8 B
//! 8   format version (u32)
//! 12  section count (u32)
//! 16  CRC-32 of the section table (u32)
//! 20  reserved (u32)
//! 24  section table: per section { kind u32, crc32 u32, offset u64, len u64, reserved u64 }
//! ..  sections, each starting at a multiple of 64 bytes (so f32/u32/u64 views of the mmap are
//!     aligned: the mapping itself is page-aligned)
//! ```
//! Sections: META (JSON [`crate::IndexMeta`]), VECTORS (f32 n x dim), ids (offsets, UTF-8 blob,
//! rows sorted by id), the graph arrays of [`crate::graph::layout`], and optional quantised copies.

use crate::error::IndexError;
use std::io::Write;
use std::path::Path;

pub(crate) const MAGIC: &[u8; 8] = b"SAFEIDX\0";
/// 2: level 0 as fixed-stride blocks (`graph_l0_blocks`) instead of CSR offsets + adjacency.
pub(crate) const VERSION: u32 = 2;
const TABLE_AT: usize = 24;
const ENTRY: usize = 32;
const ALIGN: u64 = 64;

/// Section kinds; the discriminant is what the file stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub(crate) enum Kind {
    Meta = 0,
    Vectors = 1,
    IdOffsets = 2,
    IdBlob = 3,
    IdSorted = 4,
    // 5 was the level-0 CSR offsets of format 1.
    L0Blocks = 6,
    UpperPtr = 7,
    UpperOffsets = 8,
    UpperAdjacency = 9,
    QuantI8 = 10,
    QuantI8Scale = 11,
    QuantF16 = 12,
}

/// One past the largest discriminant (arrays indexed by `kind as usize`).
pub(crate) const KINDS: usize = 13;

impl Kind {
    pub(crate) const ALL: [Kind; 12] = [
        Kind::Meta,
        Kind::Vectors,
        Kind::IdOffsets,
        Kind::IdBlob,
        Kind::IdSorted,
        Kind::L0Blocks,
        Kind::UpperPtr,
        Kind::UpperOffsets,
        Kind::UpperAdjacency,
        Kind::QuantI8,
        Kind::QuantI8Scale,
        Kind::QuantF16,
    ];

    pub(crate) fn name(self) -> &'static str {
        match self {
            Kind::Meta => "meta",
            Kind::Vectors => "vectors",
            Kind::IdOffsets => "id_offsets",
            Kind::IdBlob => "id_blob",
            Kind::IdSorted => "id_sorted",
            Kind::L0Blocks => "graph_l0_blocks",
            Kind::UpperPtr => "graph_upper_ptr",
            Kind::UpperOffsets => "graph_upper_offsets",
            Kind::UpperAdjacency => "graph_upper_adjacency",
            Kind::QuantI8 => "quant_i8",
            Kind::QuantI8Scale => "quant_i8_scale",
            Kind::QuantF16 => "quant_f16",
        }
    }

    fn from_u32(v: u32) -> Option<Kind> {
        Kind::ALL.iter().copied().find(|&k| k as u32 == v)
    }
}

/// Where a section lies in the file.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Section {
    pub offset: u64,
    pub len: u64,
    pub crc: u32,
}

/// Bytes of a slice of plain numbers (all our element types have no padding and any bit pattern).
pub(crate) fn bytes_of<T: Copy>(v: &[T]) -> &[u8] {
    // SAFETY: T is one of f32/u32/u64/i8/u16 here: no padding, so every byte is initialised.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), std::mem::size_of_val(v)) }
}

fn align_up(x: u64) -> u64 {
    x.div_ceil(ALIGN) * ALIGN
}

/// Writes `sections` to `path` atomically: a temporary file next to it, fsync, rename, fsync dir.
/// Returns the byte length of each section in `sections` order and the file size.
pub(crate) fn write_file(path: &Path, sections: &[(Kind, &[u8])]) -> Result<u64, IndexError> {
    let table_end = (TABLE_AT + ENTRY * sections.len()) as u64;
    let mut table = Vec::with_capacity(ENTRY * sections.len());
    let mut at = align_up(table_end);
    let mut offsets = Vec::with_capacity(sections.len());
    for (kind, bytes) in sections {
        table.extend_from_slice(&(*kind as u32).to_le_bytes());
        table.extend_from_slice(&crc32fast::hash(bytes).to_le_bytes());
        table.extend_from_slice(&at.to_le_bytes());
        table.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        table.extend_from_slice(&0u64.to_le_bytes());
        offsets.push(at);
        at = align_up(at + bytes.len() as u64);
    }
    let mut head = Vec::with_capacity(TABLE_AT);
    head.extend_from_slice(MAGIC);
    head.extend_from_slice(&VERSION.to_le_bytes());
    head.extend_from_slice(&(sections.len() as u32).to_le_bytes());
    head.extend_from_slice(&crc32fast::hash(&table).to_le_bytes());
    head.extend_from_slice(&0u32.to_le_bytes());

    let tmp = path.with_extension("tmp");
    let io = |e| IndexError::io(&tmp, e);
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, &file);
    w.write_all(&head).map_err(io)?;
    w.write_all(&table).map_err(io)?;
    let mut pos = table_end;
    let zeros = [0u8; ALIGN as usize];
    for ((_, bytes), &off) in sections.iter().zip(&offsets) {
        w.write_all(&zeros[..(off - pos) as usize]).map_err(io)?;
        w.write_all(bytes).map_err(io)?;
        pos = off + bytes.len() as u64;
    }
    w.flush().map_err(io)?;
    drop(w);
    file.sync_all().map_err(io)?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(|e| IndexError::io(path, e))?;
    sync_parent(path)?;
    Ok(pos)
}

/// fsync the directory holding `path`, so a rename inside it survives a crash.
pub(crate) fn sync_parent(path: &Path) -> Result<(), IndexError> {
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| IndexError::io(dir, e))?;
    }
    Ok(())
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut x = [0u8; 4];
    x.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(x)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut x = [0u8; 8];
    x.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(x)
}

/// O(sections) parse of header and table: magic, version, table CRC, every section within the file
/// and aligned. Does not read section bodies.
pub(crate) fn parse_table(path: &Path, b: &[u8]) -> Result<[Option<Section>; KINDS], IndexError> {
    let file_len = b.len() as u64;
    let trunc = |section, start: u64, end: u64| IndexError::Truncated {
        path: path.to_path_buf(),
        section,
        start,
        end,
        file_len,
    };
    if b.len() < TABLE_AT {
        if b.len() < 8 || &b[..8] == MAGIC {
            return Err(trunc("header", 0, TABLE_AT as u64));
        }
        return Err(IndexError::BadMagic { path: path.into() });
    }
    if &b[..8] != MAGIC {
        return Err(IndexError::BadMagic { path: path.into() });
    }
    let version = u32_at(b, 8);
    if version != VERSION {
        return Err(IndexError::UnsupportedVersion {
            path: path.into(),
            found: version,
            supported: VERSION,
        });
    }
    let count = u32_at(b, 12) as usize;
    let corrupt = |section, detail: String| IndexError::Corrupt {
        path: path.into(),
        section,
        detail,
    };
    if count > 4 * KINDS {
        return Err(corrupt(
            "header",
            format!("section count {count} is implausible"),
        ));
    }
    let table_end = TABLE_AT + ENTRY * count;
    if b.len() < table_end {
        return Err(trunc("section_table", TABLE_AT as u64, table_end as u64));
    }
    let table = &b[TABLE_AT..table_end];
    let stored = u32_at(b, 16);
    let computed = crc32fast::hash(table);
    if stored != computed {
        return Err(IndexError::Checksum {
            path: path.into(),
            section: "section_table",
            stored,
            computed,
        });
    }
    let mut out = [None; KINDS];
    for i in 0..count {
        let e = &table[i * ENTRY..(i + 1) * ENTRY];
        let raw = u32_at(e, 0);
        let kind = Kind::from_u32(raw)
            .ok_or_else(|| corrupt("section_table", format!("unknown section kind {raw}")))?;
        let s = Section {
            crc: u32_at(e, 4),
            offset: u64_at(e, 8),
            len: u64_at(e, 16),
        };
        let end = s.offset.checked_add(s.len).ok_or_else(|| {
            corrupt(
                kind.name(),
                format!("offset {} + len {} overflows", s.offset, s.len),
            )
        })?;
        if end > file_len {
            return Err(trunc(kind.name(), s.offset, end));
        }
        if !s.offset.is_multiple_of(ALIGN) {
            return Err(corrupt(
                kind.name(),
                format!("offset {} not 64-byte aligned", s.offset),
            ));
        }
        out[kind as usize] = Some(s);
    }
    Ok(out)
}
