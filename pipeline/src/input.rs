//! A stage's input: live from its producer, or, for a restarted stage that
//! needs its whole input, first read back from what the input's recorder
//! has made durable, then continued from its producer's replay.
//!
//! A producer keeps only its last `replay_frames` frames, but a recorder's
//! parts plus its open part and what is in flight always reach into that
//! window (`part_rows` is checked against it when the pipeline loads), so the
//! recording and the replay together hold the whole stream. The frames come
//! to the stage in `seq` order through its ordinary receive calls, counted
//! and checked like any others: the stage rebuilds exactly the state it had.
//! The live receiver then checks that the recording began where the stream
//! began and that the replay reaches back to the recording's end
//! ([`Resume::After`]); otherwise the run stops naming the missing frames.

use std::path::PathBuf;
use std::time::Duration;

use magpipe_schemas::io::parquet::ParquetFrames;

use crate::frames::Frame;
use crate::recorder::existing_parts;
use crate::transport::shm::{Resume, ShmReceiver};
use crate::transport::{FrameReceiver, HasSeq, OnBatch, Received, Seqs, TransportError};

/// Largest batch handed to the stage while reading back.
const CHUNK: usize = 4096;

/// A stage's receiver, which may first deliver the recorded parts of its stream.
pub struct Input<T: Frame> {
    inner: ShmReceiver<T>,
    stream: String,
    dir: PathBuf,
    /// The part being read and how many parts are done.
    reading: Option<(ParquetFrames<T>, PathBuf)>,
    parts_read: usize,
    buf: Vec<T>,
    first: Option<u64>,
    next: Option<u64>,
    live: bool,
}

impl<T: Frame> Input<T> {
    /// `inner` as it is.
    pub fn live(inner: ShmReceiver<T>) -> Self {
        Self {
            inner,
            stream: String::new(),
            dir: PathBuf::new(),
            reading: None,
            parts_read: 0,
            buf: Vec::new(),
            first: None,
            next: None,
            live: true,
        }
    }

    /// Reads back `dir` (the recording of `stream`) before `inner` goes live.
    pub fn read_back(inner: ShmReceiver<T>, stream: &str, dir: PathBuf) -> Self {
        Self { stream: stream.into(), dir, live: false, ..Self::live(inner) }
    }

    fn err(&self, path: &std::path::Path, message: impl std::fmt::Display) -> TransportError {
        TransportError::Recording { stream: self.stream.clone(), path: path.into(), message: message.to_string() }
    }

    /// The next chunk of the recording; `false` once it is all read (parts
    /// the recorder closes meanwhile included).
    fn next_chunk(&mut self) -> Result<bool, TransportError> {
        loop {
            if self.reading.is_none() {
                // Listed anew each time: the recorder keeps closing parts.
                let Some(path) = existing_parts(&self.dir).into_iter().nth(self.parts_read) else {
                    return Ok(false);
                };
                let frames = ParquetFrames::<T>::open(&path).map_err(|e| self.err(&path, e))?;
                self.reading = Some((frames, path));
            }
            let Some((frames, path)) = self.reading.as_mut() else { unreachable!("a part is open") };
            self.buf.clear();
            let more = frames.next_chunk(&mut self.buf).map_err(|e| TransportError::Recording {
                stream: self.stream.clone(),
                path: path.clone(),
                message: e.to_string(),
            })?;
            let path = path.clone();
            if !more {
                self.reading = None;
                self.parts_read += 1;
            }
            if self.buf.is_empty() {
                continue;
            }
            for f in &self.buf {
                if let Some(next) = self.next
                    && HasSeq::seq(f) != next
                    && T::CONTIGUOUS
                {
                    return Err(self.err(
                        &path,
                        format_args!("seq {} follows seq {}: the recording has a gap", HasSeq::seq(f), next - 1),
                    ));
                }
                self.first.get_or_insert(HasSeq::seq(f));
                self.next = Some(HasSeq::seq(f) + 1);
            }
            return Ok(true);
        }
    }
}

impl<T: Frame> FrameReceiver<T> for Input<T> {
    fn receive(&mut self, timeout: Duration, on_batch: &mut OnBatch<'_, T>) -> Result<Received, TransportError> {
        if !self.live {
            if self.next_chunk()? {
                for chunk in self.buf.chunks(CHUNK) {
                    on_batch(chunk, Seqs::of(chunk));
                }
                return Ok(Received::Frames(self.buf.len()));
            }
            self.live = true;
            if let (Some(first), Some(next)) = (self.first, self.next) {
                tracing::info!(stream = %self.stream, parts = self.parts_read, from_seq = first, frames = next - first, "read the recorded input back after a restart");
                self.inner.set_resume(Resume::After { first, next });
            }
        }
        self.inner.receive(timeout, on_batch)
    }

    fn take_latencies_us(&mut self, out: &mut Vec<f64>) {
        self.inner.take_latencies_us(out)
    }

    fn replayed(&self) -> u64 {
        self.inner.replayed()
    }

    fn acknowledge_end(&mut self) {
        self.inner.acknowledge_end()
    }

    fn producer_alive(&self) -> bool {
        self.inner.producer_alive()
    }
}
