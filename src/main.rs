//! `magpipe`: calibrate a tensor magnetogradiometer on a rotating bench and
//! correct its data live. Run `magpipe --help`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use magpipe_acquisition::log_defaulted;
use magpipe_calibrate::{CalibrateOptions, Calibrator, ReferenceChoice};
use magpipe_physics::geomagnetic::Site;
use magpipe_relative_pose::bench_fit::Variant;
use magpipe_schemas::calibration::{Calibration, Provenance};
use magpipe_schemas::frame::Phase;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::csv::{Mapping, Scaled};
use magpipe_schemas::io::{Absent, csv, parquet, read_frames_with};
use magpipe_schemas::{FileMeta, RawFrame};
use magpipe_twin::session::{WriteOptions, write_session};
use magpipe_twin::{Scenario, Twin};

use magpipe::kinds;

mod inspect;
mod summary;

/// Streaming calibration and live correction for tensor magnetogradiometers.
///
/// Four 3-axis fluxgates on one rigid platform, plus a scalar magnetometer,
/// are calibrated on a rotating bench with a dipole source (scalar
/// pre-calibration, base-sensor position, relative pose) and then corrected
/// during surveys. Fields are in nT, lengths in m, angles in degrees only in
/// `_deg` columns and on the command line.
#[derive(Parser)]
#[command(name = "magpipe", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a session on the digital twin: raw frames and their truth.
    ///
    /// Writes DIR/raw.parquet (the instrument's stream), DIR/truth_frames.parquet
    /// (per-frame truth, same seq), DIR/truth.toml (the true calibration, in the
    /// calibration-file format), and copies of the instrument and scenario files.
    ///
    /// Example: magpipe simulate examples/scenarios/paper-bench.toml --out out/bench
    Simulate {
        /// The scenario file (see examples/scenarios/).
        scenario: PathBuf,
        /// Output directory (created if needed).
        #[arg(long)]
        out: PathBuf,
        /// Override the scenario's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Also write the raw frames as DIR/raw.csv.
        #[arg(long)]
        csv: bool,
    },
    /// Describe a frame file, a recorded stream or a whole run: schema and units, rows, seq continuity, time span.
    ///
    /// Raw-frame files also get their row counts per phase and flags.
    ///
    /// Example: magpipe inspect out/bench/raw.parquet
    ///
    /// Example: magpipe inspect out/bench
    Inspect {
        /// A frame file (.parquet of any frame type, or a raw-frame .csv), a stream folder, or a run directory.
        file: PathBuf,
    },
    /// Run a pipeline: every stage as its own process over shared memory, recorded streams to Parquet.
    ///
    /// The pipeline file is checked before anything starts (unknown stage kind, cycle,
    /// stream type mismatch, missing parameter: the error names the line). Recorded
    /// streams go to OUT/STREAM/part-NNNNN.parquet, with OUT/manifest.json.
    ///
    /// Example: magpipe run examples/pipelines/passthrough.toml --out out/passthrough
    ///
    /// Exit status: 0 when every frame of every stream arrived exactly once and
    /// every stage ended by itself; 3 when frames were lost or duplicated (the
    /// manifest's `problems` name the streams and seq ranges); 130 when the run was
    /// interrupted; 1 when a stage failed or the run could not start.
    Run {
        /// The pipeline file (see examples/pipelines/).
        pipeline: PathBuf,
        /// Run directory for recordings and the manifest (default: out/<run id>).
        /// One run at a time; a finished run is kept unless --replace is given.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Overwrite a finished run in the run directory.
        #[arg(long)]
        replace: bool,
        /// Of a pipeline on several hosts ([hosts]), start this host's part:
        /// its stages, and a Zenoh bridge for every stream that crosses to
        /// or from another host (built with `--features zenoh`).
        ///
        /// Example: magpipe run examples/pipelines/two-hosts.toml --host ground --out out/ground
        #[arg(long)]
        host: Option<String>,
    },
    /// A Zenoh router, until stopped: what the hosts of a pipeline whose
    /// [network] names a `router` connect to.
    ///
    /// Example: magpipe zenoh-router tcp/0.0.0.0:7447
    #[cfg(feature = "zenoh")]
    ZenohRouter {
        /// The endpoint it listens on.
        endpoint: String,
    },
    /// Map a recorded survey: the anomaly, its normalised source strength and the five
    /// tensor components as GeoTIFFs in the survey's UTM zone, from the anomaly *and* the
    /// measured tensor (equivalent sources, their depth and damping chosen by
    /// cross-validation; docs/method.md §10).
    ///
    /// Reads RUN/geo (the georeference stage's stream, with its `date` so the anomaly is
    /// there) and writes RUN/maps/QUANTITY.tif, nodata farther than a line spacing from
    /// the track.
    ///
    /// Example: magpipe grid out/survey --cell 0.5
    Grid {
        /// The run directory (with a recorded `geo` stream).
        run: PathBuf,
        /// The cell, m (default: a quarter of the line spacing).
        #[arg(long)]
        cell: Option<f64>,
        /// Where the GeoTIFFs go (default: RUN/maps).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Export a recorded survey's line data for Oasis montaj, Intrepid, QGIS and the like:
    /// ASEG-GDF2 (.dat + .dfn), Geosoft XYZ or CSV, one record per geo frame — line (0 in a
    /// turn), fiducial, time, UTM easting/northing, lat/lon, height, anomaly, NSS, the
    /// tensor in NED, flags — with the units in the definitions.
    ///
    /// Example: magpipe export out/survey --format gdf2 --out out/survey/export
    Export {
        /// The run directory (with a recorded `geo` stream).
        run: PathBuf,
        /// `gdf2`, `xyz` or `csv`.
        #[arg(long)]
        format: magpipe_grid::export::Format,
        /// Where the files go (default: RUN/export); named geo.*.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Finalise a run directory whose launcher died: write its manifest from
    /// what the stages left (marked interrupted), after turning what a power
    /// cut left of each recorded stream's open part (its journal) into a
    /// readable part and removing unfinished Parquet files.
    ///
    /// Example: magpipe recover out/bench
    Recover {
        /// The run directory.
        run: PathBuf,
    },
    /// One stage process of a run (started by `magpipe run`; not for direct use).
    #[command(hide = true)]
    Stage {
        #[arg(long)]
        pipeline: PathBuf,
        #[arg(long)]
        stage: Option<String>,
        #[arg(long)]
        record: Option<String>,
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        run_dir: PathBuf,
        #[arg(long)]
        host: Option<String>,
    },
    /// Reprocess an archive of recorded runs with a calibration: every raw
    /// part (RUN/raw/part-NNNNN.parquet, at any depth) corrected on all cores
    /// into OUT/RUN/corrected/ and, where the run recorded its navigation
    /// (RUN/nav/), placed on the map into OUT/RUN/geo/ with the origin and
    /// date of the run's own georeference stage; beside OUT/reprocess.json,
    /// which names the calibration. Resumable: a part already done with the
    /// same calibration, instrument and navigation (by content hash) is
    /// skipped.
    ///
    /// Example: magpipe reprocess out/season --calibration cal.toml --instrument inst.toml --out out/season-v2
    Reprocess {
        /// A run directory, or a directory of them.
        archive: PathBuf,
        #[arg(long)]
        calibration: PathBuf,
        /// The instrument file (default: the one the runs carry in
        /// RUN/inputs/, when they all carry the same).
        #[arg(long)]
        instrument: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Parts processed at once (default: one per core).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Write a run's report: one HTML page with its figures inline, no network needed.
    ///
    /// The calibration (verdict, |C| − T before and after per sensor, the sweep's coverage,
    /// every parameter with σ and η, the bench, the relative pose, the closing check) and the
    /// survey (field, tensor, targets with their σ), every number read from the run's files.
    /// `magpipe run` writes it by itself at the end of a run that has either.
    ///
    /// Example: magpipe report out/bench
    Report {
        /// The run directory.
        run: PathBuf,
        /// Where to write the page (default: RUN/report.html).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Calibrate a recorded session: pre-calibration, base locator, relative pose, closing check.
    ///
    /// Runs the three stages of docs/method.md in order on SESSION/raw.parquet (or a raw-frame
    /// file) and writes the calibration file: every parameter with its σ and estimability,
    /// the per-azimuth table, every pose variant, what was dropped and what that restricts.
    ///
    /// Example: magpipe calibrate out/bench --instrument out/bench/instrument.toml --out calibration.toml
    Calibrate {
        /// A session directory (with raw.parquet) or a raw-frame file.
        session: PathBuf,
        /// The instrument file (default: SESSION/instrument.toml).
        #[arg(long)]
        instrument: Option<PathBuf>,
        /// Where to write the calibration file.
        #[arg(long)]
        out: PathBuf,
        /// Reference magnitude of the pre-calibration: `scalar` (the scalar magnetometer),
        /// a fixed magnitude in nT, or `wmm:LAT,LON,ALT_M,YYYY-MM-DD` (World Magnetic Model).
        #[arg(long, default_value = "scalar")]
        reference: String,
        /// Pose variant to apply: 3, 6, 9, 12 or 6+sweep (default: 6+sweep when the
        /// session has a pre-calibration sweep, else 12).
        #[arg(long)]
        variant: Option<String>,
        /// Parameters with estimability below this are dropped (docs/method.md eq. 16).
        #[arg(long, default_value_t = 0.7)]
        estimability_threshold: f64,
        /// Override the instrument's bench.field_model_sigma_nt (Earth-field non-uniformity, nT).
        #[arg(long)]
        field_model_sigma_nt: Option<f64>,
    },
    /// Compare a calibration with a truth file: every parameter's error in units of its σ.
    ///
    /// Example: magpipe compare calibration.toml out/bench/truth.toml
    Compare { calibration: PathBuf, truth: PathBuf },
    /// List the stage kinds a pipeline may name: their input ports and outputs, their params.
    ///
    /// Example: magpipe kinds
    Kinds {
        /// As the README's table (Markdown).
        #[arg(long)]
        markdown: bool,
    },
    /// Convert raw frames between CSV and Parquet (by extension), checking the column contract.
    ///
    /// Columns the input lacks get their defaults (`seq` the row number, numbers NaN,
    /// `flags` 0, `phase` idle), each one stated. A CSV from another tool is mapped
    /// onto the contract with --map and --scale.
    ///
    /// Example: magpipe convert recording.csv recording.parquet
    ///
    /// Example: magpipe convert mag.csv sweep.csv --map time=t_s,mx=s1_x_nt,my=s1_y_nt,mz=s1_z_nt --scale gauss
    Convert {
        input: PathBuf,
        output: PathBuf,
        /// Instrument id to record in a Parquet output's metadata.
        #[arg(long, default_value = "unknown")]
        instrument_id: String,
        /// Rename CSV columns onto the contract: SRC=DST, comma-separated or repeated.
        #[arg(long, value_delimiter = ',')]
        map: Vec<String>,
        /// Scale CSV numbers after renaming: UNIT (gauss, G, mG, µT, uT, T) or a factor for
        /// every field column (the `_nt` ones), or COLUMN=UNIT|FACTOR for one; repeatable.
        #[arg(long)]
        scale: Vec<String>,
    },
    /// Pre-calibrate a recorded sweep on its own: one to four sensors, no bench needed.
    ///
    /// Fits the nine parameters of docs/method.md eq. (5) for every sensor with readings
    /// in the sweep's frames (phase `precal`; every frame when the file has no `phase`
    /// column), judges the sweep's coverage from its own data and prints every parameter
    /// with its σ, the misfit before and after, and what was left out. Writes the
    /// calibration file's pre-calibration part, which `correct` with level = "precal"
    /// applies to the sensors it covers.
    ///
    /// Example: magpipe precal sweep.csv --reference 49500 --out precal.toml
    Precal {
        /// The sweep: a raw-frame file (.csv or .parquet), or a session directory (raw.parquet).
        sweep: PathBuf,
        /// Reference magnitude: `scalar` (the scalar magnetometer), a fixed magnitude in nT,
        /// or `wmm:LAT,LON,ALT_M,YYYY-MM-DD` (World Magnetic Model).
        #[arg(long)]
        reference: String,
        /// Where to write the pre-calibration file.
        #[arg(long)]
        out: PathBuf,
        /// White noise of |C| − T expected, nT: only the spike gate's first guess (σ come
        /// from the fit's own residual, coverage from the orientations).
        #[arg(long, default_value_t = 1.0)]
        noise_nt: f64,
        /// Sensor ids for s1, s2, …, comma-separated (default s1..s4, or the instrument's).
        #[arg(long, value_delimiter = ',')]
        sensors: Vec<String>,
        /// An instrument file, for its sensor ids and instrument id (optional).
        #[arg(long)]
        instrument: Option<PathBuf>,
        /// Instrument id to write (default: the file's metadata, the instrument's, or `unknown`).
        #[arg(long)]
        instrument_id: Option<String>,
    },
}

/// The log filter without `RUST_LOG`: magpipe's own information, and only
/// the errors of Zenoh (whose bridge says what needs action itself).
const DEFAULT_LOG: &str = "info,zenoh=error";

fn main() -> std::process::ExitCode {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| DEFAULT_LOG.into()))
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not into files and pipes.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run_command(Cli::parse().command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // One paragraph: the error and its causes, never a backtrace (what
        // a user gets wrong is not a bug to trace).
        Err(e) => {
            // Causes the message does not already say (many of ours quote
            // their source).
            let mut text = e.to_string();
            for cause in e.chain().skip(1).map(ToString::to_string) {
                if !text.contains(&cause) {
                    text = format!("{text}: {cause}");
                }
            }
            magpipe_pipeline::process::print_error(&text);
            std::process::ExitCode::FAILURE
        }
    }
}

fn run_command(command: Command) -> Result<()> {
    match command {
        Command::Simulate { scenario, out, seed, csv } => simulate(&scenario, &out, seed, csv),
        Command::Inspect { file } => inspect::inspect(&file),
        Command::Convert { input, output, instrument_id, map, scale } => {
            convert(&input, &output, &instrument_id, &map, &scale)
        }
        Command::Precal { sweep, reference, out, noise_nt, sensors, instrument, instrument_id } => {
            precal(&sweep, &reference, &out, noise_nt, sensors, instrument, instrument_id)
        }
        Command::Calibrate {
            session,
            instrument,
            out,
            reference,
            variant,
            estimability_threshold,
            field_model_sigma_nt,
        } => calibrate(
            &session,
            instrument,
            &out,
            &reference,
            variant.as_deref(),
            estimability_threshold,
            field_model_sigma_nt,
        ),
        Command::Compare { calibration, truth } => compare(&calibration, &truth),
        Command::Kinds { markdown } => {
            print!("{}", if markdown { kinds::markdown_table() } else { kinds::listing() });
            Ok(())
        }
        Command::Run { pipeline, out, replace, host } => run(&pipeline, out, replace, host),
        #[cfg(feature = "zenoh")]
        Command::ZenohRouter { endpoint } => Ok(magpipe_zenoh::run_router(&endpoint)?),
        Command::Recover { run } => recover(&run),
        Command::Grid { run, cell, out } => grid(&run, cell, out),
        Command::Export { run, format, out } => {
            let frames = geo_stream(&run)?;
            let dir = out.unwrap_or_else(|| run.join("export"));
            for p in magpipe_grid::export::export(&frames, format, &dir, "geo")? {
                println!("{}", p.display());
            }
            Ok(())
        }
        Command::Reprocess { archive, calibration, instrument, out, jobs } => {
            let instrument = match instrument {
                Some(i) => i,
                None => carried_instrument(&archive)?,
            };
            reprocess(&archive, &calibration, &instrument, &out, jobs)
        }
        Command::Report { run, out } => {
            let w = magpipe_report::write(&run, out.as_deref())?;
            println!("report {}", w.path.display());
            Ok(())
        }
        Command::Stage { pipeline, stage, record, run_id, run_dir, host } => {
            use magpipe_pipeline::process::{ProcessError, Role, stage_main};
            let role = match (&stage, &record) {
                (Some(s), _) => Role::Stage(s),
                (None, Some(r)) => Role::Record(r),
                (None, None) => bail!("give --stage NAME or --record STREAM"),
            };
            match stage_main(&kinds::KINDS, &pipeline, host.as_deref(), role, &run_id, &run_dir) {
                Err(e @ ProcessError::Stage(magpipe_pipeline::stage::StageError::Panicked { .. })) => {
                    magpipe_pipeline::process::print_error(&e.to_string());
                    std::process::exit(magpipe_pipeline::env::EXIT_PANICKED);
                }
                r => Ok(r?),
            }
        }
    }
}

fn simulate(scenario: &Path, out: &Path, seed: Option<u64>, csv: bool) -> Result<()> {
    let mut loaded = Scenario::load(scenario)?;
    if let Some(seed) = seed {
        loaded.scenario.seed = seed;
    }
    let twin = Twin::new(loaded)?;
    let started = Instant::now();
    let _span = tracing::info_span!("simulate", scenario = %scenario.display()).entered();
    tracing::info!(frames = twin.frame_count(), "simulating");
    let bar = progress_bar(twin.frame_count(), "simulating");
    let s = write_session(&twin, out, WriteOptions { csv }, |n| bar.set_position(n))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    println!(
        "wrote {} frames to {} in {secs:.2} s ({:.0} frames/s)",
        s.frames,
        s.dir.display(),
        s.frames as f64 / secs
    );
    for p in Phase::ALL {
        let n = s.frames_per_phase[p as usize];
        if n > 0 {
            println!("  {:<7} {n} frames", p.as_str());
        }
    }
    if s.saturated_frames > 0 {
        println!("  {} frames with a saturated sensor", s.saturated_frames);
    }
    println!("truth: {}", out.join("truth.toml").display());
    Ok(())
}

/// `magpipe reprocess`, with a bar of parts on a terminal.
fn reprocess(archive: &Path, calibration: &Path, instrument: &Path, out: &Path, jobs: Option<usize>) -> Result<()> {
    let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let bar = indicatif::ProgressBar::new(0).with_message("reprocessing");
    if let Ok(style) = indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} parts, {eta} left") {
        bar.set_style(style.progress_chars("=> "));
    }
    let s = magpipe_reprocess::reprocess(archive, calibration, instrument, out, jobs, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    println!(
        "reprocessed {} parts ({} already done, {} placed on the map) of {}: {} frames in {:.2} s ({:.0} frames/s, {} jobs) with calibration {}; manifest {}",
        s.parts.len(),
        s.skipped(),
        s.georeferenced(),
        archive.display(),
        s.frames,
        s.seconds,
        s.frames as f64 / s.seconds.max(1e-9),
        s.jobs,
        s.calibration_id,
        out.join("reprocess.json").display()
    );
    Ok(())
}

/// The instrument file the runs under `archive` carry, when they all carry
/// the same one.
fn carried_instrument(archive: &Path) -> Result<PathBuf> {
    let copies = magpipe_pipeline::manifest::carried(archive, "instrument");
    let Some(first) = copies.first() else {
        bail!("{}: its runs carry no instrument file (RUN/inputs/): give --instrument", archive.display());
    };
    let hash = magpipe_schemas::provenance::sha256_file(first)?;
    for other in &copies[1..] {
        if magpipe_schemas::provenance::sha256_file(other)? != hash {
            bail!(
                "{} and {} differ: the runs carry different instrument files; give --instrument",
                first.display(),
                other.display()
            );
        }
    }
    Ok(first.clone())
}

/// A bar of `total` frames on stderr, drawn only when stderr is a terminal
/// (a pipe or a file gets nothing) and cleared when done.
fn progress_bar(total: u64, what: &'static str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total).with_message(what);
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {human_pos}/{human_len} frames, {eta} left")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// The bar of a run: the frames its sources have sent of those they will
/// (the ones that know: a simulation, a replay), from their progress files.
struct ProgressWatch {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<()>,
}

impl ProgressWatch {
    fn start(run_dir: PathBuf, sources: Vec<String>) -> Self {
        use magpipe_pipeline::progress::Progress;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let bar = progress_bar(0, "running");
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                let seen: Vec<Progress> = sources.iter().filter_map(|s| Progress::read(&run_dir, s)).collect();
                let total: u64 = seen.iter().map(|p| p.total).sum();
                if total > 0 {
                    bar.set_length(total);
                    bar.set_position(seen.iter().map(|p| p.frames).sum());
                }
                std::thread::park_timeout(std::time::Duration::from_millis(100));
            }
            bar.finish_and_clear();
        });
        Self { stop, thread }
    }

    fn stop(self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.thread().unpark();
        let _ = self.thread.join();
    }
}

/// Exit status of a run that finished but lost or duplicated frames.
const EXIT_INCOMPLETE: i32 = 3;
/// Exit status of an interrupted run (128 + SIGINT, as shells report it).
const EXIT_INTERRUPTED: i32 = 130;

fn run(pipeline: &Path, out: Option<PathBuf>, replace: bool, host: Option<String>) -> Result<()> {
    use magpipe_pipeline::config::Pipeline;
    use magpipe_pipeline::launcher::{Launch, new_run_id};
    use magpipe_pipeline::manifest::RunEnd;
    let p = Pipeline::load(pipeline, &kinds::KINDS)?.on_host(host.as_deref(), &kinds::KINDS, true)?;
    let run_id = new_run_id();
    let run_dir = out.unwrap_or_else(|| PathBuf::from("out").join(&run_id));
    let launch = Launch { exe: std::env::current_exe()?, run_id, run_dir, replace, host };
    let _span = tracing::info_span!("run", pipeline = %p.file.pipeline.name, run_id = %launch.run_id).entered();
    let sources: Vec<String> =
        p.file.stages.iter().filter(|s| s.inputs.is_empty()).map(|s| s.name.get_ref().clone()).collect();
    let watch = ProgressWatch::start(launch.run_dir.clone(), sources);
    let report = magpipe_pipeline::launcher::run(&p, &launch);
    watch.stop();
    let report = report?;
    let v = &report.verdict;
    println!(
        "run {} {} in {:.2} s; manifest {}",
        report.run_id,
        v.status,
        report.elapsed.as_secs_f64(),
        v.path.display()
    );
    for r in &p.file.pipeline.record {
        let dir = report.run_dir.join(r.get_ref());
        let parts = magpipe_pipeline::recorder::existing_parts(&dir);
        println!("  {:<12} {} parts in {}", r.get_ref(), parts.len(), dir.display());
        summary::print_targets(&parts);
    }
    if matches!(report.end, RunEnd::Finished) {
        summary::print_calibration(&report.run_dir.join("calibration.toml"));
        if magpipe_report::has_content(&report.run_dir) {
            match magpipe_report::write(&report.run_dir, None) {
                Ok(w) => println!("report {}", w.path.display()),
                Err(e) => tracing::warn!("the report was not written: {e}; the recordings are complete"),
            }
        }
    }
    // A failed stage has printed its own error; the manifest lists the rest.
    if !matches!(report.end, RunEnd::Failed { .. }) {
        for problem in &v.problems {
            eprintln!("problem: {problem}");
        }
    }
    match &report.end {
        RunEnd::Failed { stage, status } => {
            bail!(
                "stage `{stage}` failed ({status}); its error is above. Recorded parts in {} are readable",
                report.run_dir.display()
            )
        }
        RunEnd::Interrupted | RunEnd::LauncherLost => {
            eprintln!("the run was interrupted; what it recorded is complete up to the stop");
            std::process::exit(EXIT_INTERRUPTED)
        }
        RunEnd::Finished if !v.is_complete() => {
            eprintln!("the run lost or duplicated frames (see the problems above and {})", v.path.display());
            std::process::exit(EXIT_INCOMPLETE)
        }
        RunEnd::Finished => Ok(()),
    }
}

/// A run's recorded `geo` stream, every part in order.
fn geo_stream(run_dir: &Path) -> Result<Vec<magpipe_schemas::GeoFrame>> {
    let stream = run_dir.join("geo");
    let parts = magpipe_pipeline::recorder::existing_parts(&stream);
    if parts.is_empty() {
        bail!("{}: no recorded geo stream (record `geo` in the survey pipeline's [pipeline] record)", stream.display());
    }
    let mut frames = Vec::new();
    for part in &parts {
        // A recording made before the lines were numbered has no `line`:
        // numbered here, as the georeference stage numbers them.
        let (f, defaulted) = magpipe_schemas::io::read_frames_with::<magpipe_schemas::GeoFrame>(
            part,
            magpipe_schemas::io::Absent::Default,
        )
        .with_context(|| format!("reading {}", part.display()))?;
        if let Some(d) = defaulted.iter().find(|d| d.column != "line") {
            bail!("{}: no column `{}`: not a geo stream magpipe recorded", part.display(), d.column);
        }
        frames.extend(f);
    }
    magpipe_grid::lines::number(&mut frames);
    Ok(frames)
}

fn grid(run_dir: &Path, cell_m: Option<f64>, out: Option<PathBuf>) -> Result<()> {
    if let Some(c) = cell_m.filter(|c| !(c.is_finite() && *c > 0.0)) {
        bail!("--cell {c}: give the cell in metres, above 0");
    }
    let frames = geo_stream(run_dir)?;
    let total = frames.len();
    let samples: Vec<_> = frames.iter().filter_map(magpipe_grid::Sample::from_geo).collect();
    if samples.len() < 100 {
        return Err(magpipe_grid::GridError::TooFew { usable: samples.len(), total }.into());
    }
    let maps = magpipe_grid::grid(&samples, &magpipe_grid::GridOptions { cell_m })?;
    let in_run = out.is_none();
    let dir = out.unwrap_or_else(|| run_dir.join("maps"));
    let written = maps.write(&dir)?;
    let r = &maps.report;
    println!(
        "{} lines {:.2} m apart, {} of {total} frames; sources {:.2} m below the survey, damping {:e} (cross-validated); {}×{} cells of {} m, EPSG:{}",
        r.lines,
        r.line_spacing_m,
        r.samples,
        r.source_depth_m,
        r.damping,
        maps.placement.columns,
        maps.placement.rows,
        maps.placement.cell_m,
        maps.placement.zone.epsg()
    );
    for p in written {
        println!("{}", p.display());
    }
    // The run's page shows its maps: drawn again with the new ones.
    if in_run && run_dir.join("report.html").is_file() {
        let w = magpipe_report::write(run_dir, None)?;
        println!("report {}", w.path.display());
    }
    Ok(())
}

fn recover(run_dir: &Path) -> Result<()> {
    let _lock = magpipe_pipeline::rundir::lock(run_dir)?;
    if run_dir.join("manifest.json").is_file() {
        println!("{}: the run is already finalised (manifest.json)", run_dir.display());
        return Ok(());
    }
    let v = magpipe_pipeline::manifest::recover(run_dir).map_err(anyhow::Error::msg)?;
    for kept in &v.salvaged {
        println!("{kept}");
    }
    println!("{}: manifest written ({}): {}", run_dir.display(), v.status, v.path.display());
    for problem in &v.problems {
        eprintln!("problem: {problem}");
    }
    Ok(())
}

fn convert(input: &Path, output: &Path, instrument_id: &str, map: &[String], scale: &[String]) -> Result<()> {
    let mapping = parse_mapping(map, scale)?;
    let (frames, defaulted) = if mapping == Mapping::default() {
        read_frames_with::<RawFrame>(input, Absent::Default)?
    } else {
        if input.extension().and_then(|e| e.to_str()) != Some("csv") {
            bail!("{}: --map and --scale apply to CSV input", input.display());
        }
        csv::read_csv_mapped::<RawFrame>(input, &mapping, Absent::Default)?
    };
    log_defaulted(input, &defaulted);
    match output.extension().and_then(|e| e.to_str()) {
        Some("parquet") => {
            let meta = FileMeta::new(instrument_id).with("converted_from", input.display().to_string());
            parquet::write_parquet(output, &frames, &meta)?;
        }
        Some("csv") => csv::write_csv(output, &frames)?,
        _ => bail!("{}: name the output *.parquet or *.csv", output.display()),
    }
    println!("{} frames: {} -> {}", frames.len(), input.display(), output.display());
    Ok(())
}

/// `--map SRC=DST` and `--scale [COLUMN=]UNIT|FACTOR` as a CSV mapping.
fn parse_mapping(map: &[String], scale: &[String]) -> Result<Mapping> {
    let pair = |s: &str, what: &str| -> Result<(String, String)> {
        let (a, b) = s.split_once('=').with_context(|| format!("{what} `{s}`: expected NAME=VALUE"))?;
        Ok((a.trim().to_string(), b.trim().to_string()))
    };
    let factor = |v: &str| -> Result<f64> {
        let f = magpipe_schemas::units::nt_per(v).or_else(|| v.parse().ok());
        match f {
            Some(f) if f.is_finite() && f != 0.0 => Ok(f),
            _ => bail!("--scale `{v}`: give a unit (gauss, G, mG, µT, uT, T, nT) or a non-zero factor"),
        }
    };
    let rename = map.iter().map(|m| pair(m, "--map")).collect::<Result<_>>()?;
    let scale = scale
        .iter()
        .map(|s| match s.split_once('=') {
            Some((col, v)) => Ok((Scaled::Column(col.trim().to_string()), factor(v.trim())?)),
            None => Ok((Scaled::Fields, factor(s.trim())?)),
        })
        .collect::<Result<_>>()?;
    Ok(Mapping { rename, scale })
}

#[allow(clippy::too_many_arguments)]
fn precal(
    sweep: &Path,
    reference: &str,
    out: &Path,
    noise_nt: f64,
    sensors: Vec<String>,
    instrument: Option<PathBuf>,
    instrument_id: Option<String>,
) -> Result<()> {
    use magpipe_precal::standalone::precal_sweep;
    use magpipe_precal::{PrecalConfig, Reference};
    if !(noise_nt > 0.0 && noise_nt.is_finite()) {
        bail!("--noise-nt must be a positive number of nT, got {noise_nt}");
    }
    let file = if sweep.is_dir() { sweep.join("raw.parquet") } else { sweep.to_path_buf() };
    let inst = instrument.as_deref().map(Instrument::load).transpose()?;
    let ids: Vec<String> = match (&inst, sensors.is_empty()) {
        (_, false) => sensors,
        (Some(i), true) => i.sensors.iter().map(|s| s.id.clone()).collect(),
        (None, true) => (1..=magpipe_schemas::frame::N_SENSORS).map(|k| format!("s{k}")).collect(),
    };
    if ids.len() > magpipe_schemas::frame::N_SENSORS {
        bail!("--sensors names {} sensors; a frame has {}", ids.len(), magpipe_schemas::frame::N_SENSORS);
    }
    let reference = match parse_reference(reference)? {
        ReferenceChoice::Scalar => Reference::Scalar,
        ReferenceChoice::Fixed(m) => Reference::Fixed { magnitude_nt: m },
        ReferenceChoice::Wmm(site) => Reference::from_site(&site)?,
    };
    let _span = tracing::info_span!("precal", sweep = %file.display()).entered();
    let (mut frames, defaulted) = read_frames_with::<RawFrame>(&file, Absent::Default)?;
    log_defaulted(&file, &defaulted);
    check_sensor_columns(&file, &defaulted)?;
    // A file of one sweep need not say so: without a `phase` column, or
    // with every row idle, every row is the sweep.
    if frames.iter().all(|f| f.phase() == Some(Phase::Idle)) {
        tracing::info!(
            "{}: no rows of phase `precal`, none of another: every row is taken as the sweep",
            file.display()
        );
        frames.iter_mut().for_each(|f| f.set_phase(Phase::Precal));
    }
    let meta_id = match file.extension().and_then(|e| e.to_str()) {
        Some("parquet") => {
            Some(parquet::ParquetFrames::<RawFrame>::open_with(&file, Absent::Default)?.meta.instrument_id)
        }
        _ => None,
    };
    let instrument_id = instrument_id
        .or(meta_id.filter(|id| !id.is_empty()))
        .or(inst.as_ref().map(|i| i.id.clone()))
        .unwrap_or_else(|| "unknown".into());
    let result = precal_sweep(&frames, &ids, &PrecalConfig::new(reference, noise_nt))?;
    let mut inputs = std::collections::BTreeMap::new();
    inputs.insert("sweep".to_string(), magpipe_schemas::provenance::sha256_file(&file)?);
    let provenance = Provenance {
        software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
        created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
        source: format!("magpipe precal {}", sweep.display()),
        inputs_sha256: inputs,
    };
    let mut cal = result.to_calibration(&instrument_id, provenance);
    cal.save(out)?;
    print!("{}", result.summary());
    println!("pre-calibration {} written to {}", cal.id, out.display());
    Ok(())
}

/// A sensor with some of its three axis columns and not the others is a
/// mapping mistake, not a sensor left unused.
fn check_sensor_columns(file: &Path, defaulted: &[magpipe_schemas::io::Defaulted]) -> Result<()> {
    for k in 1..=magpipe_schemas::frame::N_SENSORS {
        let axes = ["x", "y", "z"].map(|a| format!("s{k}_{a}_nt"));
        let absent: Vec<&String> = axes.iter().filter(|c| defaulted.iter().any(|d| &d.column == *c)).collect();
        if !absent.is_empty() && absent.len() < 3 {
            let names: Vec<&str> = absent.iter().map(|c| c.as_str()).collect();
            bail!(
                "{}: sensor {k} has some of its axes but not {}: name all three (s{k}_x_nt, s{k}_y_nt, s{k}_z_nt)",
                file.display(),
                names.join(", ")
            );
        }
    }
    Ok(())
}

fn parse_reference(s: &str) -> Result<ReferenceChoice> {
    if s == "scalar" {
        return Ok(ReferenceChoice::Scalar);
    }
    if let Some(rest) = s.strip_prefix("wmm:") {
        let parts: Vec<&str> = rest.split(',').collect();
        let [lat, lon, alt, date] = parts.as_slice() else {
            bail!("--reference wmm:LAT,LON,ALT_M,YYYY-MM-DD expected, got `{s}`");
        };
        return Ok(ReferenceChoice::Wmm(Site {
            latitude_deg: lat.trim().parse().with_context(|| format!("latitude `{lat}`"))?,
            longitude_deg: lon.trim().parse().with_context(|| format!("longitude `{lon}`"))?,
            altitude_m: alt.trim().parse().with_context(|| format!("altitude `{alt}`"))?,
            date: date.trim().to_string(),
        }));
    }
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v.is_finite() => Ok(ReferenceChoice::Fixed(v)),
        _ => bail!("--reference must be `scalar`, a magnitude in nT, or wmm:LAT,LON,ALT_M,YYYY-MM-DD; got `{s}`"),
    }
}

fn calibrate(
    session: &Path,
    instrument: Option<PathBuf>,
    out: &Path,
    reference: &str,
    variant: Option<&str>,
    estimability_threshold: f64,
    field_model_sigma_nt: Option<f64>,
) -> Result<()> {
    let instrument_path = instrument.unwrap_or_else(|| session.join("instrument.toml"));
    let inst = Instrument::load(&instrument_path)?;
    let pose_variant = match variant {
        None => None,
        Some(v) => Some(Variant::from_name(v).with_context(|| format!("--variant `{v}`: use 3, 6, 9, 12 or 6+sweep"))?),
    };
    let opts = CalibrateOptions {
        reference: parse_reference(reference)?,
        pose_variant,
        estimability_threshold,
        field_model_sigma_nt,
    };
    let raw = if session.is_dir() { session.join("raw.parquet") } else { session.to_path_buf() };
    let provenance = Provenance {
        software_version: magpipe_schemas::columns::SOFTWARE_VERSION.into(),
        created_utc: magpipe_schemas::provenance::utc_now_rfc3339(),
        source: format!("magpipe calibrate {}", session.display()),
        inputs_sha256: [
            ("raw".to_string(), magpipe_schemas::provenance::sha256_file(&raw)?),
            ("instrument".to_string(), magpipe_schemas::provenance::sha256_file(&instrument_path)?),
        ]
        .into_iter()
        .collect(),
    };
    let _span = tracing::info_span!("calibrate", session = %session.display()).entered();
    let (frames, defaulted) = read_frames_with::<RawFrame>(&raw, Absent::Default)?;
    log_defaulted(&raw, &defaulted);
    let mut c = Calibrator::new(inst, opts)?;
    let bar = progress_bar(frames.len() as u64, "calibrating");
    for chunk in frames.chunks(8192) {
        chunk.iter().for_each(|f| c.push(f));
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let mut report = c.finish(provenance)?;
    report.calibration.save(out)?;
    print!("{}", magpipe_calibrate::summary(&report));
    println!("calibration {} written to {}", report.calibration.id, out.display());
    Ok(())
}

fn compare(calibration: &Path, truth_path: &Path) -> Result<()> {
    let est = Calibration::load(calibration)?;
    let truth = Calibration::load(truth_path)?;
    let rows = magpipe_calibrate::compare::compare(&est, &truth);
    if rows.is_empty() {
        bail!("{} and {} have no estimated parameter in common", calibration.display(), truth_path.display());
    }
    print!("{}", magpipe_calibrate::compare::render(&rows));
    Ok(())
}
