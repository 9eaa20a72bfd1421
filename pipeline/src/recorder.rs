//! Recording a stream to Parquet parts an analyst can glob:
//! `RUN/STREAM/part-NNNNN.parquet`.
//!
//! A Parquet file is readable only once its footer is written, so a stream is
//! cut into parts of at most `part_rows` rows. A part is written as
//! `part-NNNNN.parquet.partial` and renamed when closed: every
//! `*.parquet` file is complete, and a killed recorder loses at most the rows
//! of its open part (left as `.partial`, removed by [`clean_partials`] on the
//! next start), which its producer replays: the restarted recorder asks for
//! exactly what follows its last complete part ([`PartRecorder::resume`]).
//! A write that fails (a full disk) removes the open part, so every file left
//! is complete, and the error names the file.

use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use magpipe_schemas::io::parquet::ParquetWriter;
use magpipe_schemas::{FileMeta, Record};

use crate::stage::{Sink, StageError};

pub struct PartRecorder<R: Record> {
    stage: String,
    dir: PathBuf,
    meta: FileMeta,
    part_rows: u64,
    part_time: std::time::Duration,
    open: Option<(ParquetWriter<R>, PathBuf, std::time::Instant)>,
    next_part: u32,
    pub rows: u64,
    pub parts: Vec<PathBuf>,
    /// `seq` of the last frame in the parts already there (a restart).
    pub last_seq: Option<u64>,
    /// `seq` of the first frame this stream's recording received.
    first_seq: Option<u64>,
    _r: PhantomData<R>,
}

fn failed(stage: &str, e: impl std::fmt::Display) -> StageError {
    StageError::Failed { stage: stage.into(), message: e.to_string() }
}

impl<R: Record> PartRecorder<R> {
    /// Records into `dir` (created). A restarted recorder (`resuming`)
    /// continues the part numbering of what is already there; a new one
    /// refuses a directory that holds parts (they belong to another run).
    pub fn new(
        stage: &str,
        dir: &Path,
        meta: FileMeta,
        part_rows: u64,
        part_time: std::time::Duration,
        resuming: bool,
    ) -> Result<Self, StageError> {
        std::fs::create_dir_all(dir).map_err(|e| failed(stage, format!("{}: {e}", dir.display())))?;
        clean_partials(dir).map_err(|e| failed(stage, e))?;
        let existing = existing_parts(dir);
        if !resuming && !existing.is_empty() {
            return Err(failed(
                stage,
                format!(
                    "{} already holds {} parts of another run; record into a new run directory",
                    dir.display(),
                    existing.len()
                ),
            ));
        }
        let last_seq = match existing.last() {
            Some(p) => magpipe_schemas::io::parquet::read_parquet::<R>(p)
                .map_err(|e| failed(stage, e))?
                .0
                .last()
                .map(|f| f.seq()),
            None => None,
        };
        if let Some(seq) = last_seq {
            tracing::info!(stage, parts = existing.len(), last_seq = seq, "continuing a recording after a restart");
        }
        let first_seq = if resuming {
            std::fs::read_to_string(Self::first_seq_path(dir)).ok().and_then(|t| t.trim().parse().ok())
        } else {
            None
        };
        Ok(Self {
            first_seq,
            stage: stage.into(),
            dir: dir.into(),
            meta,
            part_rows: part_rows.max(1),
            part_time,
            open: None,
            next_part: existing.len() as u32,
            rows: 0,
            parts: Vec::new(),
            last_seq,
            _r: PhantomData,
        })
    }

    /// Which frames a restarted recorder needs: those after its parts, or
    /// from the first frame it ever received (its producer may itself be a
    /// restart that no longer knows where the stream began).
    pub fn resume(&self) -> crate::transport::shm::Resume {
        match (self.last_seq, self.first_seq) {
            (Some(seq), _) => crate::transport::shm::Resume::From(seq + 1),
            (None, Some(first)) => crate::transport::shm::Resume::From(first),
            (None, None) => crate::transport::shm::Resume::FromStreamStart,
        }
    }

    /// Where the `seq` of the first frame received is kept.
    fn first_seq_path(dir: &Path) -> PathBuf {
        dir.join(".first_seq")
    }

    fn close_part(&mut self) -> Result<(), StageError> {
        if let Some((w, partial, _)) = self.open.take() {
            if let Err(e) = w.finish() {
                return Err(self.abandon(&partial, e));
            }
            let done = partial.with_extension("");
            if let Err(e) = std::fs::rename(&partial, &done) {
                return Err(self.abandon(&partial, e));
            }
            self.parts.push(done);
        }
        Ok(())
    }

    /// A part that cannot be completed is removed, so every file left is
    /// readable; the error names it.
    fn abandon(&mut self, partial: &Path, e: impl std::fmt::Display) -> StageError {
        let removed = if std::fs::remove_file(partial).is_ok() { " the unfinished part was removed;" } else { "" };
        failed(
            &self.stage,
            format!("{}: {e};{removed} the parts before it are complete and readable", partial.display()),
        )
    }
}

impl<R: Record> Sink for PartRecorder<R> {
    type In = R;

    fn write(&mut self, mut frames: &[R]) -> Result<(), StageError> {
        if self.first_seq.is_none()
            && let Some(f) = frames.first()
        {
            let path = Self::first_seq_path(&self.dir);
            std::fs::write(&path, f.seq().to_string())
                .map_err(|e| failed(&self.stage, format!("{}: {e}", path.display())))?;
            self.first_seq = Some(f.seq());
        }
        while !frames.is_empty() {
            if self.open.is_none() {
                let path = self.dir.join(format!("part-{:05}.parquet.partial", self.next_part));
                self.next_part += 1;
                let w = match ParquetWriter::<R>::create(&path, &self.meta) {
                    Ok(w) => w,
                    Err(e) => return Err(self.abandon(&path, e)),
                };
                self.open = Some((w, path, std::time::Instant::now()));
            }
            let Some((w, partial, opened)) = self.open.as_mut() else { unreachable!("a part was just opened") };
            let room = (self.part_rows - w.rows()) as usize;
            let (now, later) = frames.split_at(room.min(frames.len()));
            if let Err(e) = w.write(now) {
                let partial = partial.clone();
                self.open = None;
                return Err(self.abandon(&partial, e));
            }
            self.rows += now.len() as u64;
            // A sparse stream (targets) is made durable at once: its rows
            // are few, and a restarted producer could not make them again.
            if w.rows() >= self.part_rows || opened.elapsed() >= self.part_time || !R::CONTIGUOUS_SEQ {
                self.close_part()?;
            }
            frames = later;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), StageError> {
        self.close_part()
    }
}

/// The complete parts of a stream directory, in order.
pub fn existing_parts(dir: &Path) -> Vec<PathBuf> {
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension().is_some_and(|e| e == "parquet")
                && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("part-"))
        })
        .collect();
    parts.sort();
    parts
}

/// Removes parts a killed recorder left open (they have no footer).
pub fn clean_partials(dir: &Path) -> std::io::Result<usize> {
    let mut n = 0;
    for e in std::fs::read_dir(dir)?.flatten() {
        if e.path().extension().is_some_and(|x| x == "partial") {
            tracing::warn!(file = %e.path().display(), "removing a part left open by a killed recorder");
            std::fs::remove_file(e.path())?;
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_schemas::RawFrame;
    use magpipe_schemas::io::parquet::read_parquet;

    #[test]
    fn parts_rotate_and_hold_every_frame() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = PartRecorder::<RawFrame>::new(
            "rec",
            dir.path(),
            FileMeta::new("x"),
            1000,
            std::time::Duration::from_secs(60),
            false,
        )
        .unwrap();
        let frames: Vec<RawFrame> = (0..2500).map(|seq| RawFrame { seq, ..Default::default() }).collect();
        for chunk in frames.chunks(333) {
            rec.write(chunk).unwrap();
        }
        // A killed recorder's open part is not a *.parquet file.
        assert_eq!(existing_parts(dir.path()).len(), 2);
        rec.finish().unwrap();
        let parts = existing_parts(dir.path());
        assert_eq!(parts.len(), 3);
        let seqs: Vec<u64> = parts.iter().flat_map(|p| read_parquet::<RawFrame>(p).unwrap().0).map(|f| f.seq).collect();
        assert_eq!(seqs, (0..2500).collect::<Vec<_>>());
    }
}
