//! The `base-locator` kind: pre-calibrated frames in; at the end of the
//! stream, the bench stops (`stops`, one row per stop and sensor) and the
//! base sensor's location with the dipole direction (`base`: the Table 3
//! rows and the whole-turn fit). The reduction accumulates over the whole
//! bench turn: a restart reads its input back from the recording
//! ([`Resume::FromStreamStart`]).

use std::path::PathBuf;

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{Sink, StageError, StageStats};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::{Resume, ShmSender};
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::solution::{BaseRow, StopRow};
use magpipe_schemas::{FrameType, PrecalibratedFrame};
use serde::Deserialize;

use crate::geometry::Nominal;
use crate::reduction::{BenchReducer, ReductionConfig};
use crate::rows::stop_rows;
use crate::{LocatorConfig, locate};

pub static KIND: Kind<BaseLocatorParams> = Kind::new(
    "base-locator",
    "stage 2 (§5): pre-calibrated frames → `bench_stop` (one row per stop and sensor) and `base_solution` (Table 3 rows, the whole-turn fit with σ), at the end of the stream: the base sensor's position and the dipole's direction",
    Ports {
        inputs: &[Port::new("precalibrated", FrameType::Precalibrated)],
        outputs: &[FrameType::BenchStop, FrameType::BaseSolution],
        min_outputs: 2,
        any_type: false,
    },
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BaseLocatorParams {
    /// The instrument file, relative to the pipeline file.
    pub instrument: PathBuf,
}

impl Params for BaseLocatorParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        Instrument::load(&path).map(drop).map_err(|e| ParamProblem::new("instrument", e.to_string()))
    }
}

fn run(ctx: &StageContext<'_>, p: BaseLocatorParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let output = |i: usize| ctx.opts.consumers.get(i).copied().unwrap_or(1);
    let mut stops = ctx.output_at::<StopRow>(0)?.ok_or_else(|| ctx.failed("needs an output for the stops"))?;
    let mut base = ctx.output_at::<BaseRow>(1)?.ok_or_else(|| ctx.failed("needs an output for the location"))?;
    stops.connect(output(0), ctx.opts.connect_timeout)?;
    base.connect(output(1), ctx.opts.connect_timeout)?;
    let mut sink = BaseLocatorSink {
        stage: ctx.name().to_string(),
        reducer: Some(BenchReducer::new(ReductionConfig::for_instrument(&inst))),
        inst,
        stops,
        base,
        sent: [0; 2],
    };
    let mut stats = ctx.run_sink(&mut sink, Resume::FromStreamStart)?;
    sink.stops.await_consumers()?;
    sink.base.await_consumers()?;
    stats.sent = sink.sent.to_vec();
    stats.frames_out = stats.sent.iter().sum();
    Ok(stats)
}

struct BaseLocatorSink {
    stage: String,
    inst: Instrument,
    reducer: Option<BenchReducer>,
    stops: ShmSender<StopRow>,
    base: ShmSender<BaseRow>,
    /// Rows sent on `stops` and `base`.
    sent: [u64; 2],
}

impl BaseLocatorSink {
    fn failed(&self, e: impl std::fmt::Display) -> StageError {
        StageError::failed(self.stage.clone(), e.to_string())
    }
}

impl Sink for BaseLocatorSink {
    type In = PrecalibratedFrame;

    fn write(&mut self, frames: &[PrecalibratedFrame]) -> Result<(), StageError> {
        if let Some(r) = self.reducer.as_mut() {
            frames.iter().for_each(|f| r.push(f));
        }
        Ok(())
    }

    fn interrupted(&mut self) -> Result<(), StageError> {
        tracing::warn!(stage = %self.stage, "the stream stopped before its end: no location from part of a bench turn");
        self.reducer = None;
        // Ended without rows: nothing downstream calibrates on them.
        self.stops.end()?;
        self.base.end()?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), StageError> {
        let Some(reducer) = self.reducer.take() else { return Ok(()) };
        let (stops, counts) =
            reducer.finish().map_err(|e| self.failed(format_args!("bench reduction (docs/method.md §5): {e}")))?;
        tracing::info!(stops = stops.len(), flagged = counts.flagged, gated = counts.gated, "bench stops reduced");
        let ids: Vec<String> = self.inst.sensors.iter().map(|s| s.id.clone()).collect();
        let rows = stop_rows(&stops, &ids);
        self.stops.send(&rows)?;
        self.stops.end()?;
        let cfg = LocatorConfig::for_instrument(&self.inst, None);
        let nominal = Nominal::from_instrument(&self.inst);
        let identity = TriangularCorrection::identity();
        let location = locate(&stops, self.inst.base_index(), &self.inst.base_sensor, &identity, &nominal, &cfg)
            .map_err(|e| self.failed(format_args!("base locator (docs/method.md §5): {e}")))?;
        let base = location.to_rows();
        self.base.send(&base)?;
        self.base.end()?;
        self.sent = [rows.len() as u64, base.len() as u64];
        Ok(())
    }
}
