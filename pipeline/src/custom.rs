//! Writing your own stage: a program built on this crate, started by
//! `magpipe run` for a `kind = "custom"` stage with `command = "PROGRAM"`.
//! Its frame types are those of its filter; the stage's entry declares them
//! (`input_type`, `output_type`, default `raw_frame`) and a mismatch stops
//! the stage with both names.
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

use crate::config::{Pipeline, StageSpec};
use crate::frames::Frame;
use crate::kind::StageContext;
use crate::stage::Filter;
use crate::transport::shm::{self, Resume, ShmStreams};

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

/// Runs a one-input filter as a stage process: reads the stage's entry in
/// the pipeline file, connects its streams, runs to end of stream.
/// `make` builds the filter from the stage's entry (its `params`).
pub fn run_custom_filter<F, M>(make: M) -> Result<(), Box<dyn std::error::Error>>
where
    F: Filter,
    F::In: Frame,
    F::Out: Frame,
    M: FnOnce(&StageSpec) -> Result<F, Box<dyn std::error::Error>>,
{
    crate::shutdown::install();
    let args = StageArgs::from_env()?;
    let p = Pipeline::for_custom_stage(&args.pipeline, &args.stage)?;
    let spec = p.stage(&args.stage).ok_or_else(|| format!("{}: no stage `{}`", args.pipeline.display(), args.stage))?;
    if spec.inputs.len() != 1 {
        return Err(format!("stage `{}` needs one input", args.stage).into());
    }
    let mut filter = make(spec)?;
    let shm = ShmStreams::for_stage(p.file.shm_options(&args.run_id))?;
    let ctx = StageContext::new(&p, spec, &shm, &args.run_id, &args.run_dir);
    // The producers stay until the report is written (see `crate::process`).
    shm::hold_end_acks();
    let result = ctx.run_filter(&mut filter, Resume::for_filter());
    let result = crate::status::report(&args.run_dir, &args.stage, result, true, ctx.opts.input_lossy);
    shm::release_end_acks();
    let stats = match result {
        Ok(s) => s,
        Err(e @ crate::stage::StageError::Panicked { .. }) => {
            crate::process::print_error(&e.to_string());
            std::process::exit(crate::env::EXIT_PANICKED);
        }
        Err(e) => return Err(e.into()),
    };
    tracing::info!(stage = %args.stage, frames_in = stats.frames_in, frames_out = stats.frames_out, seq = %stats.input_seq, "stage done");
    Ok(())
}
