//! The `calibrate` kind: the three calibration stages as one sink. The
//! pre-calibration and the bench reduction accumulate as frames arrive, the
//! rest runs at the end of the stream, and the calibration file is written
//! only from a whole session.

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Sink, StageError, StageStats};
use magpipe_pipeline::transport::shm::Resume;
use magpipe_relative_pose::bench_fit::Variant;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::{FrameType, RawFrame};
use serde::Deserialize;

use crate::{CalibrateOptions, Calibrator, ReferenceChoice};

pub static KIND: Kind<CalibrateParams> = Kind::new(
    "calibrate",
    "runs the three calibration stages on the stream (pre-calibration, base locator, relative pose) and writes the calibration file at its end; params: instrument = \"FILE.toml\", out = \"calibration.toml\" (in the run directory), optional reference = \"scalar\" (default) or a magnitude in nT, variant = \"6+sweep\" | \"12\" | \"9\" | \"6\" | \"3\"",
    Ports::sink(&[FrameType::Raw]),
    run,
);

/// `reference = "scalar"` or a field magnitude in nT.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum ReferenceParam {
    Named(String),
    MagnitudeNt(f64),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    /// The instrument file, relative to the pipeline file.
    pub instrument: PathBuf,
    /// The calibration file to write, relative to the run directory.
    pub out: PathBuf,
    pub reference: Option<ReferenceParam>,
    /// The pose variant to apply (method.md §6).
    pub variant: Option<String>,
}

impl CalibrateParams {
    fn options(&self) -> Result<CalibrateOptions, ParamProblem> {
        let mut opts = CalibrateOptions::default();
        if let Some(v) = &self.variant {
            opts.pose_variant = Some(Variant::from_name(v).ok_or_else(|| {
                ParamProblem::new(
                    "variant",
                    format!("variant = \"{v}\": use \"3\", \"6\", \"9\", \"12\" or \"6+sweep\""),
                )
            })?);
        }
        match &self.reference {
            None => {}
            Some(ReferenceParam::Named(s)) if s == "scalar" => {}
            Some(ReferenceParam::MagnitudeNt(m)) if m.is_finite() && (1.0..=1e7).contains(m) => {
                opts.reference = ReferenceChoice::Fixed(*m)
            }
            Some(r) => {
                let given = match r {
                    ReferenceParam::Named(s) => format!("\"{s}\""),
                    ReferenceParam::MagnitudeNt(m) => m.to_string(),
                };
                return Err(ParamProblem::new(
                    "reference",
                    format!("reference = {given}: give \"scalar\" or a field magnitude in nT (1..=1e7)"),
                ));
            }
        }
        Ok(opts)
    }
}

impl Params for CalibrateParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        let inst = Instrument::load(&path).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        Calibrator::new(inst, self.options()?).map(drop).map_err(|e| ParamProblem::new("instrument", e.to_string()))
    }
}

fn run(ctx: &StageContext<'_>, p: CalibrateParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let opts = p.options().map_err(|e| ctx.failed(e.message))?;
    let mut sink = CalibrateSink {
        stage: ctx.name().to_string(),
        calibrator: Some(Calibrator::new(inst, opts).map_err(|e| ctx.failed(e))?),
        // Beside the recordings.
        out: ctx.run_dir.join(&p.out),
        source: format!("magpipe run {} (stage {})", ctx.pipeline.path.display(), ctx.name()),
    };
    // It accumulates over the whole stream: a restart needs all of it.
    ctx.run_sink(&mut sink, Resume::FromStreamStart)
}

struct CalibrateSink {
    stage: String,
    calibrator: Option<Calibrator>,
    out: PathBuf,
    source: String,
}

impl Sink for CalibrateSink {
    type In = RawFrame;
    fn write(&mut self, frames: &[RawFrame]) -> Result<(), StageError> {
        if let Some(c) = self.calibrator.as_mut() {
            frames.iter().for_each(|f| c.push(f));
        }
        Ok(())
    }
    fn interrupted(&mut self) -> Result<(), StageError> {
        tracing::warn!(stage = %self.stage, "the stream stopped before its end: no calibration is written from part of a session");
        self.calibrator = None;
        Ok(())
    }
    fn finish(&mut self) -> Result<(), StageError> {
        let failed = |message: String| StageError::Failed { stage: self.stage.clone(), message };
        let Some(c) = self.calibrator.take() else { return Ok(()) };
        let provenance = magpipe_schemas::calibration::Provenance {
            software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
            created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
            source: self.source.clone(),
            inputs_sha256: Default::default(),
        };
        let mut report = c.finish(provenance).map_err(|e| failed(e.to_string()))?;
        report.calibration.save(&self.out).map_err(|e| failed(e.to_string()))?;
        tracing::info!(id = %report.calibration.id, out = %self.out.display(), "calibration written");
        eprint!("{}", crate::summary(&report));
        Ok(())
    }
}
