//! The journal of a recording's open part: what a power cut leaves of it.
//!
//! A Parquet part is readable only once its footer is written, and its
//! bytes reach the disk when the kernel decides. So beside the open part
//! `part-NNNNN.parquet.partial` the recorder appends the same frames to
//! `part-NNNNN.journal` and syncs it at least every `sync_seconds`: a
//! header (the frame type and the file metadata), then batches, each
//! `[payload bytes u32][frames u32][crc32 of the payload u32][payload]`,
//! every column of every frame little-endian at its kind's width. A power
//! cut leaves a prefix of the journal, possibly ending in a torn batch;
//! [`read`] keeps every batch whose checksum holds and stops at the first
//! that does not, so what is lost is at most what came after the last sync.
//! [`crate::recorder::salvage`] turns a journal into the part it stood for.

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use magpipe_schemas::columns::{ColumnKind, Value};
use magpipe_schemas::{FileMeta, Name, Record};

const MAGIC: &[u8; 16] = b"magpipe-journal1";
const BATCH_HEADER: usize = 12;

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a magpipe journal ({why})")]
    Format { path: PathBuf, why: String },
}

/// What a journal's header says.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Header {
    /// The frame type's schema name (`raw_frame`, …).
    pub schema: String,
    pub instrument_id: String,
    pub calibration_id: String,
    pub extra: std::collections::BTreeMap<String, String>,
}

impl Header {
    pub fn meta(&self) -> FileMeta {
        FileMeta {
            instrument_id: self.instrument_id.clone(),
            calibration_id: self.calibration_id.clone(),
            extra: self.extra.clone(),
        }
    }
}

/// An open journal, appended to batch by batch.
pub struct Journal {
    file: File,
    path: PathBuf,
    buf: Vec<u8>,
}

impl Journal {
    /// Creates `path` with the header of a stream of `R` with `meta`, synced.
    pub fn create<R: Record>(path: &Path, meta: &FileMeta) -> Result<Self, JournalError> {
        let io = |source| JournalError::Io { path: path.to_path_buf(), source };
        let header = Header {
            schema: R::SCHEMA_NAME.to_string(),
            instrument_id: meta.instrument_id.clone(),
            calibration_id: meta.calibration_id.clone(),
            extra: meta.extra.clone(),
        };
        let json = serde_json::to_vec(&header).map_err(|e| io(std::io::Error::other(e)))?;
        let mut file = File::create(path).map_err(io)?;
        let mut head = MAGIC.to_vec();
        head.extend_from_slice(&(json.len() as u32).to_le_bytes());
        head.extend_from_slice(&json);
        file.write_all(&head).map_err(io)?;
        file.sync_data().map_err(io)?;
        Ok(Self { file, path: path.to_path_buf(), buf: Vec::new() })
    }

    /// Appends `frames` as one batch (not yet synced).
    pub fn append<R: Record>(&mut self, frames: &[R]) -> Result<(), JournalError> {
        if frames.is_empty() {
            return Ok(());
        }
        self.buf.clear();
        self.buf.extend_from_slice(&[0u8; BATCH_HEADER]);
        let columns = R::columns();
        for f in frames {
            for (c, col) in columns.iter().enumerate() {
                encode(col.kind, f.get(c), &mut self.buf);
            }
        }
        let payload = &self.buf[BATCH_HEADER..];
        let (len, crc) = (payload.len() as u32, crc32fast::hash(payload));
        self.buf[0..4].copy_from_slice(&len.to_le_bytes());
        self.buf[4..8].copy_from_slice(&(frames.len() as u32).to_le_bytes());
        self.buf[8..12].copy_from_slice(&crc.to_le_bytes());
        self.file.write_all(&self.buf).map_err(|source| JournalError::Io { path: self.path.clone(), source })
    }

    /// A second handle on the journal's file, to sync it from another
    /// thread while this one appends.
    pub fn sync_handle(&self) -> Result<File, JournalError> {
        self.file.try_clone().map_err(|source| JournalError::Io { path: self.path.clone(), source })
    }

    /// Makes everything appended so far survive a power cut.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        self.file.sync_data().map_err(|source| JournalError::Io { path: self.path.clone(), source })
    }
}

/// Bytes of one frame of `R` in a journal's batch.
pub fn frame_bytes<R: Record>() -> usize {
    R::columns().iter().map(|c| width(c.kind)).sum()
}

fn width(kind: ColumnKind) -> usize {
    match kind {
        ColumnKind::F64 | ColumnKind::U64 => 8,
        ColumnKind::U32 => 4,
        ColumnKind::Phase => 1,
        ColumnKind::Name => 32,
    }
}

fn encode(kind: ColumnKind, v: Value, out: &mut Vec<u8>) {
    match (kind, v) {
        (ColumnKind::F64, Value::F64(x)) => out.extend_from_slice(&x.to_bits().to_le_bytes()),
        (ColumnKind::U64, Value::U64(x)) => out.extend_from_slice(&x.to_le_bytes()),
        (ColumnKind::U32, Value::U32(x)) => out.extend_from_slice(&x.to_le_bytes()),
        (ColumnKind::Phase, Value::Phase(x)) => out.push(x),
        (ColumnKind::Name, Value::Name(n)) => {
            let mut b = [0u8; 32];
            b[..n.as_str().len()].copy_from_slice(n.as_str().as_bytes());
            out.extend_from_slice(&b);
        }
        // `Record::get` gives each column's kind: the record! agreement test.
        (kind, v) => unreachable!("a {kind:?} column gave {v:?}"),
    }
}

fn decode(kind: ColumnKind, b: &[u8]) -> Value {
    let u64_at = || u64::from_le_bytes(b[..8].try_into().unwrap_or_default());
    match kind {
        ColumnKind::F64 => Value::F64(f64::from_bits(u64_at())),
        ColumnKind::U64 => Value::U64(u64_at()),
        ColumnKind::U32 => Value::U32(u32::from_le_bytes(b[..4].try_into().unwrap_or_default())),
        ColumnKind::Phase => Value::Phase(b[0]),
        ColumnKind::Name => {
            let len = b[..32].iter().position(|&c| c == 0).unwrap_or(32);
            Value::Name(Name::truncated(std::str::from_utf8(&b[..len]).unwrap_or("")))
        }
    }
}

/// What a journal held: its header, the frames of every whole batch, and
/// the bytes after them that were no whole batch (a power cut's torn tail).
#[derive(Debug)]
pub struct Journaled<R> {
    pub header: Header,
    pub frames: Vec<R>,
    pub torn_bytes: u64,
}

/// The header of the journal at `path`.
pub fn header(path: &Path) -> Result<Header, JournalError> {
    let io = |source| JournalError::Io { path: path.to_path_buf(), source };
    // Only the header's bytes, not the batches after it.
    let mut file = File::open(path).map_err(io)?;
    let mut head = Vec::new();
    (&mut file).take((MAGIC.len() + 4) as u64).read_to_end(&mut head).map_err(io)?;
    if let Some(len) = head.get(MAGIC.len()..).and_then(|b| b.try_into().ok()).map(u32::from_le_bytes) {
        file.take(u64::from(len)).read_to_end(&mut head).map_err(io)?;
    }
    parse_header(path, &head).map(|(h, _)| h)
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<(Header, usize), JournalError> {
    let bad = |why: &str| JournalError::Format { path: path.to_path_buf(), why: why.into() };
    if bytes.len() < MAGIC.len() + 4 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(bad("no journal header: the recorder died before writing it"));
    }
    let len = u32::from_le_bytes(bytes[MAGIC.len()..MAGIC.len() + 4].try_into().unwrap_or_default()) as usize;
    let start = MAGIC.len() + 4;
    let json = bytes.get(start..start + len).ok_or_else(|| bad("its header is cut short"))?;
    let header: Header = serde_json::from_slice(json).map_err(|e| bad(&e.to_string()))?;
    Ok((header, start + len))
}

/// Reads the journal at `path` as frames of `R` (its header must name `R`).
pub fn read<R: Record>(path: &Path) -> Result<Journaled<R>, JournalError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|source| JournalError::Io { path: path.to_path_buf(), source })?;
    let (header, mut at) = parse_header(path, &bytes)?;
    if header.schema != R::SCHEMA_NAME {
        return Err(JournalError::Format {
            path: path.to_path_buf(),
            why: format!("it holds {} frames, not {}", header.schema, R::SCHEMA_NAME),
        });
    }
    let columns = R::columns();
    let frame_bytes = frame_bytes::<R>();
    let mut frames = Vec::new();
    while let Some(head) = bytes.get(at..at + BATCH_HEADER) {
        let word = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().unwrap_or_default()) as usize;
        let (len, n, crc) = (word(0), word(4), word(8) as u32);
        let Some(payload) = bytes.get(at + BATCH_HEADER..at + BATCH_HEADER + len) else { break };
        if len != n * frame_bytes || crc32fast::hash(payload) != crc {
            break;
        }
        for chunk in payload.chunks_exact(frame_bytes) {
            let mut f = R::default();
            let mut off = 0;
            for (c, col) in columns.iter().enumerate() {
                f.set(c, decode(col.kind, &chunk[off..]));
                off += width(col.kind);
            }
            frames.push(f);
        }
        at += BATCH_HEADER + len;
    }
    Ok(Journaled { header, frames, torn_bytes: (bytes.len() - at) as u64 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_schemas::{PrecalRow, RawFrame};

    fn raw(seq: u64) -> RawFrame {
        crate::kinds::test_signal::frame(seq)
    }

    /// Bit for bit, NaN included.
    fn same<R: Record>(a: &R, b: &R) -> bool {
        (0..R::columns().len()).all(|c| match (a.get(c), b.get(c)) {
            (Value::F64(x), Value::F64(y)) => x.to_bits() == y.to_bits(),
            (x, y) => x == y,
        })
    }

    #[test]
    fn every_whole_batch_reads_back_bit_for_bit_whatever_byte_the_journal_is_cut_at() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("part-00000.journal");
        let meta = FileMeta::new("inst").with("stage", "rec");
        let mut j = Journal::create::<RawFrame>(&path, &meta).unwrap();
        let mut ends = Vec::new();
        for b in 0..5u64 {
            let batch: Vec<RawFrame> = (b * 7..b * 7 + 7).map(raw).collect();
            j.append(&batch).unwrap();
            ends.push((std::fs::metadata(&path).unwrap().len(), (b + 1) * 7));
        }
        j.sync().unwrap();
        let whole = std::fs::read(&path).unwrap();
        let header_end = ends[0].0 - (ends[1].0 - ends[0].0);
        for cut in header_end..=whole.len() as u64 {
            std::fs::write(&path, &whole[..cut as usize]).unwrap();
            let r = read::<RawFrame>(&path).unwrap();
            let want = ends.iter().filter(|(end, _)| *end <= cut).map(|(_, n)| *n).next_back().unwrap_or(0);
            assert_eq!(r.frames.len() as u64, want, "cut at byte {cut}");
            assert!(r.frames.iter().enumerate().all(|(i, f)| same(f, &raw(i as u64))), "cut at byte {cut}");
            assert_eq!(r.header.meta(), meta);
        }
        // A flipped bit in the last batch ends the reading before it.
        let mut bad = whole.clone();
        let last = bad.len() - 3;
        bad[last] ^= 0x10;
        std::fs::write(&path, &bad).unwrap();
        let r = read::<RawFrame>(&path).unwrap();
        assert_eq!(r.frames.len(), 28);
        assert_eq!(r.torn_bytes, ends[4].0 - ends[3].0);
        // The header alone reads the same; cut inside the header: refused,
        // saying so; another type: refused.
        std::fs::write(&path, &whole).unwrap();
        assert_eq!(header(&path).unwrap().meta(), meta);
        std::fs::write(&path, &whole[..10]).unwrap();
        assert!(read::<RawFrame>(&path).unwrap_err().to_string().contains("no journal header"));
        assert!(header(&path).unwrap_err().to_string().contains("no journal header"));
        std::fs::write(&path, &whole).unwrap();
        assert!(read::<PrecalRow>(&path).unwrap_err().to_string().contains("holds raw_frame frames"));
    }

    #[test]
    fn names_and_phases_survive_the_journal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        let row = PrecalRow { sensor: Name::new("fluxgate-3").unwrap(), ..Default::default() };
        let mut j = Journal::create::<PrecalRow>(&path, &FileMeta::new("i")).unwrap();
        j.append(&[row, row]).unwrap();
        let r = read::<PrecalRow>(&path).unwrap();
        assert_eq!(r.frames.len(), 2);
        assert_eq!(r.frames[1].sensor.as_str(), "fluxgate-3");
        assert_eq!(r.torn_bytes, 0);
    }
}
