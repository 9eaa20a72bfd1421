//! The `precal` kind: raw frames in; out, every frame with each sensor's
//! pre-calibrated vector (`precalibrated`, from the end of the sweep on) and
//! the sweep's solution (`precal`, one row per sensor, sent once it exists).
//! Its state depends on the whole sweep: a restart reads its input back from
//! the recording ([`Resume::FromStreamStart`]).

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{Filter, StageError, StageStats};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::{Resume, ShmSender};
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::solution::PrecalRow;
use magpipe_schemas::{FrameType, PrecalibratedFrame, RawFrame};
use serde::Deserialize;

use crate::stream::{PrecalStream, Pushed};
use crate::{PrecalConfig, Reference};

pub static KIND: Kind<PrecalParams> = Kind::new(
    "precal",
    "stage 1 (§4): raw frames → `precalibrated_frame` (each sensor's vector after its pre-calibration, `|C| − T`; the sweep's frames once its solution exists) and `precal_solution` (one row per sensor)",
    Ports {
        inputs: &[Port::new("raw", FrameType::Raw)],
        outputs: &[FrameType::Precalibrated, FrameType::PrecalSolution],
        min_outputs: 2,
        any_type: false,
    },
    run,
);

/// `reference = "scalar"` or a field magnitude in nT.
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum ReferenceParam {
    Named(String),
    MagnitudeNt(f64),
}

impl ReferenceParam {
    /// The reference it names, or the refusal.
    pub fn reference(param: Option<&Self>) -> Result<Reference, ParamProblem> {
        match param {
            None => Ok(Reference::Scalar),
            Some(ReferenceParam::Named(s)) if s == "scalar" => Ok(Reference::Scalar),
            Some(ReferenceParam::MagnitudeNt(m)) if m.is_finite() && (1.0..=1e7).contains(m) => {
                Ok(Reference::Fixed { magnitude_nt: *m })
            }
            Some(r) => {
                let given = match r {
                    ReferenceParam::Named(s) => format!("\"{s}\""),
                    ReferenceParam::MagnitudeNt(m) => m.to_string(),
                };
                Err(ParamProblem::new(
                    "reference",
                    format!("reference = {given}: give \"scalar\" or a field magnitude in nT (1..=1e7)"),
                ))
            }
        }
    }
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PrecalParams {
    /// The instrument file, relative to the pipeline file.
    pub instrument: PathBuf,
    /// The magnitude each sensor is fitted to (eq. 13): `"scalar"` (the
    /// default), the scalar magnetometer's readings, or a field magnitude
    /// in nT.
    pub reference: Option<ReferenceParam>,
    /// Ids of the instrument's sensors to pre-calibrate, a list (default:
    /// all; one sensor of a live stream); the others stay NaN in the
    /// pre-calibrated frames and have no row.
    pub sensors: Option<Vec<String>>,
}

impl PrecalParams {
    /// `(slot, id)` of each sensor to pre-calibrate, or the id not in the
    /// instrument.
    fn slots(&self, inst: &Instrument) -> Result<Vec<(usize, String)>, ParamProblem> {
        let all: Vec<(usize, String)> = inst.sensors.iter().map(|s| s.id.clone()).enumerate().collect();
        let Some(wanted) = &self.sensors else { return Ok(all) };
        if wanted.is_empty() {
            return Err(ParamProblem::new("sensors", "name at least one sensor, or leave `sensors` out for all"));
        }
        wanted
            .iter()
            .map(|id| {
                all.iter().find(|(_, a)| a == id).cloned().ok_or_else(|| {
                    let ids: Vec<&str> = all.iter().map(|(_, a)| a.as_str()).collect();
                    ParamProblem::new(
                        "sensors",
                        format!("`{id}` is not a sensor of the instrument ({})", ids.join(", ")),
                    )
                })
            })
            .collect()
    }
}

impl Params for PrecalParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        let inst = Instrument::load(&path).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        self.slots(&inst)?;
        ReferenceParam::reference(self.reference.as_ref()).map(drop)
    }
}

fn run(ctx: &StageContext<'_>, p: PrecalParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let reference = ReferenceParam::reference(p.reference.as_ref()).map_err(|e| ctx.failed(e.message))?;
    let slots = p.slots(&inst).map_err(|e| ctx.failed(e.message))?;
    let mut solution =
        ctx.output_at::<PrecalRow>(1)?.ok_or_else(|| ctx.failed("needs a second output for the solution"))?;
    let consumers = ctx.opts.consumers.get(1).copied().unwrap_or(1);
    solution.connect(consumers, ctx.opts.connect_timeout)?;
    let mut filter = PrecalFilter {
        stage: ctx.name().to_string(),
        stream: PrecalStream::for_slots(PrecalConfig::for_instrument(&inst, reference), &slots),
        solution,
        ended: false,
        rows: 0,
    };
    let mut stats = ctx.run_filter_outputs(&mut filter, Resume::FromStreamStart, 0..1)?;
    if !filter.ended {
        // Stopped before its end: the solution stream ends without a solution.
        filter.solution.end()?;
    }
    filter.solution.await_consumers()?;
    stats.sent[1] = filter.rows;
    Ok(stats)
}

struct PrecalFilter {
    stage: String,
    stream: PrecalStream,
    solution: ShmSender<PrecalRow>,
    ended: bool,
    rows: u64,
}

impl PrecalFilter {
    fn failed(&self, e: impl std::fmt::Display) -> StageError {
        StageError::failed(self.stage.clone(), e.to_string())
    }

    /// Sends the solution. Its stream ends with the frames' stream, not
    /// now: its consumers stay until the stage ends, so a restart of this
    /// stage finds them all to replay to.
    fn send_solution(&mut self) -> Result<(), StageError> {
        let slots = self.stream.slots();
        let rows: Vec<PrecalRow> =
            self.stream.solution().unwrap_or_default().iter().zip(slots).map(|(s, &k)| s.to_row(k)).collect();
        self.solution.send(&rows)?;
        self.rows = rows.len() as u64;
        Ok(())
    }
}

impl Filter for PrecalFilter {
    type In = RawFrame;
    type Out = PrecalibratedFrame;

    fn process(&mut self, input: &[RawFrame], out: &mut Vec<PrecalibratedFrame>) -> Result<(), StageError> {
        for f in input {
            if self.stream.push(f, out).map_err(|e| self.failed(e))? == Pushed::Solved {
                self.send_solution()?;
            }
        }
        Ok(())
    }

    fn finish(&mut self, out: &mut Vec<PrecalibratedFrame>) -> Result<(), StageError> {
        if self.stream.finish(out).map_err(|e| self.failed(e))? == Pushed::Solved {
            self.send_solution()?;
        }
        self.solution.end()?;
        self.ended = true;
        Ok(())
    }
}
