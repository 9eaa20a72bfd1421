//! Frames on the wire: a batch of frames of one type as bytes, behind a
//! header that says what they are and where they sit in the stream.
//!
//! A frame is plain data without implicit padding
//! ([`magpipe_schemas::Record`]), so its bytes go out as they are (what
//! the shared-memory transport lends, too). What comes in is checked
//! before it becomes a frame: the header's fingerprint of the frame type
//! (schema name, columns, size, byte order) must be this binary's, the
//! length a whole number of frames, and every `phase` byte a phase.

use magpipe_schemas::Phase;
use magpipe_schemas::columns::{ColumnKind, Record, Value};

/// What a message says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Frames `first..first + count` of the stream (counted from the
    /// bridge's first frame, whatever their `seq`).
    Data,
    /// The publisher has sent frames up to `first` (no frames).
    Heartbeat,
    /// The stream ends after frame `first - 1` (no frames).
    End,
}

const MAGIC: [u8; 4] = *b"MGPZ";
const VERSION: u8 = 1;
pub const HEADER_BYTES: usize = 32;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    pub first: u64,
    pub count: u32,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("a message of {0} bytes is shorter than its header; is another program publishing on this key?")]
    Short(usize),
    #[error("not a magpipe bridge message (magic {0:02x?}); is another program publishing on this key?")]
    Magic([u8; 4]),
    #[error("bridge protocol version {0}, this magpipe speaks {VERSION}: run the same magpipe version on both hosts")]
    Version(u8),
    #[error("message kind {0} is unknown")]
    Kind(u8),
    #[error(
        "the frames are {theirs:016x}, this magpipe's {schema} are {ours:016x}: the hosts run different magpipe versions (or byte orders); run the same version on both"
    )]
    Fingerprint { schema: &'static str, theirs: u64, ours: u64 },
    #[error("{bytes} bytes of frames do not make {count} frames of {size} bytes")]
    Length { bytes: usize, count: u32, size: usize },
    #[error("frame {index} of the message has phase code {code}, which is no phase")]
    Phase { index: usize, code: u8 },
}

/// Encodes and decodes batches of `T`.
pub struct Codec<T> {
    fingerprint: u64,
    /// Byte offsets of the `phase` columns in a frame.
    phase_offsets: Vec<usize>,
    _t: std::marker::PhantomData<T>,
}

impl<T: Record> Default for Codec<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Record> Codec<T> {
    pub fn new() -> Self {
        // FNV-1a over what both ends must agree on.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h = (h ^ u64::from(*b)).wrapping_mul(0x100_0000_01b3);
            }
        };
        eat(T::SCHEMA_NAME.as_bytes());
        for c in T::columns() {
            eat(c.name.as_bytes());
            eat(&[c.kind as u8]);
        }
        eat(&(std::mem::size_of::<T>() as u64).to_le_bytes());
        eat(&[u8::from(cfg!(target_endian = "little"))]);
        // Where a phase column sits: the byte that changes with it.
        let phase_offsets = T::columns()
            .iter()
            .enumerate()
            .filter(|(_, c)| c.kind == ColumnKind::Phase)
            .filter_map(|(i, _)| {
                let mut a = T::default();
                let mut b = T::default();
                a.set(i, Value::Phase(Phase::Precal as u8));
                b.set(i, Value::Phase(Phase::Idle as u8));
                bytes_of(std::slice::from_ref(&a))
                    .iter()
                    .zip(bytes_of(std::slice::from_ref(&b)))
                    .position(|(x, y)| x != y)
            })
            .collect();
        Self { fingerprint: h, phase_offsets, _t: std::marker::PhantomData }
    }

    /// Appends the message: header, then `frames` as bytes.
    pub fn encode(&self, kind: Kind, first: u64, frames: &[T], out: &mut Vec<u8>) {
        out.reserve(HEADER_BYTES + std::mem::size_of_val(frames));
        out.extend_from_slice(&MAGIC);
        out.push(VERSION);
        out.push(match kind {
            Kind::Data => 0,
            Kind::Heartbeat => 1,
            Kind::End => 2,
        });
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&self.fingerprint.to_le_bytes());
        out.extend_from_slice(&first.to_le_bytes());
        out.extend_from_slice(&(frames.len() as u32).to_le_bytes());
        out.extend_from_slice(&[0; 4]);
        out.extend_from_slice(bytes_of(frames));
    }

    /// The header of `msg`, checked against this frame type.
    pub fn header(&self, msg: &[u8]) -> Result<Header, WireError> {
        if msg.len() < HEADER_BYTES {
            return Err(WireError::Short(msg.len()));
        }
        let word = |at: usize| u64::from_le_bytes(msg[at..at + 8].try_into().unwrap_or_default());
        let magic: [u8; 4] = msg[..4].try_into().unwrap_or_default();
        if magic != MAGIC {
            return Err(WireError::Magic(magic));
        }
        if msg[4] != VERSION {
            return Err(WireError::Version(msg[4]));
        }
        let kind = match msg[5] {
            0 => Kind::Data,
            1 => Kind::Heartbeat,
            2 => Kind::End,
            k => return Err(WireError::Kind(k)),
        };
        let theirs = word(8);
        if theirs != self.fingerprint {
            return Err(WireError::Fingerprint { schema: T::SCHEMA_NAME, theirs, ours: self.fingerprint });
        }
        let count = u32::from_le_bytes(msg[24..28].try_into().unwrap_or_default());
        let bytes = msg.len() - HEADER_BYTES;
        let size = std::mem::size_of::<T>();
        if bytes != count as usize * size {
            return Err(WireError::Length { bytes, count, size });
        }
        Ok(Header { kind, first: word(16), count })
    }

    /// The frames of `msg` from its `skip`-th on, appended to `out`.
    pub fn decode(&self, msg: &[u8], skip: usize, out: &mut Vec<T>) -> Result<Header, WireError> {
        let h = self.header(msg)?;
        let size = std::mem::size_of::<T>();
        let body = &msg[HEADER_BYTES + skip.min(h.count as usize) * size..];
        for (index, frame) in body.chunks_exact(size).enumerate() {
            if let Some(&code) = self.phase_offsets.iter().map(|&o| &frame[o]).find(|&&c| Phase::from_code(c).is_none())
            {
                return Err(WireError::Phase { index: index + skip, code });
            }
        }
        let n = body.len() / size;
        let start = out.len();
        out.resize(start + n, T::default());
        // SAFETY: a `Record` is plain data of f64, u64, u32, byte-array and
        // `Phase` fields with no implicit padding, so any bytes are a value
        // of it except a `phase` byte that is no phase, checked above.
        unsafe {
            std::ptr::copy_nonoverlapping(body.as_ptr(), out.as_mut_ptr().add(start).cast::<u8>(), body.len());
        }
        Ok(h)
    }
}

/// The bytes of `frames`.
fn bytes_of<T: Record>(frames: &[T]) -> &[u8] {
    // SAFETY: a `Record` has no implicit padding (its agreement test), so
    // every byte of it is initialised.
    unsafe { std::slice::from_raw_parts(frames.as_ptr().cast::<u8>(), std::mem::size_of_val(frames)) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_schemas::{CorrectedFrame, RawFrame};

    fn frames(n: u64) -> Vec<RawFrame> {
        (0..n)
            .map(|seq| {
                let mut f = RawFrame { seq, t_s: seq as f64 * 0.01, scalar_nt: 5e4 + seq as f64, ..Default::default() };
                f.b_nt[2][1] = -(seq as f64);
                f.set_phase([Phase::Precal, Phase::Bench, Phase::Survey][seq as usize % 3]);
                f
            })
            .collect()
    }

    #[test]
    fn frames_come_back_bit_for_bit_from_any_offset() {
        let c = Codec::<RawFrame>::new();
        let f = frames(7);
        let mut msg = Vec::new();
        c.encode(Kind::Data, 40, &f, &mut msg);
        let mut out = Vec::new();
        let h = c.decode(&msg, 3, &mut out).unwrap();
        assert_eq!(h, Header { kind: Kind::Data, first: 40, count: 7 });
        assert_eq!(out.len(), 4);
        for (a, b) in out.iter().zip(&f[3..]) {
            assert_eq!(format!("{a:?}"), format!("{b:?}"));
        }
    }

    #[test]
    fn another_type_a_cut_message_and_a_bad_phase_are_refused() {
        let raw = Codec::<RawFrame>::new();
        let mut msg = Vec::new();
        raw.encode(Kind::Data, 0, &frames(2), &mut msg);
        let corrected = Codec::<CorrectedFrame>::new();
        assert!(matches!(corrected.header(&msg), Err(WireError::Fingerprint { schema: "corrected_frame", .. })));
        assert_eq!(raw.header(&msg[..msg.len() - 1]), Err(WireError::Length { bytes: 287, count: 2, size: 144 }));
        assert_eq!(raw.header(&msg[..10]), Err(WireError::Short(10)));
        let mut bad = msg.clone();
        bad[0] = b'X';
        assert!(matches!(raw.header(&bad), Err(WireError::Magic(_))));
        // The phase byte of the second frame made no phase.
        let off = raw.phase_offsets[0];
        let mut bad = msg.clone();
        bad[HEADER_BYTES + 144 + off] = 77;
        assert_eq!(raw.decode(&bad, 0, &mut Vec::new()), Err(WireError::Phase { index: 1, code: 77 }));
        let mut end = Vec::new();
        raw.encode(Kind::End, 12, &[], &mut end);
        assert_eq!(raw.header(&end), Ok(Header { kind: Kind::End, first: 12, count: 0 }));
    }
}
