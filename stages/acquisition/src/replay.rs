//! The `replay` kind: a recorded stream as a source, at full speed or at
//! the recorded rate, read a record batch at a time.

use std::path::{Path, PathBuf};

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use magpipe_schemas::io::Absent;
use magpipe_schemas::io::parquet::ParquetFrames;
use magpipe_schemas::{FrameType, RawFrame, SchemaError};
use serde::Deserialize;

pub static KIND: Kind<ReplayParams> = Kind::new(
    "replay",
    "a recorded stream (Parquet, CSV, or a stream directory of parts) as a source, read a record batch at a time",
    Ports::source(&[FrameType::Raw]),
    run,
);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Rate {
    /// As fast as the consumers take the frames.
    #[default]
    Full,
    /// At the recording's own clock (`t_s`), times `speed`.
    Recorded,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReplayParams {
    /// A Parquet or CSV file, or a recorded stream's directory of parts,
    /// relative to the pipeline file.
    pub file: PathBuf,
    /// As fast as the consumers take the frames (`full`, the default), or
    /// at the recording's own clock (`recorded`).
    #[serde(default)]
    pub rate: Rate,
    /// Factor on the recorded rate with `rate = "recorded"` (default 1).
    pub speed: Option<f64>,
}

impl Params for ReplayParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        ctx.existing("file", &self.file)?;
        ctx.within_opt("speed", self.speed, 1e-6, 1e6, "(a factor on the recorded rate)")
    }
}

fn run(ctx: &StageContext<'_>, p: ReplayParams) -> Result<StageStats, StageError> {
    let mut src = ReplaySource::open(&ctx.path(&p.file), p.rate, p.speed.unwrap_or(1.0)).map_err(|e| ctx.failed(e))?;
    ctx.run_source(&mut src)
}

/// A recorded stream replayed at full speed or at the recorded rate (`t_s`),
/// read a record batch at a time: memory does not grow with the file.
struct ReplaySource {
    /// Files still to read (one file, or a stream directory's parts).
    files: std::collections::VecDeque<PathBuf>,
    reader: Option<magpipe_schemas::io::parquet::ParquetFrames<RawFrame>>,
    /// Frames read and not yet sent.
    buf: Vec<RawFrame>,
    pos: usize,
    /// Start of a paced replay, its speed relative to the recording, and
    /// the recording's first `t_s`.
    paced: Option<(std::time::Instant, f64)>,
    first_t_s: Option<f64>,
    total: u64,
}

impl ReplaySource {
    fn open(path: &Path, rate: Rate, speed: f64) -> Result<Self, SchemaError> {
        let files: std::collections::VecDeque<PathBuf> = if path.is_dir() {
            let parts = magpipe_pipeline::recorder::existing_parts(path);
            if parts.is_empty() {
                return Err(SchemaError::Invalid {
                    path: path.to_path_buf(),
                    field: "file".into(),
                    message: "no part-*.parquet files to replay".into(),
                });
            }
            parts.into()
        } else {
            [path.to_path_buf()].into()
        };
        let paced = match rate {
            Rate::Full => None,
            Rate::Recorded => Some((std::time::Instant::now(), speed)),
        };
        let mut total = 0;
        let mut buf = Vec::new();
        for f in &files {
            match f.extension().and_then(|e| e.to_str()) {
                // CSV has no footer to count from: a CSV replay is read whole.
                Some("csv") => {
                    let defaulted;
                    (buf, defaulted) = magpipe_schemas::io::csv::read_csv_with::<RawFrame>(f, Absent::Default)?;
                    crate::log_defaulted(f, &defaulted);
                    total += buf.len() as u64;
                }
                _ => {
                    let r = ParquetFrames::<RawFrame>::open_with(f, Absent::Default)?;
                    crate::log_defaulted(f, r.defaulted());
                    total += r.total_rows;
                }
            }
        }
        let files = if buf.is_empty() { files } else { Default::default() };
        Ok(Self { files, reader: None, buf, pos: 0, paced, first_t_s: None, total })
    }

    /// Refills `buf` from the files; `false` when they are exhausted.
    fn refill(&mut self) -> Result<bool, StageError> {
        let failed = |e: magpipe_schemas::SchemaError| StageError::failed("replay", e);
        self.buf.clear();
        self.pos = 0;
        loop {
            if let Some(r) = self.reader.as_mut() {
                if r.next_chunk(&mut self.buf).map_err(failed)? {
                    return Ok(true);
                }
                self.reader = None;
            }
            let Some(next) = self.files.pop_front() else { return Ok(false) };
            self.reader = Some(ParquetFrames::open_with(&next, Absent::Default).map_err(failed)?);
        }
    }
}

impl Source for ReplaySource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        if self.pos == self.buf.len() && !self.refill()? {
            return Ok(false);
        }
        let end = (self.pos + 256).min(self.buf.len());
        let batch = &self.buf[self.pos..end];
        let first = *self.first_t_s.get_or_insert(batch[0].t_s);
        if let (Some((start, speed)), Some(last)) = (self.paced, batch.last()) {
            // Hold each batch until the recording's clock reaches its last frame.
            let due = std::time::Duration::from_secs_f64(((last.t_s - first) / speed).clamp(0.0, 1e9));
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        out.extend_from_slice(batch);
        self.pos = end;
        Ok(true)
    }

    fn total_frames(&self) -> Option<u64> {
        Some(self.total)
    }
}
