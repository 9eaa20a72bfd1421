//! The `relative-pose` kind: reads the pre-calibrated frames (for the
//! sweep's sums), the pre-calibration's solution, the bench stops and the
//! base location, all at once; at their end fits every sensor's pose, runs
//! the closing check, writes the calibration file and sends the `pose` rows.
//! Its result depends on the whole of every input: a restart reads each back
//! from its recording ([`Resume::FromStreamStart`]).

use std::path::PathBuf;

use magpipe_base_locator::geometry::Nominal;
use magpipe_base_locator::rows::stops_from_rows;
use magpipe_base_locator::{BaseLocation, LocatorConfig};
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{AnyInlet, Inlet, StageError, StageStats, run_inputs};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::Resume;
use magpipe_precal::stage::ReferenceParam;
use magpipe_precal::{Reference, SensorPrecal};
use magpipe_schemas::calibration::Provenance;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::solution::{BaseRow, PoseRow, PrecalRow, StopRow};
use magpipe_schemas::{FrameType, PrecalibratedFrame};
use serde::Deserialize;

use crate::bench_fit::{PoseConfig, Variant};
use crate::calibration::{assemble, pose_rows};
use crate::sweep::SweepAccumulator;
use crate::{ChainInputs, estimate_precalibrated};

pub static KIND: Kind<RelativePoseParams> = Kind::new(
    "relative-pose",
    "stage 3 (§6): the pre-calibrated frames, the pre-calibration, the stops and the location → `pose_solution` (one row per sensor and variant): every sensor's pose relative to the base sensor, with the site gradient measured in the sweep and taken out (eqs. 17b-17c), the closing check, and the calibration file",
    Ports {
        inputs: &[
            Port::new("precalibrated", FrameType::Precalibrated),
            Port::new("precal", FrameType::PrecalSolution),
            Port::new("stops", FrameType::BenchStop),
            Port::new("base", FrameType::BaseSolution),
        ],
        outputs: &[FrameType::PoseSolution],
        min_outputs: 0,
        any_type: false,
    },
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RelativePoseParams {
    /// The instrument file, relative to the pipeline file.
    pub instrument: PathBuf,
    /// The calibration file to write, relative to the run directory.
    pub out: PathBuf,
    /// The pose variant to apply: `3`, `6`, `9`, `12` or `6+sweep` (default
    /// `6+sweep` when the session has a sweep, else `12`; docs/method.md §6).
    pub variant: Option<String>,
    /// The pre-calibration's reference, as the `precal` stage was given it:
    /// `"scalar"` (the default) or a magnitude in nT; where it was read
    /// decides how the site gradient moves it (docs/method.md eq. 17c).
    pub reference: Option<ReferenceParam>,
}

impl RelativePoseParams {
    fn variant(&self) -> Result<Option<Variant>, ParamProblem> {
        self.variant
            .as_deref()
            .map(|v| {
                Variant::from_name(v).ok_or_else(|| {
                    ParamProblem::new(
                        "variant",
                        format!("variant = \"{v}\": use \"3\", \"6\", \"9\", \"12\" or \"6+sweep\""),
                    )
                })
            })
            .transpose()
    }
}

impl Params for RelativePoseParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        Instrument::load(&path).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        self.variant().map(drop)?;
        ReferenceParam::reference(self.reference.as_ref()).map(drop)
    }
}

fn run(ctx: &StageContext<'_>, p: RelativePoseParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let variant = p.variant().map_err(|e| ctx.failed(e.message))?;
    let reference_m = match ReferenceParam::reference(p.reference.as_ref()).map_err(|e| ctx.failed(e.message))? {
        Reference::Scalar => Some(nalgebra::Vector3::from(inst.scalar.position_m)),
        Reference::Fixed { .. } => None,
    };
    let mut pose_out = ctx.output_at::<PoseRow>(0)?;
    if let Some(o) = pose_out.as_mut() {
        o.connect(ctx.opts.consumers.first().copied().unwrap_or(1), ctx.opts.connect_timeout)?;
    }
    let whole = Resume::FromStreamStart;
    let mut frames_rx = ctx.input_port::<PrecalibratedFrame>("precalibrated", whole)?;
    let mut precal_rx = ctx.input_port::<PrecalRow>("precal", whole)?;
    let mut stops_rx = ctx.input_port::<StopRow>("stops", whole)?;
    let mut base_rx = ctx.input_port::<BaseRow>("base", whole)?;
    let mut sweep = SweepAccumulator::new(inst.base_index());
    let (mut precal_rows, mut stop_rows, mut base_rows) = (Vec::new(), Vec::new(), Vec::new());
    let mut stats = {
        let mut frames = Inlet::new(ctx.port_stream("precalibrated"), &mut frames_rx, |b: &[PrecalibratedFrame]| {
            b.iter().for_each(|f| sweep.push(f));
            Ok(())
        });
        let mut precal = Inlet::new(ctx.port_stream("precal"), &mut precal_rx, |b: &[PrecalRow]| {
            precal_rows.extend_from_slice(b);
            Ok(())
        });
        let mut stops = Inlet::new(ctx.port_stream("stops"), &mut stops_rx, |b: &[StopRow]| {
            stop_rows.extend_from_slice(b);
            Ok(())
        });
        let mut base = Inlet::new(ctx.port_stream("base"), &mut base_rx, |b: &[BaseRow]| {
            base_rows.extend_from_slice(b);
            Ok(())
        });
        let mut inputs: [&mut dyn AnyInlet; 4] = [&mut frames, &mut precal, &mut stops, &mut base];
        run_inputs(&ctx.opts, &mut inputs)?
    };
    let mut rows = Vec::new();
    if stats.interrupted || precal_rows.is_empty() || base_rows.is_empty() {
        tracing::warn!(stage = %ctx.name(), "an input stopped before its end or came without a result: no calibration is written from part of a session");
    } else {
        let failed = |e: &dyn std::fmt::Display| ctx.failed(e.to_string());
        let precal: Vec<SensorPrecal> = precal_rows
            .iter()
            .map(|r| {
                let id = inst.sensors.get(r.seq as usize).map_or(r.sensor.as_str(), |s| s.id.as_str());
                SensorPrecal::from_row(r, id)
            })
            .collect();
        let stops = stops_from_rows(&stop_rows).map_err(|e| failed(&e))?;
        let loc_cfg = LocatorConfig::for_instrument(&inst, None);
        let location = BaseLocation::from_rows(
            &base_rows,
            &stops,
            inst.base_index(),
            &loc_cfg.joint,
            &Nominal::from_instrument(&inst),
        )
        .map_err(|e| failed(&e))?;
        let pose_cfg = PoseConfig::for_instrument(&inst);
        let estimate = estimate_precalibrated(&ChainInputs {
            instrument: &inst,
            precal: &precal,
            stops: &stops,
            location: &location,
            sweep: &sweep,
            cfg: &pose_cfg,
            selected: variant,
            reference_m,
        })
        .map_err(|e| failed(&format_args!("relative pose (docs/method.md §6): {e}")))?;
        let provenance = Provenance {
            software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
            created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
            source: format!("magpipe run {} (stage {})", ctx.pipeline.path.display(), ctx.name()),
            inputs_sha256: Default::default(),
        };
        let (mut calibration, _) = assemble(&inst, &estimate, &pose_cfg, provenance);
        let out = ctx.run_dir.join(&p.out);
        calibration.save(&out).map_err(|e| failed(&e))?;
        // The instrument it calibrates, as read (a `base` resolved), so the
        // run directory holds the passport the report compares against.
        let inst_out = out.with_file_name("instrument.toml");
        std::fs::write(&inst_out, inst.to_toml()).map_err(|e| failed(&format_args!("{}: {e}", inst_out.display())))?;
        tracing::info!(id = %calibration.id, out = %out.display(), "calibration written");
        rows = pose_rows(&inst, &estimate.poses, &pose_cfg);
    }
    if let Some(o) = pose_out.as_mut() {
        o.send(&rows)?;
        o.end()?;
        o.await_consumers()?;
    }
    stats.frames_out = rows.len() as u64;
    stats.sent = vec![stats.frames_out; ctx.spec.outputs.len()];
    Ok(stats)
}
