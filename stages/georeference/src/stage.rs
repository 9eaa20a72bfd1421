//! The world-frame kinds: `navigation` (a navigation file as a source),
//! `georeference` (corrected frames joined with the navigation, out in NED)
//! and `targets` (passes located in the world frame and merged, with a
//! GeoJSON file beside the stream).

use std::cell::RefCell;
use std::path::PathBuf;

use magpipe_locate::LocateConfig;
use magpipe_physics::geodesy::{Geodetic, LocalFrame};
use magpipe_pipeline::kind::{Kind, ParamContext, ParamProblem, Params, Port, Ports, StageContext};
use magpipe_pipeline::stage::{AnyInlet, Filter, Inlet, Source, StageError, StageStats, run_inputs};
use magpipe_pipeline::transport::FrameSender;
use magpipe_pipeline::transport::shm::{Resume, ShmSender};
use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::instrument::Instrument;
use magpipe_schemas::io::{Absent, read_frames_with};
use magpipe_schemas::{CorrectedFrame, FrameType, GeoFrame, GeoLineFrame, GeoTargetFrame, NavFrame, target_quality};
use serde::Deserialize;

use crate::line_sources::line_frames;
use crate::targets::{MergeConfig, WorldFitConfig, WorldLocator, geojson, target_frames};
use crate::{Georeferencer, Join, LineConfig, LineTracker, MainField, Mounting, NavTrack};

pub static NAVIGATION: Kind<NavigationParams> = Kind::new(
    "navigation",
    "a navigation file (CSV or Parquet with the `nav_frame` columns it has) as a source; a row out of time order or without position or attitude is refused naming the file and row",
    Ports::source(&[FrameType::Nav]),
    run_navigation,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NavigationParams {
    /// The GNSS/INS file (`.csv` or `.parquet`), relative to the pipeline file.
    pub file: PathBuf,
}

impl Params for NavigationParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        ctx.existing("file", &self.file).map(drop)
    }
}

fn run_navigation(ctx: &StageContext<'_>, p: NavigationParams) -> Result<StageStats, StageError> {
    let path = ctx.path(&p.file);
    let (rows, _) = read_frames_with::<NavFrame>(&path, Absent::Default).map_err(|e| ctx.failed(e))?;
    // Refused here, naming the file's row, rather than by the join later.
    NavTrack::new(&rows, None).map_err(|e| ctx.failed(format!("{}: {e}", path.display())))?;
    ctx.run_source(&mut Rows(Some(rows)))
}

struct Rows(Option<Vec<NavFrame>>);

impl Source for Rows {
    type Out = NavFrame;
    fn next_batch(&mut self, out: &mut Vec<NavFrame>) -> Result<bool, StageError> {
        out.extend(self.0.take().unwrap_or_default());
        Ok(false)
    }
}

pub static GEOREFERENCE: Kind<GeoreferenceParams> = Kind::new(
    "georeference",
    "corrected frames and the navigation → `geo_frame` (docs/method.md §9): joined live by time, vectors and tensor in north-east-down, the array centre from the origin and on WGS84, the main field and the total-field anomaly, each frame on its survey line (the track split at its turns as it is flown); frames outside the navigation flagged and counted, clocks that never overlap refused naming both ranges",
    Ports::filter(&[Port::new("corrected", FrameType::Corrected), Port::new("nav", FrameType::Nav)], &[FrameType::Geo]),
    run_georeference,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GeoreferenceParams {
    /// The instrument file (its `[navigation]` lever arm and boresight),
    /// relative to the pipeline file.
    pub instrument: PathBuf,
    /// The local frame's origin, `[lat_deg, lon_deg, height_m]` (default:
    /// the first navigation row).
    pub origin_deg: Option<[f64; 3]>,
    /// The survey's date, `YYYY-MM-DD`, for the World Magnetic Model's main
    /// field and the total-field anomaly.
    pub date: Option<String>,
    /// The survey lines: the stretch of track behind and ahead of a frame
    /// that gives its course, m (default 2; about the line spacing and
    /// under the turns' radius).
    pub line_baseline_m: Option<f64>,
    /// The survey lines: a straight stretch shorter than this is part of a
    /// turn, m (default 10; longer than a third of the turns' radius,
    /// shorter than the lines).
    pub min_line_m: Option<f64>,
}

impl Params for GeoreferenceParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        Instrument::load(&path).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        if let Some([lat, lon, h]) = self.origin_deg {
            ctx.within("origin_deg", lat, -90.0, 90.0, "deg of latitude")?;
            ctx.within("origin_deg", lon, -180.0, 360.0, "deg of longitude")?;
            ctx.within("origin_deg", h, -11_000.0, 100_000.0, "m of height")?;
        }
        if let Some(date) = &self.date {
            let frame = LocalFrame::new(self.origin().unwrap_or(Geodetic::from_deg(0.0, 0.0, 0.0)));
            MainField::new(&frame, date).map_err(|e| ParamProblem::new("date", e))?;
        }
        ctx.within_opt("line_baseline_m", self.line_baseline_m, 0.01, 1e4, "m")?;
        ctx.within_opt("min_line_m", self.min_line_m, 0.0, 1e5, "m")
    }
}

impl GeoreferenceParams {
    /// The local frame's origin, when given.
    pub fn origin(&self) -> Option<Geodetic> {
        self.origin_deg.map(|[lat, lon, h]| Geodetic::from_deg(lat, lon, h))
    }

    /// How the track is split into survey lines.
    pub fn lines(&self) -> LineConfig {
        let d = LineConfig::default();
        LineConfig {
            baseline_m: self.line_baseline_m.unwrap_or(d.baseline_m),
            min_line_m: self.min_line_m.unwrap_or(d.min_line_m),
            ..d
        }
    }
}

fn run_georeference(ctx: &StageContext<'_>, p: GeoreferenceParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let origin = p.origin();
    let main_field = match (&p.date, origin) {
        (Some(date), Some(o)) => Some(MainField::new(&LocalFrame::new(o), date).map_err(|e| ctx.failed(e))?),
        _ => None,
    };
    let geo = Georeferencer { mounting: Mounting::from_spec(&inst.navigation), main_field };
    let mut out = ctx.output_at::<GeoFrame>(0)?.ok_or_else(|| ctx.failed("needs an output for the geo frames"))?;
    out.connect(ctx.opts.consumers.first().copied().unwrap_or(1), ctx.opts.connect_timeout)?;
    // The join depends on the navigation from its start: a restart reads
    // both inputs back; the consumers skip what they already have.
    let whole = Resume::FromStreamStart;
    let mut frames_rx = ctx.input_port::<CorrectedFrame>("corrected", whole)?;
    let mut nav_rx = ctx.input_port::<NavFrame>("nav", whole)?;
    let mut join = Join::new(geo, NavTrack::empty(origin));
    if let (Some(date), None) = (&p.date, origin) {
        join = join.with_main_field_on(date);
    }
    let lines = LineTracker::new(p.lines());
    let state = RefCell::new(JoinState { join, lines, out, sent: 0 });
    let failed = |e: &dyn std::fmt::Display| ctx.failed(e.to_string());
    let mut stats = {
        let mut frames = Inlet::new(ctx.port_stream("corrected"), &mut frames_rx, |b: &[CorrectedFrame]| {
            state.borrow_mut().frames(b)
        });
        let mut nav = Inlet::new(ctx.port_stream("nav"), &mut nav_rx, |b: &[NavFrame]| {
            state.borrow_mut().nav(b).map_err(|e| failed(&e))
        });
        let mut inputs: [&mut dyn AnyInlet; 2] = [&mut frames, &mut nav];
        run_inputs(&ctx.opts, &mut inputs)?
    };
    let mut s = state.into_inner();
    if !stats.interrupted {
        let mut rest = Vec::new();
        let counts = s.join.finish(&mut rest).map_err(|e| failed(&e))?;
        s.send(&rest)?;
        if counts.before + counts.after > 0 {
            tracing::warn!(
                stage = %ctx.name(),
                before = counts.before,
                after = counts.after,
                "frames outside the navigation's time span went out without a position (flag NAV_MISSING)"
            );
        }
        stats.counters = vec![("nav_missing_before", counts.before), ("nav_missing_after", counts.after)];
    }
    // Interrupted too: what the tracker holds goes out, judged on the
    // track so far (the join's frames waiting for the navigation do not).
    let mut last = Vec::new();
    s.lines.finish(&mut last);
    s.send_labelled(&last)?;
    stats.counters.push(("lines", u64::from(s.lines.lines())));
    s.out.end()?;
    s.out.await_consumers()?;
    stats.frames_out = s.sent;
    stats.sent = vec![s.sent];
    Ok(stats)
}

struct JoinState {
    join: Join,
    lines: LineTracker,
    out: magpipe_pipeline::transport::shm::ShmSender<GeoFrame>,
    sent: u64,
}

impl JoinState {
    fn frames(&mut self, b: &[CorrectedFrame]) -> Result<(), StageError> {
        let mut made = Vec::with_capacity(b.len());
        self.join.push_frames(b, &mut made);
        self.send(&made)
    }

    fn nav(&mut self, b: &[NavFrame]) -> Result<(), String> {
        let mut made = Vec::new();
        self.join.push_nav(b, &mut made).map_err(|e| e.to_string())?;
        self.send(&made).map_err(|e| e.to_string())
    }

    /// Joined frames, out once their line is known.
    fn send(&mut self, frames: &[GeoFrame]) -> Result<(), StageError> {
        let mut labelled = Vec::with_capacity(frames.len());
        self.lines.push(frames, &mut labelled);
        self.send_labelled(&labelled)
    }

    fn send_labelled(&mut self, frames: &[GeoFrame]) -> Result<(), StageError> {
        if !frames.is_empty() {
            self.out.send(frames)?;
            self.sent += frames.len() as u64;
        }
        Ok(())
    }
}

pub static TARGETS: Kind<TargetsParams> = Kind::new(
    "targets",
    "geo frames → one `geo_target` per point source and, on a second output, one `geo_line` per straight segment of a pipe or cable, at the end of the stream (docs/method.md §9): each pass located where the navigation put the array, the passes of one dipole merged, the passes of one line fitted together (a current or a magnetised pipe, joined at bends), each target's misfit said; and `RUN/targets.geojson` for a GIS",
    Ports::filter(&[Port::new("geo", FrameType::Geo)], &[FrameType::GeoTarget, FrameType::GeoLine]),
    run_targets,
);

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetsParams {
    /// The instrument file (the array's layout: its sensors' positions),
    /// relative to the pipeline file.
    pub instrument: PathBuf,
    /// The calibration the frames were corrected with, relative to the
    /// pipeline file: the fits then put the sensors where its relative pose
    /// does (docs/method.md §9, *Line sources*); without, at the
    /// instrument's nominal positions.
    pub calibration: Option<PathBuf>,
    /// Normalised source strength that starts a pass, nT/m (default 5).
    pub threshold_nt_per_m: Option<f64>,
    /// Above this relative misfit to a dipole (`misfit_rel`) a target is not
    /// taken for a dipole (default 0.2).
    pub misfit_limit: Option<f64>,
    /// The GeoJSON file of the targets, in the run directory (default
    /// `targets.geojson`).
    pub geojson: Option<PathBuf>,
}

impl Params for TargetsParams {
    fn check(&self, ctx: &ParamContext<'_>) -> Result<(), ParamProblem> {
        let path = ctx.existing("instrument", &self.instrument)?;
        let inst = Instrument::load(&path).map_err(|e| ParamProblem::new("instrument", e.to_string()))?;
        if let Some(c) = &self.calibration {
            let cal = Calibration::load(&ctx.existing("calibration", c)?)
                .map_err(|e| ParamProblem::new("calibration", e.to_string()))?;
            if cal.instrument_id != inst.id {
                return Err(ParamProblem::new(
                    "calibration",
                    format!("is for instrument `{}`, the instrument file is `{}`", cal.instrument_id, inst.id),
                ));
            }
        }
        ctx.within_opt("threshold_nt_per_m", self.threshold_nt_per_m, 1e-6, 1e6, "nT/m")?;
        ctx.within_opt("misfit_limit", self.misfit_limit, 1e-6, 10.0, "(a ratio)")
    }
}

fn run_targets(ctx: &StageContext<'_>, p: TargetsParams) -> Result<StageStats, StageError> {
    let inst = Instrument::load(&ctx.path(&p.instrument)).map_err(|e| ctx.failed(e))?;
    let mut locate = LocateConfig::default();
    if let Some(t) = p.threshold_nt_per_m {
        locate.threshold_nt_per_m = t;
    }
    let mut merge = MergeConfig::default();
    if let Some(m) = p.misfit_limit {
        merge.misfit_limit = m;
    }
    let geojson = ctx.run_dir.join(p.geojson.unwrap_or_else(|| "targets.geojson".into()));
    let mut lines = ctx.output_at::<GeoLineFrame>(1)?;
    if let Some(l) = lines.as_mut() {
        l.connect(ctx.opts.consumers.get(1).copied().unwrap_or(1), ctx.opts.connect_timeout)?;
    }
    let fit = match &p.calibration {
        Some(c) => WorldFitConfig::for_calibration(&inst, &Calibration::load(&ctx.path(c)).map_err(|e| ctx.failed(e))?),
        None => WorldFitConfig::for_instrument(&inst),
    };
    let mut filter = TargetsFilter {
        locator: WorldLocator::new(locate, fit),
        merge,
        geojson,
        stage: ctx.name().into(),
        lines,
        lines_sent: 0,
    };
    // A pass depends on every frame before it: a restart starts over.
    let mut stats = ctx.run_filter_outputs(&mut filter, Resume::FromStreamStart, 0..1)?;
    if let Some(l) = filter.lines.as_mut() {
        l.await_consumers()?;
        stats.sent[1] = filter.lines_sent;
        stats.frames_out += filter.lines_sent;
    }
    Ok(stats)
}

struct TargetsFilter {
    locator: WorldLocator,
    merge: MergeConfig,
    geojson: PathBuf,
    stage: String,
    /// The `geo_line` output, when the pipeline names one.
    lines: Option<ShmSender<GeoLineFrame>>,
    lines_sent: u64,
}

impl Filter for TargetsFilter {
    type In = GeoFrame;
    type Out = GeoTargetFrame;
    fn process(&mut self, input: &[GeoFrame], _: &mut Vec<GeoTargetFrame>) -> Result<(), StageError> {
        input.iter().for_each(|f| self.locator.push(f));
        Ok(())
    }
    fn finish(&mut self, out: &mut Vec<GeoTargetFrame>) -> Result<(), StageError> {
        self.locator.finish();
        let found = self.locator.targets(&self.merge);
        let rows = target_frames(&found.targets, &self.merge);
        let lines = line_frames(&found.lines);
        let text = serde_json::to_string_pretty(&geojson(&rows, &lines)).unwrap_or_default();
        std::fs::write(&self.geojson, text).map_err(|e| {
            StageError::failed(
                self.stage.clone(),
                format!("{}: {e} (is the disk full or the run directory read-only?)", self.geojson.display()),
            )
        })?;
        let c = self.locator.counts();
        let not_dipoles = rows.iter().filter(|r| r.quality & target_quality::NOT_A_DIPOLE != 0).count();
        tracing::info!(
            passes = c.passes,
            not_located = c.passes_not_located,
            targets = rows.len(),
            not_dipoles,
            line_segments = lines.len(),
            weak_not_reported = found.weak,
            "targets"
        );
        if let Some(l) = self.lines.as_mut() {
            l.send(&lines)?;
            l.end()?;
            self.lines_sent = lines.len() as u64;
        }
        out.extend(rows);
        Ok(())
    }

    fn interrupted(&mut self) -> Result<(), StageError> {
        // Ended without rows: a part of the survey locates nothing.
        if let Some(l) = self.lines.as_mut() {
            l.end()?;
        }
        Ok(())
    }
}
