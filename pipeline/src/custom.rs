//! Writing your own stage: a program built on this crate, started by
//! `magpipe run` for a `kind = "custom"` stage with `command = "PROGRAM"`.
//!
//! ```no_run
//! use magpipe_pipeline::custom::run_custom_filter;
//! use magpipe_pipeline::stage::PassThrough;
//! use magpipe_schemas::RawFrame;
//!
//! fn main() -> Result<(), Box<dyn std::error::Error>> {
//!     run_custom_filter(|_spec| Ok(PassThrough::<RawFrame>::default()))
//! }
//! ```

use std::path::PathBuf;

use magpipe_schemas::RawFrame;

use crate::config::{PipelineFile, StageSpec};
use crate::stage::{Filter, RunOptions, StageStats, run_filter};
use crate::transport::FrameSender;
use crate::transport::shm::{Resume, ShmStreams, link_name};

/// The arguments `magpipe run` gives every stage process.
#[derive(Debug, Clone)]
pub struct StageArgs {
    pub pipeline: PathBuf,
    pub stage: String,
    pub run_id: String,
    pub run_dir: PathBuf,
}

impl StageArgs {
    /// From `--pipeline F --stage NAME --run-id ID --run-dir DIR`.
    pub fn from_env() -> Result<Self, String> {
        let args: Vec<String> = std::env::args().skip(1).collect();
        let get = |flag: &str| {
            args.iter()
                .position(|a| a == flag)
                .and_then(|i| args.get(i + 1))
                .cloned()
                .ok_or_else(|| format!("missing {flag}: this program is a magpipe stage, started by `magpipe run`"))
        };
        Ok(Self {
            pipeline: get("--pipeline")?.into(),
            stage: get("--stage")?,
            run_id: get("--run-id")?,
            run_dir: get("--run-dir")?.into(),
        })
    }
}

/// Runs a one-input raw-frame filter as a stage process: reads the stage's
/// entry in the pipeline file, connects its streams, runs to end of stream.
/// `make` builds the filter from the stage's entry (its `params`).
pub fn run_custom_filter<F, M>(make: M) -> Result<(), Box<dyn std::error::Error>>
where
    F: Filter<In = RawFrame, Out = RawFrame>,
    M: FnOnce(&StageSpec) -> Result<F, Box<dyn std::error::Error>>,
{
    crate::shutdown::install();
    let args = StageArgs::from_env()?;
    let file = PipelineFile::load_unchecked(&args.pipeline)?;
    let spec =
        file.stage(&args.stage).ok_or_else(|| format!("{}: no stage `{}`", args.pipeline.display(), args.stage))?;
    let input = spec.inputs.first().ok_or_else(|| format!("stage `{}` needs one input", args.stage))?;
    let mut filter = make(spec)?;
    let shm = ShmStreams::for_stage(file.shm_options(&args.run_id))?;
    let lossy = file.is_lossy(input.get_ref());
    let mut rx =
        shm.receiver_resuming::<RawFrame>(&link_name(input.get_ref(), &args.stage), Resume::for_filter(), lossy)?;
    let mut outs = spec
        .outputs
        .iter()
        .map(|o| shm.fan_out::<RawFrame>(o.get_ref(), &file.consumer_names(o.get_ref()), file.is_lossy(o.get_ref())))
        .collect::<Result<Vec<_>, _>>()?;
    let mut refs: Vec<&mut dyn FrameSender<RawFrame>> =
        outs.iter_mut().map(|o| o as &mut dyn FrameSender<RawFrame>).collect();
    let mut opts = RunOptions::new(&args.stage);
    opts.panic_policy = spec.on_panic;
    opts.consumers = spec.outputs.iter().map(|o| file.consumers(o.get_ref())).collect();
    opts.input_lossy = file.is_lossy(input.get_ref());
    let result = run_filter(&opts, &mut filter, &mut rx, &mut refs);
    let result = crate::status::report(&args.run_dir, &args.stage, result, true, opts.input_lossy);
    let stats: StageStats = match result {
        Ok(s) => s,
        Err(e @ crate::stage::StageError::Panicked { .. }) => {
            eprintln!("Error: {e}");
            std::process::exit(crate::launcher::EXIT_PANICKED);
        }
        Err(e) => return Err(e.into()),
    };
    tracing::info!(stage = %args.stage, frames_in = stats.frames_in, frames_out = stats.frames_out, seq = %stats.input_seq, "stage done");
    Ok(())
}
