//! Writing a simulated session to a directory:
//!
//! ```text
//! DIR/raw.parquet           raw frames (the instrument's stream), all phases
//! DIR/truth_frames.parquet  per-frame ground truth, same seq
//! DIR/truth.toml            the true calibration (calibration-file format)
//! DIR/instrument.toml       the instrument description used
//! DIR/scenario.toml         the scenario used
//! DIR/raw.csv               (with `csv = true`) the raw frames as CSV
//! ```

use std::path::{Path, PathBuf};

use magpipe_schemas::frame::Phase;
use magpipe_schemas::io::csv::{frame_line, header_line};
use magpipe_schemas::io::parquet::ParquetWriter;
use magpipe_schemas::{FileMeta, RawFrame, TruthFrame};

use crate::{Twin, TwinError};

/// What a simulation wrote.
#[derive(Debug, Clone, Default)]
pub struct SessionSummary {
    pub dir: PathBuf,
    pub frames: u64,
    /// Frames per phase, in [`Phase::ALL`] order.
    pub frames_per_phase: [u64; 4],
    pub saturated_frames: u64,
}

#[derive(Debug, Clone, Copy, Default)]
pub struct WriteOptions {
    pub csv: bool,
}

/// Simulates `twin` into `dir` (created if needed); `on_frames` hears the
/// count written so far after each chunk (a progress bar).
pub fn write_session(
    twin: &Twin,
    dir: &Path,
    opts: WriteOptions,
    mut on_frames: impl FnMut(u64),
) -> Result<SessionSummary, TwinError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| TwinError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let loaded = &twin.loaded;
    let meta = FileMeta::new(&loaded.instrument.id)
        .with("scenario", &loaded.scenario.name)
        .with("scenario_sha256", &loaded.scenario_sha256)
        .with("instrument_sha256", &loaded.instrument_sha256)
        .with("seed", loaded.scenario.seed.to_string())
        .with("rate_hz", loaded.scenario.rate_hz.to_string())
        .with("source", "magpipe simulate");
    let mut raw_w = ParquetWriter::<RawFrame>::create(&dir.join("raw.parquet"), &meta)?;
    let mut truth_w = ParquetWriter::<TruthFrame>::create(&dir.join("truth_frames.parquet"), &meta)?;
    let csv_path = dir.join("raw.csv");
    let mut csv = if opts.csv {
        use std::io::Write;
        let mut w = std::io::BufWriter::new(std::fs::File::create(&csv_path).map_err(io(&csv_path))?);
        writeln!(w, "{}", header_line::<RawFrame>()).map_err(io(&csv_path))?;
        Some(w)
    } else {
        None
    };
    let mut summary = SessionSummary { dir: dir.to_path_buf(), ..Default::default() };
    twin.generate(8192, |raw: &[RawFrame], truth: &[TruthFrame]| -> Result<(), TwinError> {
        raw_w.write(raw)?;
        truth_w.write(truth)?;
        if let Some(w) = csv.as_mut() {
            use std::io::Write;
            for f in raw {
                writeln!(w, "{}", frame_line(f)).map_err(io(&csv_path))?;
            }
        }
        for f in raw {
            let p = f.phase().unwrap_or(Phase::Idle);
            summary.frames_per_phase[p as usize] += 1;
            summary.saturated_frames += u64::from(f.flags & 0xf != 0);
        }
        summary.frames += raw.len() as u64;
        on_frames(summary.frames);
        Ok(())
    })?;
    raw_w.finish()?;
    truth_w.finish()?;
    if let Some(mut w) = csv {
        use std::io::Write;
        w.flush().map_err(io(&csv_path))?;
    }
    twin.truth_calibration().save(&dir.join("truth.toml"))?;
    let to = dir.join("instrument.toml");
    let text = std::fs::read_to_string(&loaded.instrument_path).map_err(io(&loaded.instrument_path))?;
    // A file on a base is written resolved: no base file lies beside the copy.
    let on_base = text.parse::<toml::Table>().is_ok_and(|t| t.contains_key("base"));
    std::fs::write(&to, if on_base { loaded.instrument.to_toml() } else { text }).map_err(io(&to))?;
    // The copy points at the instrument file beside it, so the directory is self-contained.
    let mut scenario = loaded.scenario.clone();
    scenario.instrument = "instrument.toml".into();
    let to = dir.join("scenario.toml");
    std::fs::write(&to, toml::to_string_pretty(&scenario).unwrap_or_default()).map_err(io(&to))?;
    Ok(summary)
}
