//! The `correct` kind: every raw frame through the calibration. A new
//! version of the calibration file takes effect at the next batch (a frame
//! boundary; no frame is dropped), and `RUN/STAGE.calibrations.json` says
//! which calibration applied from which `seq`.

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{Filter, StageError, StageStats};
use magpipe_pipeline::transport::shm::Resume;
use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::{CorrectedFrame, FrameType, RawFrame};
use serde::Deserialize;

use crate::{Correction, Level};

pub static KIND: Kind<CorrectParams> = Kind::new(
    "correct",
    "raw frames → corrected frames (`corrected_frame`): calibrated vectors in the platform frame, the field at the array centre, the gradient tensor and its invariants, quality flags; a new version of the calibration file takes effect at the next batch",
    Ports::filter(&[Port::new("raw", FrameType::Raw)], &[FrameType::Corrected]),
    run,
);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LevelName {
    #[default]
    Full,
    Precal,
    Passport,
}

impl From<LevelName> for Level {
    fn from(l: LevelName) -> Self {
        match l {
            LevelName::Full => Level::Full,
            LevelName::Precal => Level::PrecalOnly,
            LevelName::Passport => Level::Passport,
        }
    }
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CorrectParams {
    /// The instrument file, relative to the pipeline file.
    pub instrument: PathBuf,
    /// The calibration file, watched for new versions; needed unless
    /// `level = "passport"`.
    pub calibration: Option<PathBuf>,
    /// What is applied: `full` (the default: pre-calibration, pose and
    /// calibrated positions), `precal` (pre-calibration only, axes taken as
    /// parallel, nominal positions) or `passport` (the data as delivered).
    #[serde(default)]
    pub level: LevelName,
}

impl Params for CorrectParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let inst = ctx.existing("instrument", &self.instrument)?;
        let inst = Instrument::load(&inst).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        match (&self.calibration, self.level) {
            (_, LevelName::Passport) => Ok(()),
            (None, _) => Err(ParamProblem::new(
                "calibration",
                "calibration = \"FILE.toml\" is needed for levels full and precal; run the bench pipeline first to make it",
            )),
            (Some(c), level) => {
                let path = ctx.existing("calibration", c)?;
                let cal = Calibration::load(&path).map_err(|e| ParamProblem::new("calibration", e.to_string()))?;
                Correction::new(&cal, &inst, level.into())
                    .map(drop)
                    .map_err(|e| ParamProblem::new("calibration", e.to_string()))
            }
        }
    }
}

fn run(ctx: &StageContext<'_>, p: CorrectParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let level = Level::from(p.level);
    let calibration = p.calibration.filter(|_| level != Level::Passport).map(|c| ctx.path(&c));
    let correction = match &calibration {
        None => Correction::passport(&inst).map_err(|e| ctx.failed(e))?,
        Some(path) => {
            let cal = Calibration::load(path).map_err(|e| ctx.failed(e))?;
            Correction::new(&cal, &inst, level).map_err(|e| ctx.failed(e))?
        }
    };
    tracing::info!(calibration = %correction.calibration_id, ?level, "correction");
    if !correction.left_out.is_empty() {
        tracing::info!(
            "the calibration covers only some sensors: {} left out of every frame (NaN)",
            correction.left_out.join(", ")
        );
    }
    let watch = calibration.map(|path| CalibrationWatch::new(path, inst.clone(), level));
    let mut filter = CorrectFilter {
        stage: ctx.name().to_string(),
        correction,
        watch,
        log_path: ctx.run_dir.join(format!("{}.calibrations.json", ctx.name())),
        applied: Vec::new(),
    };
    ctx.run_filter(&mut filter, Resume::for_filter())
}

/// The calibration file of a `correct` stage, watched for a new version.
struct CalibrationWatch {
    path: PathBuf,
    instrument: Instrument,
    level: Level,
    modified: Option<std::time::SystemTime>,
    last_check: std::time::Instant,
}

impl CalibrationWatch {
    /// How often the file's modification time is looked at.
    const EVERY: std::time::Duration = std::time::Duration::from_millis(200);

    fn new(path: PathBuf, instrument: Instrument, level: Level) -> Self {
        let modified = std::fs::metadata(&path).and_then(|m| m.modified()).ok();
        Self { path, instrument, level, modified, last_check: std::time::Instant::now() }
    }

    /// A new correction when the file changed and the new version is valid;
    /// an invalid one is logged and the current calibration stays.
    fn poll(&mut self) -> Option<Correction> {
        if self.last_check.elapsed() < Self::EVERY {
            return None;
        }
        self.last_check = std::time::Instant::now();
        let modified = std::fs::metadata(&self.path).and_then(|m| m.modified()).ok();
        if modified == self.modified {
            return None;
        }
        self.modified = modified;
        let loaded = Calibration::load(&self.path)
            .map_err(|e| e.to_string())
            .and_then(|c| Correction::new(&c, &self.instrument, self.level).map_err(|e| e.to_string()));
        match loaded {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!(file = %self.path.display(), "new calibration refused, the current one stays: {e}");
                None
            }
        }
    }
}

struct CorrectFilter {
    stage: String,
    correction: Correction,
    watch: Option<CalibrationWatch>,
    log_path: PathBuf,
    /// `(first seq, calibration id)`.
    applied: Vec<(u64, String)>,
}

impl CorrectFilter {
    fn record(&mut self, seq: u64) -> Result<(), StageError> {
        self.applied.push((seq, self.correction.calibration_id.clone()));
        tracing::info!(seq, calibration = %self.correction.calibration_id, "calibration applies from this frame");
        let json = serde_json::json!(
            self.applied
                .iter()
                .map(|(s, id)| serde_json::json!({ "from_seq": s, "calibration_id": id }))
                .collect::<Vec<_>>()
        );
        let tmp = self.log_path.with_extension("json.partial");
        std::fs::write(&tmp, format!("{json:#}\n"))
            .and_then(|_| std::fs::rename(&tmp, &self.log_path))
            .map_err(|e| StageError::failed(self.stage.clone(), format!("{}: {e}", self.log_path.display())))
    }
}

impl Filter for CorrectFilter {
    type In = RawFrame;
    type Out = CorrectedFrame;
    const ONE_TO_ONE: bool = true;
    fn process(&mut self, input: &[RawFrame], out: &mut Vec<CorrectedFrame>) -> Result<(), StageError> {
        let start = out.len();
        out.resize(start + input.len(), CorrectedFrame::default());
        self.process_into(input, &mut out[start..])
    }
    fn process_into(&mut self, input: &[RawFrame], out: &mut [CorrectedFrame]) -> Result<(), StageError> {
        let Some(first) = input.first() else { return Ok(()) };
        if let Some(next) = self.watch.as_mut().and_then(CalibrationWatch::poll) {
            self.correction = next;
            self.record(first.seq)?;
        } else if self.applied.is_empty() {
            self.record(first.seq)?;
        }
        self.correction.apply_slice(input, out);
        Ok(())
    }
}
