//! The `simulate` kind: the digital twin as a live source of raw frames.

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use magpipe_schemas::{FrameType, RawFrame, TruthFrame};
use serde::Deserialize;

use crate::{Scenario, Twin};

pub static KIND: Kind<SimulateParams> = Kind::new(
    "simulate",
    "the digital twin as a live source; params: scenario = \"FILE.toml\", optional seed, optional phases = [\"precal\", \"bench\", \"survey\"] (a subset)",
    Ports::source(&[FrameType::Raw]),
    run,
);

/// The session phases the twin can simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SimPhase {
    Precal,
    Bench,
    Survey,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateParams {
    /// The scenario file, relative to the pipeline file.
    pub scenario: PathBuf,
    /// Overrides the scenario's seed.
    pub seed: Option<u64>,
    /// Simulate only these parts of the session (default: all the scenario has).
    pub phases: Option<Vec<SimPhase>>,
}

impl Params for SimulateParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("scenario", &self.scenario)?;
        Scenario::load(&path).map(drop).map_err(|e| ParamProblem::new("scenario", e.to_string()))
    }
}

fn run(ctx: &StageContext<'_>, p: SimulateParams) -> Result<StageStats, StageError> {
    let mut loaded = Scenario::load(&ctx.path(&p.scenario)).map_err(|e| ctx.failed(e))?;
    if let Some(seed) = p.seed {
        loaded.scenario.seed = seed;
    }
    if let Some(want) = &p.phases {
        let sc = &mut loaded.scenario;
        if !want.contains(&SimPhase::Precal) {
            sc.precal = None;
        }
        if !want.contains(&SimPhase::Bench) {
            sc.bench = None;
        }
        if !want.contains(&SimPhase::Survey) {
            sc.survey = None;
        }
    }
    let twin = Twin::new(loaded).map_err(|e| ctx.failed(e))?;
    ctx.run_source(&mut SimSource::start(twin))
}

/// The twin as a pull source: it generates in a thread, a bounded channel
/// keeps memory flat however long the session.
struct SimSource {
    rx: crossbeam_channel::Receiver<Vec<RawFrame>>,
    total: u64,
}

impl SimSource {
    fn start(twin: Twin) -> Self {
        let total = twin.frame_count();
        let (tx, rx) = crossbeam_channel::bounded(4);
        std::thread::spawn(move || {
            let _ = twin.generate(4096, |raw: &[RawFrame], _: &[TruthFrame]| tx.send(raw.to_vec()));
        });
        Self { rx, total }
    }
}

impl Source for SimSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        match self.rx.recv() {
            Ok(batch) => {
                out.extend_from_slice(&batch);
                Ok(true)
            }
            Err(_) => Ok(false),
        }
    }

    fn total_frames(&self) -> Option<u64> {
        Some(self.total)
    }
}
