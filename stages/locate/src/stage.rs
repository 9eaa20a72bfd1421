//! The `locate` kind: a target per pass, emitted when the pass ends.

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{Filter, StageError, StageStats};
use magpipe_pipeline::transport::shm::Resume;
use magpipe_schemas::{CorrectedFrame, FrameType, TargetFrame};
use serde::Deserialize;

use crate::{LocateConfig, Locator};

pub static KIND: Kind<LocateParams> = Kind::new(
    "locate",
    "corrected frames → one `target_frame` per pass over a dipole, in the platform frame (no navigation): Euler deconvolution of each pass, from the tensor and the centre field",
    Ports::filter(&[Port::new("corrected", FrameType::Corrected)], &[FrameType::Target]),
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LocateParams {
    /// Normalised source strength that starts a pass, nT/m (default 5).
    pub threshold_nt_per_m: Option<f64>,
}

impl Params for LocateParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        ctx.within_opt("threshold_nt_per_m", self.threshold_nt_per_m, 1e-6, 1e6, "nT/m")
    }
}

fn run(ctx: &StageContext<'_>, p: LocateParams) -> Result<StageStats, StageError> {
    let mut cfg = LocateConfig::default();
    if let Some(t) = p.threshold_nt_per_m {
        cfg.threshold_nt_per_m = t;
    }
    ctx.run_filter(&mut LocateFilter(Locator::new(cfg)), Resume::for_filter())
}

struct LocateFilter(Locator);

impl Filter for LocateFilter {
    type In = CorrectedFrame;
    type Out = TargetFrame;
    fn process(&mut self, input: &[CorrectedFrame], out: &mut Vec<TargetFrame>) -> Result<(), StageError> {
        out.extend(input.iter().flat_map(|f| self.0.push(f)));
        Ok(())
    }
    fn finish(&mut self, out: &mut Vec<TargetFrame>) -> Result<(), StageError> {
        out.extend(self.0.finish());
        let c = self.0.counts();
        tracing::info!(passes = c.passes, not_located = c.passes_not_located, invalid = c.invalid, "locate");
        Ok(())
    }
}
