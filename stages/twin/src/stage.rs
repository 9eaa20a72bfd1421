//! The `simulate` kind: the digital twin as a live source of raw frames.

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Ports, StageContext};
use magpipe_pipeline::stage::{Source, StageError, StageStats};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::ShmSender;
use magpipe_schemas::{FrameType, NavFrame, RawFrame, TruthFrame};
use serde::Deserialize;

use crate::navigation::NavigationSimulator;
use crate::{Scenario, Twin};

pub static KIND: Kind<SimulateParams> = Kind::new(
    "simulate",
    "the digital twin as a live source of raw frames and, as a second output, its GNSS/INS (`nav_frame`, the scenario's `[survey.navigation]`)",
    Ports::source(&[FrameType::Raw, FrameType::Nav]),
    run,
);

/// The session phases the twin can simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SimPhase {
    Precal,
    Bench,
    Survey,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimulateParams {
    /// The scenario file, relative to the pipeline file.
    pub scenario: PathBuf,
    /// Overrides the scenario's seed.
    pub seed: Option<u64>,
    /// Simulate only these parts of the session, a list (default: all the
    /// scenario has).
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
    let mut nav = ctx.output_at::<NavFrame>(1)?;
    let navigation = match &nav {
        Some(_) => Some(NavigationSimulator::new(&twin).ok_or_else(|| {
            ctx.failed("has a navigation output, but the scenario's [survey] has no [survey.navigation] (or the survey phase is not simulated)")
        })?),
        None => None,
    };
    if let Some(o) = nav.as_mut() {
        o.connect(ctx.opts.consumers.get(1).copied().unwrap_or(1), ctx.opts.connect_timeout)?;
    }
    let mut source = SimSource::start(twin, navigation, nav);
    let mut stats = ctx.run_source_outputs(&mut source, 0..1)?;
    if let Some(o) = source.nav.as_mut() {
        o.await_consumers()?;
        stats.sent[1] = source.nav_sent;
    }
    Ok(stats)
}

/// The twin as a pull source: it generates in a thread, a bounded channel
/// keeps memory flat however long the session. The navigation rows of each
/// chunk go out on their own stream before its raw frames.
struct SimSource {
    rx: crossbeam_channel::Receiver<(Vec<RawFrame>, Vec<NavFrame>)>,
    total: u64,
    nav: Option<ShmSender<NavFrame>>,
    nav_sent: u64,
}

impl SimSource {
    fn start(twin: Twin, mut navigation: Option<NavigationSimulator>, nav: Option<ShmSender<NavFrame>>) -> Self {
        let total = twin.frame_count();
        let (tx, rx) = crossbeam_channel::bounded(4);
        std::thread::spawn(move || {
            let _ = twin.generate(4096, |raw: &[RawFrame], truth: &[TruthFrame]| {
                let rows = navigation.as_mut().map(|n| n.rows(truth)).unwrap_or_default();
                tx.send((raw.to_vec(), rows))
            });
        });
        Self { rx, total, nav, nav_sent: 0 }
    }
}

impl Source for SimSource {
    type Out = RawFrame;
    fn next_batch(&mut self, out: &mut Vec<RawFrame>) -> Result<bool, StageError> {
        match self.rx.recv() {
            Ok((batch, rows)) => {
                if let Some(o) = self.nav.as_mut()
                    && !rows.is_empty()
                {
                    o.send(&rows)?;
                    self.nav_sent += rows.len() as u64;
                }
                out.extend_from_slice(&batch);
                Ok(true)
            }
            Err(_) => Ok(false),
        }
    }

    fn total_frames(&self) -> Option<u64> {
        Some(self.total)
    }

    /// The navigation ends with the raw frames (`georeference` reads both,
    /// and `correct`, whose end the runner awaits, waits for it).
    fn ending(&mut self) -> Result<(), StageError> {
        match self.nav.as_mut() {
            Some(o) => Ok(o.end()?),
            None => Ok(()),
        }
    }
}
