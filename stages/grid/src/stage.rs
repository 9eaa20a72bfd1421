//! The `grid` kind: a sink at the end of a survey pipeline that maps its
//! `geo` stream when the stream ends (`RUN/maps/`, as `magpipe grid` does
//! for a recorded run).

use std::path::PathBuf;

use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{Sink, StageError, StageStats};
use magpipe_pipeline::transport::shm::Resume;
use magpipe_schemas::{FrameType, GeoFrame};
use serde::Deserialize;

use crate::{GridError, GridOptions, Sample, grid};

pub static KIND: Kind<GridParams> = Kind::new(
    "grid",
    "geo frames → at the end of the stream, GeoTIFF maps in `RUN/maps/` (docs/method.md §10): the total-field anomaly, its normalised source strength and the five tensor components in the survey's UTM zone, made from the anomaly and the measured tensor",
    Ports::sink(&[Port::new("geo", FrameType::Geo)]),
    run,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GridParams {
    /// The maps' cell, m (default: a quarter of the line spacing).
    pub cell_m: Option<f64>,
    /// The folder of the maps, in the run directory (default `maps`).
    pub out: Option<PathBuf>,
}

impl Params for GridParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        ctx.within_opt("cell_m", self.cell_m, 1e-3, 1e4, "m")
    }
}

fn run(ctx: &StageContext<'_>, p: GridParams) -> Result<StageStats, StageError> {
    let mut sink = Maps {
        samples: Vec::new(),
        frames: 0,
        options: GridOptions { cell_m: p.cell_m },
        dir: ctx.run_dir.join(p.out.unwrap_or_else(|| "maps".into())),
        stage: ctx.name().into(),
    };
    // The maps depend on the whole stream: a restart reads it back.
    ctx.run_sink(&mut sink, Resume::FromStreamStart)
}

struct Maps {
    samples: Vec<Sample>,
    frames: usize,
    options: GridOptions,
    dir: PathBuf,
    stage: String,
}

impl Sink for Maps {
    type In = GeoFrame;
    fn write(&mut self, frames: &[GeoFrame]) -> Result<(), StageError> {
        self.frames += frames.len();
        self.samples.extend(frames.iter().filter_map(Sample::from_geo));
        Ok(())
    }

    fn finish(&mut self) -> Result<(), StageError> {
        let failed = |e: GridError| StageError::failed(self.stage.clone(), e);
        if self.samples.len() < 100 {
            return Err(failed(GridError::TooFew { usable: self.samples.len(), total: self.frames }));
        }
        let maps = grid(&self.samples, &self.options).map_err(failed)?;
        maps.write(&self.dir).map_err(failed)?;
        let r = &maps.report;
        tracing::info!(
            lines = r.lines,
            line_spacing_m = r.line_spacing_m,
            source_depth_m = r.source_depth_m,
            damping = r.damping,
            dir = %self.dir.display(),
            "maps"
        );
        Ok(())
    }

    /// A part of the survey is not mapped: the maps would look whole.
    fn interrupted(&mut self) -> Result<(), StageError> {
        tracing::warn!(stage = %self.stage, "the geo stream stopped before its end: no maps written");
        Ok(())
    }
}
