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
//!
//! A power cut takes more: every process at once, and whatever the kernel
//! had not yet written. So a closed part is synced before its rename and
//! the rename before the part's journal is removed, and the open part's
//! frames go to its journal too ([`crate::journal`]), synced every
//! `sync_seconds`; [`salvage`] (`magpipe recover`) turns what a power cut
//! left of a journal into its part.

use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use magpipe_schemas::io::parquet::ParquetWriter;
use magpipe_schemas::{FileMeta, Record};

use crate::frames::{Frame, FrameVisitor, with_frame_type};
use crate::journal::{Journal, JournalError};
use crate::stage::{Sink, StageError};

/// The open part: its Parquet writer and its journal.
struct OpenPart<R: Record> {
    writer: ParquetWriter<R>,
    partial: PathBuf,
    journal: PathBuf,
    journal_file: Journal,
    opened: Instant,
}

pub struct PartRecorder<R: Record> {
    stage: String,
    dir: PathBuf,
    meta: FileMeta,
    part_rows: u64,
    part_time: Duration,
    open: Option<OpenPart<R>>,
    syncer: Syncer,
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
    StageError::failed(stage, e.to_string())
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
        part_time: Duration,
        sync_every: Duration,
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
            syncer: Syncer::start(sync_every),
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
        if let Some(OpenPart { writer, partial, journal, .. }) = self.open.take() {
            self.syncer.follow(None);
            if let Err(e) = writer.finish() {
                return Err(self.abandon(&partial, &journal, e));
            }
            let done = partial.with_extension("");
            if let Err(e) = std::fs::rename(&partial, &done).and_then(|()| sync_dir(&self.dir)) {
                return Err(self.abandon(&partial, &journal, format!("{}: {e}", done.display())));
            }
            // Only now that the part is on the disk under its name.
            std::fs::remove_file(&journal).map_err(|e| failed(&self.stage, format!("{}: {e}", journal.display())))?;
            self.parts.push(done);
        }
        Ok(())
    }

    fn open_part(&mut self) -> Result<(), StageError> {
        let partial = self.dir.join(format!("part-{:05}.parquet.partial", self.next_part));
        let journal = partial.with_extension("").with_extension("journal");
        self.next_part += 1;
        let journal_file = Journal::create::<R>(&journal, &self.meta).map_err(|e| failed(&self.stage, e))?;
        let sync_handle = journal_file.sync_handle().map_err(|e| failed(&self.stage, e))?;
        // The journal's name, too, must outlive a power cut.
        sync_dir(&self.dir).map_err(|e| failed(&self.stage, format!("{}: {e}", self.dir.display())))?;
        let writer = ParquetWriter::<R>::create(&partial, &self.meta);
        let open = match writer {
            Ok(writer) => OpenPart { writer, partial, journal, journal_file, opened: Instant::now() },
            Err(e) => return Err(self.abandon(&partial, &journal, e)),
        };
        self.syncer.follow(Some(sync_handle));
        self.open = Some(open);
        Ok(())
    }

    /// A part that cannot be completed is removed with its journal, so
    /// every file left is readable; the error names it.
    fn abandon(&mut self, partial: &Path, journal: &Path, e: impl std::fmt::Display) -> StageError {
        self.syncer.follow(None);
        let _ = std::fs::remove_file(journal);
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
                self.open_part()?;
            }
            let Some(open) = self.open.as_mut() else { unreachable!("a part was just opened") };
            let room = (self.part_rows - open.writer.rows()) as usize;
            let (now, later) = frames.split_at(room.min(frames.len()));
            let journaled = self.syncer.failure().map_or_else(
                || open.journal_file.append(now).map_err(|e| e.to_string()).inspect(|()| self.syncer.mark_dirty()),
                Err,
            );
            if let Err(e) = open.writer.write(now).map_err(|e| e.to_string()).and(journaled) {
                let (partial, journal) = (open.partial.clone(), open.journal.clone());
                self.open = None;
                return Err(self.abandon(&partial, &journal, e));
            }
            self.rows += now.len() as u64;
            // A sparse stream (targets) is made durable at once: its rows
            // are few, and a restarted producer could not make them again.
            let (rows, opened) = (open.writer.rows(), open.opened);
            if rows >= self.part_rows || opened.elapsed() >= self.part_time || !R::CONTIGUOUS_SEQ {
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

/// Removes parts a killed recorder left open (they have no footer) and
/// their journals: its producer replays what they held.
pub fn clean_partials(dir: &Path) -> std::io::Result<usize> {
    let mut n = 0;
    for e in std::fs::read_dir(dir)?.flatten() {
        if e.path().extension().is_some_and(|x| x == "partial" || x == "journal") {
            tracing::warn!(file = %e.path().display(), "removing a part left open by a killed recorder");
            std::fs::remove_file(e.path())?;
            n += 1;
        }
    }
    Ok(n)
}

/// Makes a rename or removal in `dir` survive a power cut.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// Syncs the open part's journal every `sync_seconds` from a thread of its
/// own, so the bound holds however rarely frames arrive, and without
/// holding up the writes (it syncs a handle of its own on the same file);
/// a failed sync fails the next write.
struct Syncer {
    /// The open journal's handle (`None` between parts).
    handle: Arc<Mutex<Option<std::fs::File>>>,
    /// The first failure to sync; never held during a sync.
    error: Arc<Mutex<Option<String>>>,
    dirty: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
}

impl Syncer {
    fn start(every: Duration) -> Self {
        let me = Self {
            handle: Arc::new(Mutex::new(None)),
            error: Arc::new(Mutex::new(None)),
            dirty: Arc::new(AtomicBool::new(false)),
            stop: Arc::new(AtomicBool::new(false)),
        };
        let (handle, error, dirty, halt) = (me.handle.clone(), me.error.clone(), me.dirty.clone(), me.stop.clone());
        let every = every.max(Duration::from_millis(1));
        std::thread::spawn(move || {
            while !halt.load(Ordering::Relaxed) {
                std::thread::sleep(every);
                // Cleared before the sync: what comes during it is synced next time.
                if dirty.swap(false, Ordering::AcqRel) {
                    let synced =
                        handle.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(std::fs::File::sync_data);
                    if let Some(Err(e)) = synced {
                        let mut err = error.lock().unwrap_or_else(|e| e.into_inner());
                        err.get_or_insert_with(|| format!("syncing the journal: {e}"));
                    }
                }
            }
        });
        me
    }

    /// The journal to sync from now on (`None`: the part was closed).
    fn follow(&self, handle: Option<std::fs::File>) {
        *self.handle.lock().unwrap_or_else(|e| e.into_inner()) = handle;
        self.dirty.store(false, Ordering::Release);
    }

    fn mark_dirty(&self) {
        self.dirty.store(true, Ordering::Release);
    }

    /// Why the last sync failed, once.
    fn failure(&self) -> Option<String> {
        self.error.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

impl Drop for Syncer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// What [`salvage`] made of a stream directory.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Salvaged {
    /// Parts written from journals, and their rows.
    pub parts: Vec<(PathBuf, u64)>,
    /// Bytes at journals' ends that were no whole batch (a power cut's torn
    /// tail): frames the recorder had not yet synced.
    pub torn_bytes: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum SalvageError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// Turns the journals a power cut left in the stream directory `dir` into
/// the parts they stood for (every whole batch, synced), and removes the
/// unfinished Parquet files: afterwards every file there is readable. A
/// journal whose part was already closed is removed.
pub fn salvage(dir: &Path) -> Result<Salvaged, SalvageError> {
    let mut journals: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "journal"))
        .collect();
    journals.sort();
    let mut out = Salvaged::default();
    for journal in journals {
        let part = journal.with_extension("parquet");
        if !part.exists() {
            let schema = match crate::journal::header(&journal) {
                Ok(h) => h.schema,
                // Created but never written: it held no frame.
                Err(JournalError::Format { .. }) => {
                    std::fs::remove_file(&journal).map_err(io(&journal))?;
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            let Some(t) = magpipe_schemas::FrameType::from_schema_name(&schema) else {
                return Err(SalvageError::Write { path: journal, message: format!("unknown frame type `{schema}`") });
            };
            let (rows, torn) = with_frame_type(t, Rebuild { journal: &journal, part: &part })?;
            out.torn_bytes += torn;
            if rows > 0 {
                out.parts.push((part, rows));
            }
        }
        std::fs::remove_file(&journal).map_err(io(&journal))?;
    }
    for e in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
        if e.path().extension().is_some_and(|x| x == "partial" || x == "salvage") {
            std::fs::remove_file(e.path()).map_err(io(&e.path()))?;
        }
    }
    sync_dir(dir).map_err(io(dir))?;
    Ok(out)
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SalvageError + '_ {
    move |source| SalvageError::Io { path: path.to_path_buf(), source }
}

/// Writes the part a journal stood for: `(rows, torn bytes)`.
struct Rebuild<'a> {
    journal: &'a Path,
    part: &'a Path,
}

impl FrameVisitor for Rebuild<'_> {
    type Output = Result<(u64, u64), SalvageError>;
    fn visit<T: Frame>(self) -> Self::Output {
        let read = crate::journal::read::<T>(self.journal)?;
        if read.frames.is_empty() {
            return Ok((0, read.torn_bytes));
        }
        let partial = self.part.with_extension("parquet.salvage");
        let write =
            |e: magpipe_schemas::SchemaError| SalvageError::Write { path: partial.clone(), message: e.to_string() };
        let meta = read.header.meta().with("salvaged_from", "journal");
        magpipe_schemas::io::parquet::write_parquet(&partial, &read.frames, &meta).map_err(write)?;
        std::fs::rename(&partial, self.part)
            .map_err(|source| SalvageError::Io { path: self.part.to_path_buf(), source })?;
        Ok((read.frames.len() as u64, read.torn_bytes))
    }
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
            Duration::from_secs(60),
            Duration::from_secs(1),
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
