//! Targets in the world frame, merged across passes (docs/method.md §9
//! eqs. 22–24): each pass located where the navigation put the array — in
//! the world frame the track need not be straight nor the attitude steady
//! (eq. 23) — or a platform-frame solution turned into NED at its frame's
//! pose; the solutions of one source, seen from several lines, combined
//! into one target by their inverse covariances (eq. 22); how far each is
//! from a dipole, said (eq. 24).

use magpipe_locate::{LocateConfig, Passes, centred_means};
use magpipe_physics::dipole;
use magpipe_schemas::{GeoFrame, GeoLineFrame, GeoTargetFrame, N_SENSORS, TargetFrame, target_quality};
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

use crate::line_sources::{self, GroupConfig, LinePass, LineSegment};
use crate::{Mounting, NavSample, tensor};
use magpipe_physics::geodesy::Geodetic;
use magpipe_physics::line_source::Segment;
use magpipe_physics::tensor_invariants::nss_of_components;

/// One pass's solution in NED.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSolution {
    /// `seq` of the pass's strongest frame.
    pub seq: u64,
    pub t_s: f64,
    /// From the local origin, NED, m, and its covariance, m².
    pub position_ned_m: Vector3<f64>,
    pub position_cov_m2: Matrix3<f64>,
    pub moment_ned_am2: Vector3<f64>,
    pub moment_cov_am4: Matrix3<f64>,
    /// Peak normalised source strength of the pass, nT/m.
    pub nss_peak_nt_per_m: f64,
    /// What the dipole fit leaves of the sensors' differences beyond their
    /// noise over what it explains (eq. 24); NaN when not known.
    pub misfit_rel: f64,
    /// A point of the pass on WGS84 — the array centre at the peak, from
    /// the local origin and as latitude/longitude — that places the target
    /// on the map; `None` without a geodetic origin.
    pub anchor: Option<(Vector3<f64>, Geodetic)>,
    /// From the array at the pass's peak to the source, m.
    pub range_m: f64,
    /// The tensor's middle eigenvalue over its largest (magnitudes),
    /// median over the pass (eq. 24): near 0 for a line source, whose field
    /// does not change along it; 0.3–0.5 for a dipole. NaN when not known.
    pub middle_eigenvalue_ratio: f64,
}

/// The solution of `t` at the pose `nav` of its frame: the array centre
/// plus the target's offset, both turned into NED (the locator's σ are
/// per axis of the array, taken as independent).
pub fn to_world(t: &TargetFrame, nav: &NavSample, mounting: &Mounting) -> WorldSolution {
    let r_platform = nav.attitude.to_rotation_matrix();
    let m = (r_platform * mounting.boresight).into_inner();
    let centre = nav.position_ned_m + r_platform * mounting.lever_m;
    let cov = |s: [f64; 3]| m * Matrix3::from_diagonal(&Vector3::from(s).map(|s| s * s)) * m.transpose();
    WorldSolution {
        seq: t.seq,
        t_s: t.t_s,
        position_ned_m: centre + m * Vector3::from(t.position_m),
        position_cov_m2: cov(t.position_sigma_m),
        moment_ned_am2: m * Vector3::from(t.moment_am2),
        moment_cov_am4: cov(t.moment_sigma_am2),
        nss_peak_nt_per_m: t.nss_peak_nt_per_m,
        misfit_rel: f64::NAN,
        range_m: Vector3::from(t.position_m).norm(),
        middle_eigenvalue_ratio: f64::NAN,
        anchor: nav.geodetic[0].is_finite().then(|| {
            let [lat_rad, lon_rad, height_m] = nav.geodetic;
            (nav.position_ned_m, Geodetic { lat_rad, lon_rad, height_m })
        }),
    }
}

/// What Euler's first guess (eq. 23a) assumes about the noise (the dipole
/// fit measures its own from the frames), and the array's layout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldFitConfig {
    /// The navigation's attitude noise, 1σ per angle, deg: it turns the
    /// Earth's field (tens of thousands of nT) by as much in NED, across the
    /// field only.
    pub attitude_sigma_deg: f64,
    /// The noise of the array-centre field, 1σ per component, nT.
    pub field_sigma_nt: f64,
    /// The sensors' positions in the array's axes, m: their mean is the
    /// array centre, where the navigation's lever arm places it.
    pub sensor_offsets_m: [Vector3<f64>; N_SENSORS],
}

impl WorldFitConfig {
    /// For the array of `inst` at its nominal positions, with the default
    /// noises.
    pub fn for_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        Self {
            attitude_sigma_deg: 0.05,
            field_sigma_nt: 0.5,
            sensor_offsets_m: std::array::from_fn(|k| Vector3::from(inst.sensors[k].position_m)),
        }
    }

    /// The sensors where the calibration `cal` put them (its relative
    /// pose, docs/method.md §6), those it has no pose for where `inst`
    /// puts them: the positions the correction computed the tensor with.
    /// A sensor a couple of centimetres from its nominal place biases what
    /// the fits see of a source a few metres away by as much in parts.
    pub fn for_calibration(
        inst: &magpipe_schemas::instrument::Instrument,
        cal: &magpipe_schemas::calibration::Calibration,
    ) -> Self {
        let mut fit = Self::for_instrument(inst);
        for (k, spec) in inst.sensors.iter().enumerate().take(N_SENSORS) {
            if let Some(pose) = cal.sensor(&spec.id).and_then(|s| s.pose.as_ref()) {
                fit.sensor_offsets_m[k] = Vector3::from(pose.position_m);
            }
        }
        fit
    }
}

/// Passes located in the world frame, kept with their frames until the
/// stream ends: then each is located again without the fields of the
/// targets found beside it (eq. 22a).
pub struct WorldLocator {
    passes: Passes<GeoFrame>,
    fit: WorldFitConfig,
    located: Vec<(Vec<(GeoFrame, f64)>, WorldSolution)>,
    /// Strong passes no dipole located (a line's, often), for the line
    /// fits: their frames and their peak's time, strength and anchor.
    unlocated: Vec<(Vec<(GeoFrame, f64)>, WorldSolution)>,
}

impl WorldLocator {
    pub fn new(cfg: LocateConfig, fit: WorldFitConfig) -> Self {
        Self { passes: Passes::new(cfg), fit, located: Vec::new(), unlocated: Vec::new() }
    }

    pub fn counts(&self) -> magpipe_locate::LocateCounts {
        self.passes.counts
    }

    /// Each located pass's solution, in the order the passes ended.
    pub fn solutions(&self) -> Vec<WorldSolution> {
        self.located.iter().map(|(_, s)| s.clone()).collect()
    }

    /// Takes a frame; locates a pass when one has just ended.
    pub fn push(&mut self, f: &GeoFrame) {
        for pass in self.passes.push(f) {
            self.locate(pass);
        }
    }

    /// Ends the stream: locates an open pass.
    pub fn finish(&mut self) {
        for pass in self.passes.finish() {
            self.locate(pass);
        }
    }

    fn locate(&mut self, pass: Vec<(GeoFrame, f64)>) {
        let cfg = self.passes.config();
        // Kept for the second round: the frames either fit uses (above
        // FIT_FRACTION of the peak, and the half window of the means
        // beyond them), not the pass's quiet tails.
        let Some(top) = (0..pass.len()).max_by(|&a, &b| pass[a].1.total_cmp(&pass[b].1)) else { return };
        let peak = pass[top].1;
        let used = |(_, v): &&(GeoFrame, f64)| *v >= FIT_FRACTION * peak;
        let first = pass.iter().position(|p| used(&p)).unwrap_or(0);
        let last = pass.iter().rposition(|p| used(&p)).unwrap_or(pass.len() - 1);
        let h = cfg.smooth_frames / 2;
        let kept = || pass[first.saturating_sub(h)..(last + h + 1).min(pass.len())].to_vec();
        match locate_world(&pass, cfg, &self.fit) {
            Some(s) => self.located.push((kept(), s)),
            None => {
                if peak >= WEAK * cfg.threshold_nt_per_m {
                    let f = &pass[top].0;
                    let [lat, lon, height_m] = f.geodetic;
                    let at = Vector3::from(f.position_ned_m);
                    let unknown = WorldSolution {
                        seq: f.seq,
                        t_s: f.t_s,
                        position_ned_m: Vector3::repeat(f64::NAN),
                        position_cov_m2: Matrix3::repeat(f64::NAN),
                        moment_ned_am2: Vector3::repeat(f64::NAN),
                        moment_cov_am4: Matrix3::repeat(f64::NAN),
                        nss_peak_nt_per_m: peak,
                        misfit_rel: f64::NAN,
                        anchor: lat.is_finite().then(|| (at, Geodetic::from_deg(lat, lon, height_m))),
                        range_m: f64::NAN,
                        middle_eigenvalue_ratio: f64::NAN,
                    };
                    self.unlocated.push((kept(), unknown));
                }
                self.passes.not_located(&pass)
            }
        }
    }

    /// The targets (eq. 22) and the line sources (eqs. 27–28): the passes
    /// merged; the lines found among the passes that are not a dipole's,
    /// without the point targets' fields ([`Self::line_sources`]); each
    /// pass located again with the fields of the point targets it does not
    /// belong to and of every line taken out of its frames — a source's
    /// field beside a pass is what biases it most where targets lie a few
    /// metres apart — kept where it fits better, and merged again
    /// (eq. 22a); where there are lines, the lines found again without
    /// those targets and the passes located once more. A pass that is not
    /// strong once the lines are out was theirs, and goes; a pass of a line
    /// is a point target only where a dipole is left. A target whose
    /// passes are all weak (peaks under twice the threshold) is not
    /// reported: a detection in the noise, only counted.
    pub fn targets(&self, cfg: &MergeConfig) -> Found {
        let strong = WEAK * self.passes.config().threshold_nt_per_m;
        let reported = |t: &MergedTarget| t.nss_peak_nt_per_m >= strong;
        let first = merge(&self.solutions(), cfg);
        let points: Vec<&MergedTarget> = first.iter().filter(|t| t.is_point(cfg) && reported(t)).collect();
        // The lines first from the passes as they are: a first-round point
        // target may be a bend's or a crossing's field, not a dipole.
        let mut lines = self.line_sources(&[], cfg);
        let mut merged = merge(&self.relocated(&points, &lines, cfg), cfg);
        if !lines.is_empty() {
            let points: Vec<&MergedTarget> = merged.iter().filter(|t| t.is_point(cfg) && reported(t)).collect();
            // Now also without the dipoles found in the lines' passes once
            // the lines were out.
            lines = self.line_sources(&points, cfg);
            merged = merge(&self.relocated(&points, &lines, cfg), cfg);
        }
        let (kept, weak): (Vec<MergedTarget>, Vec<MergedTarget>) = merged.into_iter().partition(reported);
        Found { targets: kept, weak: weak.len(), lines }
    }

    /// The frames of `pass` without the fields of `lines` but the
    /// `except`th.
    fn without(&self, pass: &[(GeoFrame, f64)], lines: &[Segment], except: Option<usize>) -> Vec<GeoFrame> {
        pass.iter()
            .map(|(f, _)| {
                let mut f = *f;
                for (k, l) in lines.iter().enumerate() {
                    if Some(k) != except {
                        self.fit.remove_line(&mut f, l);
                    }
                }
                f
            })
            .collect()
    }

    /// Each located pass again, without the fields of the targets `points`
    /// it does not belong to and of `lines` (eq. 22a).
    fn relocated(&self, points: &[&MergedTarget], lines: &[LineSegment], cfg: &MergeConfig) -> Vec<WorldSolution> {
        let lcfg = self.passes.config();
        let strong = WEAK * lcfg.threshold_nt_per_m;
        let line_fields: Vec<Segment> = lines.iter().map(|l| l.as_segment(BEYOND_M)).collect();
        let on_line: Vec<u64> = lines.iter().flat_map(|l| l.passes.iter().copied()).collect();
        self.located
            .iter()
            .filter_map(|(pass, s)| {
                let others: Vec<&&MergedTarget> = points.iter().filter(|t| !t.passes.contains(&s.seq)).collect();
                if others.is_empty() && line_fields.is_empty() {
                    return Some(s.clone());
                }
                let mut cleaned: Vec<(GeoFrame, f64)> = pass
                    .iter()
                    .map(|(f, v)| {
                        let mut f = *f;
                        for t in &others {
                            self.fit.remove_dipole(&mut f, &t.position_ned_m, &t.moment_ned_am2);
                        }
                        for l in &line_fields {
                            self.fit.remove_line(&mut f, l);
                        }
                        (f, *v)
                    })
                    .collect();
                // What is left once the lines are out: the pass's own source,
                // a dipole beside a line, or only the noise where the pass
                // was a line's (also one that no line fit took in).
                if !line_fields.is_empty() && !restrengthen(&mut cleaned, lcfg.smooth_frames, strong) {
                    return None;
                }
                // The pass keeps its name (its targets list it by it), though
                // its strongest frame may be another now.
                let again =
                    locate_world(&cleaned, lcfg, &self.fit).map(|b| WorldSolution { seq: s.seq, t_s: s.t_s, ..b });
                if on_line.contains(&s.seq) {
                    return again.filter(|b| b.misfit_rel <= cfg.misfit_limit);
                }
                // A pass beside a line, mostly its flank (the lines make
                // half its strength and more where it peaked), that no
                // dipole explains once they are out: the line's too.
                let point = |b: &WorldSolution| {
                    !(b.misfit_rel > cfg.misfit_limit || b.middle_eigenvalue_ratio < cfg.line_limit)
                };
                let top = pass.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map(|p| p.0);
                let share = top.map_or(0.0, |f| {
                    let g: Matrix3<f64> =
                        line_fields.iter().map(|l| line_gradient(l, &Vector3::from(f.position_ned_m))).sum();
                    nss_of_components(&[g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]])
                });
                if share >= 0.5 * s.nss_peak_nt_per_m && !again.as_ref().is_some_and(point) {
                    return None;
                }
                Some(match again {
                    Some(better)
                        if better.misfit_rel.partial_cmp(&s.misfit_rel) != Some(std::cmp::Ordering::Greater) =>
                    {
                        better
                    }
                    _ => s.clone(),
                })
            })
            .collect()
    }

    /// The line sources (eqs. 27–28), strongest first: every strong pass
    /// that belongs to none of the point targets `points` (a pass with a
    /// dipole in it serves the dipole: what the dipole's fit leaves there
    /// would bias the line), without their fields, each fitted with a line; the passes that a line explains (misfit within the limit)
    /// grouped, and the group of most passes fitted together into a
    /// segment; its field taken out of every pass and the rest fitted
    /// again, until no three passes agree on a line — so a pass at a
    /// crossing serves both lines. Then segments joined at bends, and each
    /// fitted again without the others' fields. A line seen by fewer than
    /// three passes stays passes (targets that are not dipoles).
    pub fn line_sources(&self, points: &[&MergedTarget], cfg: &MergeConfig) -> Vec<LineSegment> {
        let lcfg = self.passes.config();
        let strong = WEAK * lcfg.threshold_nt_per_m;
        let offsets = &self.fit.sensor_offsets_m;
        let candidates: Vec<(&WorldSolution, Vec<(GeoFrame, f64)>)> = self
            .located
            .iter()
            .chain(&self.unlocated)
            .filter(|(_, s)| s.nss_peak_nt_per_m >= strong && !points.iter().any(|t| t.passes.contains(&s.seq)))
            .map(|(pass, s)| {
                let cleaned = pass
                    .iter()
                    .map(|(f, v)| {
                        let mut f = *f;
                        for t in points {
                            self.fit.remove_dipole(&mut f, &t.position_ned_m, &t.moment_ned_am2);
                        }
                        (f, *v)
                    })
                    .collect();
                (s, cleaned)
            })
            .collect();
        // Candidate `c` without the fields of `lines` but the `except`th:
        // its line fit, and its frames; `None` where too little is left or
        // no line explains it.
        let fitted_pass = |c: usize, lines: &[Segment], except: Option<usize>| {
            let (s, pass) = &candidates[c];
            let mut pass = pass.clone();
            if lines.iter().enumerate().any(|(k, _)| Some(k) != except) {
                for (f, _) in pass.iter_mut() {
                    for (k, l) in lines.iter().enumerate() {
                        if Some(k) != except {
                            self.fit.remove_line(f, l);
                        }
                    }
                }
                if !restrengthen(&mut pass, lcfg.smooth_frames, strong) {
                    return None;
                }
            }
            let frames: Vec<GeoFrame> = pass.iter().map(|(f, _)| *f).collect();
            let fit = line_sources::fit_pass(&pass, &frames, offsets, lcfg.smooth_frames)?;
            if fit.misfit_rel > cfg.misfit_limit {
                return None;
            }
            let top = pass.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
            let (g, x) = (&fit.geometry, Vector3::from(top.0.position_ned_m));
            let crossing_ned_m = g.point_ned_m + g.direction() * g.direction().dot(&(x - g.point_ned_m));
            let lp = LinePass {
                seq: s.seq,
                t_s: s.t_s,
                fit,
                crossing_ned_m,
                nss_peak_nt_per_m: s.nss_peak_nt_per_m,
                anchor: s.anchor,
            };
            Some((lp, frames))
        };
        let gcfg = GroupConfig::default();
        // Each segment with its passes and their candidates.
        let mut found: Vec<(LineSegment, Vec<LinePass>, Vec<usize>)> = Vec::new();
        while found.len() < MAX_LINE_SEGMENTS {
            let fields: Vec<Segment> = found.iter().map(|f| f.0.as_segment(f.0.spacing_m)).collect();
            let fits: Vec<(usize, LinePass, Vec<GeoFrame>)> = (0..candidates.len())
                .filter_map(|c| fitted_pass(c, &fields, None).map(|(lp, frames)| (c, lp, frames)))
                .collect();
            let passes: Vec<LinePass> = fits.iter().map(|f| f.1.clone()).collect();
            let best = line_sources::group(&passes, &gcfg)
                .into_iter()
                .filter(|g| g.len() >= MIN_LINE_PASSES)
                .max_by_key(|g| g.len());
            let Some(best) = best else { break };
            let members: Vec<&LinePass> = best.iter().map(|&i| &passes[i]).collect();
            let frames: Vec<&[GeoFrame]> = best.iter().map(|&i| fits[i].2.as_slice()).collect();
            let Some(seg) = line_sources::segment(&members, &frames, offsets, &members[0].fit.geometry) else { break };
            found.push((seg, members.into_iter().cloned().collect(), best.iter().map(|&i| fits[i].0).collect()));
        }
        // Each segment grown by the passes that agree with it once the
        // others' fields are out of them (a pass beside another line or at
        // a crossing, that no line explained before), and fitted again —
        // a few times over, as each one's fit frees the others' passes
        // (at a bend, both legs reach into the same passes).
        let mut segments: Vec<LineSegment> = found.iter().map(|f| f.0.clone()).collect();
        let bends = line_sources::find_bends(&segments, &gcfg);
        line_sources::join_bends(&mut segments, &bends);
        for _ in 0..GROW_ROUNDS {
            let fields: Vec<Segment> = segments.iter().map(|l| l.as_segment(BEYOND_M)).collect();
            for (k, (seg, members, cands)) in found.iter_mut().enumerate() {
                let (mut grown, mut grown_cands, mut frames) = (Vec::new(), Vec::new(), Vec::new());
                for (c, (_, pass)) in candidates.iter().enumerate() {
                    let member = cands.iter().position(|m| *m == c);
                    let fitted = fitted_pass(c, &fields, Some(k));
                    let (lp, f) = match (member, fitted) {
                        (_, Some((lp, f)))
                            if member.is_some() || line_sources::agrees(&seg.fit, &lp, &gcfg).is_some() =>
                        {
                            (lp, f)
                        }
                        // A member stays one: near a bend its own line ends,
                        // which a pass's fit to an infinite line cannot say.
                        (Some(i), _) => (members[i].clone(), self.without(pass, &fields, Some(k))),
                        _ => continue,
                    };
                    grown.push(lp);
                    grown_cands.push(c);
                    frames.push(f);
                }
                let refs: Vec<&[GeoFrame]> = frames.iter().map(|f| f.as_slice()).collect();
                let lps: Vec<&LinePass> = grown.iter().collect();
                if lps.len() < MIN_LINE_PASSES {
                    continue;
                }
                let model =
                    if segments[k].joined.contains(&true) { segments[k].model(BEYOND_M) } else { seg.fit.geometry };
                let r = line_sources::segment(&lps, &refs, offsets, &model);
                if let Some(s) = r {
                    *seg = s;
                    *members = grown;
                    *cands = grown_cands;
                }
            }
            segments = found.iter().map(|f| f.0.clone()).collect();
            line_sources::join_bends(&mut segments, &bends);
        }
        segments
    }
}

/// A line seen to a free end goes on this far, m, where its field is taken
/// out of the frames beside it (the survey ended there, or the line did:
/// either way no pass beyond saw another source there).
const BEYOND_M: f64 = 1000.0;

/// A line is seen by this many passes at least: two passes over a
/// shallow dipole agree on a line through it within the noise.
const MIN_LINE_PASSES: usize = 3;

/// How many times the segments are grown and fitted again.
const GROW_ROUNDS: usize = 3;

/// At most this many segments are sought in one survey.
const MAX_LINE_SEGMENTS: usize = 64;

/// What the survey found (eqs. 22–28).
#[derive(Debug, Clone)]
pub struct Found {
    /// The point targets, and the line sources' passes that leave a dipole.
    pub targets: Vec<MergedTarget>,
    /// Targets seen by weak passes only, not reported.
    pub weak: usize,
    pub lines: Vec<LineSegment>,
}

/// The gradient of `line`'s field at `x`, nT/m, by central differences over
/// a millimetre (the field changes over the line's distance, a metre and
/// more).
fn line_gradient(line: &Segment, x: &Vector3<f64>) -> Matrix3<f64> {
    let h = 1e-3;
    Matrix3::from_columns(&std::array::from_fn::<_, 3, _>(|c| {
        let e = Vector3::ith(c, h);
        (line.field_nt(&(x + e)) - line.field_nt(&(x - e))) / (2.0 * h)
    }))
}

/// Sets the normalised source strength of each of `pass`'s frames anew, as
/// the pass finder smooths it (the tensor averaged over the last `smooth`
/// frames), once fields were taken out of its frames; whether something of
/// its own is left: a peak still `strong`, or at least half what it was
/// (a weak source beside a line keeps most of its strength; a line's pass
/// without the line keeps its noise).
fn restrengthen(pass: &mut [(GeoFrame, f64)], smooth: usize, strong: f64) -> bool {
    let before = pass.iter().map(|p| p.1).fold(0.0, f64::max);
    let g: Vec<[f64; 5]> = pass.iter().map(|(f, _)| f.gradient_ned_nt_per_m).collect();
    for (j, p) in pass.iter_mut().enumerate() {
        let window = &g[(j + 1).saturating_sub(smooth.max(1))..=j];
        let mean: [f64; 5] = std::array::from_fn(|i| window.iter().map(|w| w[i]).sum::<f64>() / window.len() as f64);
        p.1 = nss_of_components(&mean);
    }
    let after = pass.iter().map(|p| p.1).fold(0.0, f64::max);
    after >= strong || after >= 0.5 * before
}

impl WorldFitConfig {
    /// `f` without the field `field` (NED, nT, at a point NED from the
    /// origin) and its gradient `gradient` at the array centre: at each
    /// sensor, at the centre, in the tensor.
    fn remove_field(&self, f: &mut GeoFrame, field: impl Fn(&Vector3<f64>) -> Vector3<f64>, gradient: Matrix3<f64>) {
        let r = crate::array_axes(f);
        let centre = Vector3::from(f.position_ned_m);
        let mean = self.sensor_offsets_m.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
        let mut sum = Vector3::zeros();
        for (k, o) in self.sensor_offsets_m.iter().enumerate() {
            let b = field(&(centre + r * (o - mean)));
            f.b_ned_nt[k] = (Vector3::from(f.b_ned_nt[k]) - b).into();
            sum += b;
        }
        f.centre_ned_nt = (Vector3::from(f.centre_ned_nt) - sum / N_SENSORS as f64).into();
        let g = gradient;
        let g5 = [g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]];
        f.gradient_ned_nt_per_m = std::array::from_fn(|i| f.gradient_ned_nt_per_m[i] - g5[i]);
    }

    /// `f` without the field of a dipole at `source_ned_m` of moment
    /// `moment_ned_am2`.
    fn remove_dipole(&self, f: &mut GeoFrame, source_ned_m: &Vector3<f64>, moment_ned_am2: &Vector3<f64>) {
        let g = dipole::jacobian_position(&(Vector3::from(f.position_ned_m) - source_ned_m), moment_ned_am2);
        self.remove_field(f, |x| dipole::field_nt(&(x - source_ned_m), moment_ned_am2), g);
    }

    /// `f` without the field of the line segment `line`.
    fn remove_line(&self, f: &mut GeoFrame, line: &Segment) {
        let g = line_gradient(line, &Vector3::from(f.position_ned_m));
        self.remove_field(f, |x| line.field_nt(x), g);
    }
}

/// Above this misfit a pass's σ take in the model's failure (eq. 24a):
/// the dipoles of the twin's grid leave 0–0.14 (the noise of the estimate
/// itself reaches 0.09).
const MISFIT_WIDENS: f64 = 0.15;

/// The dipole fit uses the pass's frames above this fraction of its peak
/// strength: more of its flanks than Euler's core, which the fit, having no
/// noise in its design, can use.
const FIT_FRACTION: f64 = 0.2;

/// One pass as one Euler deconvolution in the world frame (eq. 23): with
/// the array at the known `x_j`, `G_j (x_j − x_s) = −3 (B_j − B_bg(s_j))`
/// for a dipole at `x_s` in a background that changes linearly along the
/// pass, `B_bg(s) = B₀ + s β` (the main field, when the frames carry it,
/// taken out first; the field of sources beside the pass is what changes),
/// linear in the nine unknowns: `G_j x_s + 3 B₀ + 3 s_j β = G_j x_j + 3 B_j`.
///
/// Each frame's three equations are weighted by the inverse of their noise
/// (eq. 23a): along the field by the field's own noise, across it also by
/// the attitude's — so with a noisy INS the fit leans on the field's
/// magnitude, which no attitude turns. The tensor's own noise sits in the
/// design matrix and pulls the solution towards the track (shallower): it
/// is the first guess of the dipole fit to the pass's own frames
/// ([`crate::dipole_fit`], eq. 24), whose solution is the pass's.
fn locate_world(all: &[(GeoFrame, f64)], cfg: &LocateConfig, fit: &WorldFitConfig) -> Option<WorldSolution> {
    let (core_fraction, smooth) = (cfg.core_fraction, cfg.smooth_frames);
    let top = (0..all.len()).max_by(|&a, &b| all[a].1.total_cmp(&all[b].1))?;
    let floor = core_fraction * all[top].1;
    let h = smooth / 2;
    let field = |f: &GeoFrame| -> [f64; 3] {
        let main = Vector3::from(f.main_field_ned_nt);
        let b = Vector3::from(f.centre_ned_nt);
        if main.iter().all(|v| v.is_finite()) { (b - main).into() } else { b.into() }
    };
    let g = centred_means(&all.iter().map(|(f, _)| f.gradient_ned_nt_per_m).collect::<Vec<_>>(), h);
    let b = centred_means(&all.iter().map(|(f, _)| field(f)).collect::<Vec<_>>(), h);
    let total = centred_means(&all.iter().map(|(f, _)| f.centre_ned_nt).collect::<Vec<_>>(), h);
    let x = centred_means(&all.iter().map(|(f, _)| f.position_ned_m).collect::<Vec<_>>(), h);
    let core: Vec<usize> = (0..all.len()).filter(|&j| all[j].1 >= floor).collect();
    let n = core.len();
    if n < 5 {
        return None;
    }
    // Averaged over the window the noises shrink by √smooth alike: only
    // their ratio weights the equations.
    let weight = |j: usize| {
        let bt = Vector3::from(total[j]);
        let uu = (bt / bt.norm()) * (bt / bt.norm()).transpose();
        let across_nt = fit.field_sigma_nt.hypot(fit.attitude_sigma_deg.to_radians() * bt.norm());
        uu / fit.field_sigma_nt + (Matrix3::identity() - uu) / across_nt
    };
    let (xp, first, last) = (Vector3::from(x[top]), Vector3::from(x[core[0]]), Vector3::from(x[core[n - 1]]));
    let along = (last - first).try_normalize(1e-9).unwrap_or_else(Vector3::x);
    let mut a = DMatrix::zeros(3 * n, 9);
    let mut z = DVector::zeros(3 * n);
    let mut rows = Vec::with_capacity(n);
    for (k, &j) in core.iter().enumerate() {
        let (w, gj, xj, bj) = (weight(j), tensor(&g[j]), Vector3::from(x[j]), Vector3::from(b[j]));
        let s_m = (xj - xp).dot(&along);
        let (wg, y) = (w * gj, w * (gj * xj + 3.0 * bj));
        for i in 0..3 {
            for c in 0..3 {
                a[(3 * k + i, c)] = wg[(i, c)];
                a[(3 * k + i, 3 + c)] = 3.0 * w[(i, c)];
                a[(3 * k + i, 6 + c)] = 3.0 * w[(i, c)] * s_m;
            }
            z[3 * k + i] = y[i];
        }
        rows.push((w, gj, xj, bj, s_m));
    }
    let normal = a.tr_mul(&a);
    let rhs = a.tr_mul(&z);
    let cov_unit = normal.try_inverse()?;
    let u = &cov_unit * rhs;
    if u.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let residual = &a * &u - &z;
    let rss = residual.norm_squared();
    // The residuals' correlation from frame to frame: the averaging window
    // makes some, the field the model leaves out makes more, smooth along
    // the pass. With lag-one correlation ρ, n frames hold n(1 − ρ)/(1 + ρ)
    // independent ones (an AR(1) series), which sets the σ.
    let lag: f64 = (0..3 * (n - 1)).map(|k| residual[k] * residual[k + 3]).sum();
    let rho = (lag / rss.max(f64::MIN_POSITIVE)).clamp(0.0, 0.999);
    let independent = (n as f64 * (1.0 - rho) / (1.0 + rho)).max(1.0);
    let source = Vector3::new(u[0], u[1], u[2]);
    let background = |s_m: f64| Vector3::new(u[3], u[4], u[5]) + Vector3::new(u[6], u[7], u[8]) * s_m;
    let anomaly: f64 = rows.iter().map(|(w, _, _, bj, s_m)| (w * 3.0 * (bj - background(*s_m))).norm_squared()).sum();
    // How two-dimensional the source is: a line's field does not change
    // along it, so its tensor's middle eigenvalue is zero; a compact
    // source's is not (eq. 24). The median over the pass's core.
    let mut ratios: Vec<f64> = rows
        .iter()
        .map(|(_, gj, ..)| {
            let mut l: Vec<f64> = gj.symmetric_eigen().eigenvalues.iter().copied().collect();
            l.sort_by(|a, b| a.total_cmp(b));
            l[1].abs() / l[0].abs().max(l[2].abs())
        })
        .collect();
    ratios.sort_by(|a, b| a.total_cmp(b));
    let s2 = rss / ((3 * n) as f64 - 9.0).max(1.0) * (n as f64 / independent);
    let cov = SMatrix::<f64, 6, 6>::from_fn(|i, j| cov_unit[(i, j)] * s2);
    // The moment at the strongest frame (eq. 3), its σ by propagating the
    // source position and background through it.
    let moment_of = |p: &[f64; 6]| {
        let r = xp - Vector3::new(p[0], p[1], p[2]);
        dipole::moment_from_field(&r, &(Vector3::from(b[top]) - Vector3::new(p[3], p[4], p[5])))
    };
    let p0: [f64; 6] = std::array::from_fn(|i| u[i]);
    let mut jac = SMatrix::<f64, 3, 6>::zeros();
    for col in 0..6 {
        let step = if col < 3 { 1e-4 } else { 1e-3 };
        let shifted = |sign: f64| {
            let mut p = p0;
            p[col] += sign * step;
            moment_of(&p)
        };
        jac.set_column(col, &((shifted(1.0) - shifted(-1.0)) / (2.0 * step)));
    }
    let peak = &all[top].0;
    let [lat, lon, height_m] = peak.geodetic;
    let tail: Vec<GeoFrame> = all.iter().filter(|(_, v)| *v >= FIT_FRACTION * all[top].1).map(|(f, _)| *f).collect();
    let euler_moment = moment_of(&p0);
    let refined = crate::dipole_fit::fit(&tail, &fit.sensor_offsets_m, source, euler_moment, background(0.0));
    let (source, moment, mut cov6, misfit_rel) = match &refined {
        Some(f) => (f.source_ned_m, f.moment_ned_am2, f.cov, f.misfit_rel),
        None => {
            let mc = jac * cov * jac.transpose();
            let mut c = SMatrix::<f64, 6, 6>::zeros();
            c.fixed_view_mut::<3, 3>(0, 0).copy_from(&cov.fixed_view::<3, 3>(0, 0));
            c.fixed_view_mut::<3, 3>(3, 3).copy_from(&mc);
            (source, euler_moment, c, (rss / anomaly.max(f64::MIN_POSITIVE)).sqrt())
        }
    };
    // A source among the sensors is no source the array can see as a
    // point (the fit has put a tiny dipole on the noise): not located.
    let array_m = fit.sensor_offsets_m.iter().map(|o| o.norm()).fold(0.0, f64::max);
    let closest_m =
        all.iter().map(|(f, _)| (Vector3::from(f.position_ned_m) - source).norm()).fold(f64::INFINITY, f64::min);
    if closest_m < 2.0 * array_m {
        return None;
    }
    // A pass too weak to say what it saw: it barely crossed the threshold
    // and no dipole explains it (the flank of a source two lines away, in
    // the noise, where neither the misfit nor the eigenvalues mean much):
    // not located.
    let ratio = ratios[ratios.len() / 2];
    if (misfit_rel > MISFIT_LIMIT || ratio < LINE_LIMIT) && all[top].1 < WEAK * cfg.threshold_nt_per_m {
        return None;
    }
    // A field the dipole does not explain leaves its position uncertain by
    // as much as the unexplained share of the distance (eq. 24a).
    if misfit_rel > MISFIT_WIDENS {
        let widen = (misfit_rel * (source - xp).norm()).powi(2);
        for i in 0..3 {
            cov6[(i, i)] += widen;
        }
    }
    Some(WorldSolution {
        anchor: lat.is_finite().then(|| (Vector3::from(peak.position_ned_m), Geodetic::from_deg(lat, lon, height_m))),
        seq: peak.seq,
        t_s: peak.t_s,
        position_ned_m: source,
        position_cov_m2: cov6.fixed_view::<3, 3>(0, 0).into_owned(),
        moment_ned_am2: moment,
        moment_cov_am4: cov6.fixed_view::<3, 3>(3, 3).into_owned(),
        nss_peak_nt_per_m: all[top].1,
        misfit_rel,
        range_m: (source - xp).norm(),
        middle_eigenvalue_ratio: ratio,
    })
}

/// Several passes' solutions of one source.
#[derive(Debug, Clone, PartialEq)]
pub struct MergedTarget {
    pub position_ned_m: Vector3<f64>,
    /// Of the combination, m², widened by `chi2_per_dof` when above 1.
    pub position_cov_m2: Matrix3<f64>,
    pub moment_ned_am2: Vector3<f64>,
    pub moment_cov_am4: Matrix3<f64>,
    /// `seq` of each pass's solution, in time order.
    pub passes: Vec<u64>,
    /// Time of the first pass's peak, s.
    pub t_s: f64,
    /// `χ²` of the passes' positions about the combined one over its
    /// degrees of freedom (3 per pass beyond the first): near 1 when they
    /// agree as their σ say; large for a source a dipole does not describe.
    pub chi2_per_dof: f64,
    pub nss_peak_nt_per_m: f64,
    /// The best pass's (eq. 24).
    pub misfit_rel: f64,
    /// The largest over the passes (eq. 24).
    pub middle_eigenvalue_ratio: f64,
    /// The nearest the array came to it, m.
    pub range_m: f64,
    /// The first pass's ([`WorldSolution::anchor`]).
    pub anchor: Option<(Vector3<f64>, Geodetic)>,
}

/// How solutions are merged and judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MergeConfig {
    /// Mahalanobis distance, in σ of the difference.
    pub gate_sigma: f64,
    /// Added to the difference's σ per axis: the passes' model error, m
    /// (a pass's own solution is biased by the field it did not see, more
    /// than its σ, within a fraction of the distance).
    pub floor_m: f64,
    /// Above this `misfit_rel` the field is not a dipole's…
    pub misfit_limit: f64,
    /// …nor below this `middle_eigenvalue_ratio` (a line).
    pub line_limit: f64,
}

/// Above this `misfit_rel` a target is not a dipole, nor below this
/// `middle_eigenvalue_ratio` (a line): on the twin's grid
/// (stages/georeference/tests/georeference/grid_survey.rs) the dipoles' passes leave misfits of 0–0.14 and
/// have ratios 0.27–0.48; the buried line current's 0.30–0.40 and 0.02–0.05.
pub const MISFIT_LIMIT: f64 = 0.2;
pub const LINE_LIMIT: f64 = 0.15;

/// A pass whose peak is under this many times the threshold is weak: one
/// that is not a dipole's is not located, and a target seen by weak passes
/// only is not reported (the grid's were the flanks of sources two lines
/// away, at 1.1–1.3 times; its weakest dipole's best pass is at 5, its pipe
/// crossings at 3.2).
const WEAK: f64 = 2.0;

impl Default for MergeConfig {
    fn default() -> Self {
        Self { gate_sigma: 4.0, floor_m: 0.5, misfit_limit: MISFIT_LIMIT, line_limit: LINE_LIMIT }
    }
}

/// Merges `solutions` (eq. 22): best-determined first, each joins the
/// nearest target within the gate or starts one; a target's position is the
/// inverse-covariance mean of its passes, its covariance their combination.
pub fn merge(solutions: &[WorldSolution], cfg: &MergeConfig) -> Vec<MergedTarget> {
    let mut order: Vec<&WorldSolution> = solutions.iter().collect();
    order.sort_by(|a, b| a.position_cov_m2.trace().total_cmp(&b.position_cov_m2.trace()));
    let mut groups: Vec<Vec<&WorldSolution>> = Vec::new();
    for s in order {
        let floor = Matrix3::identity() * cfg.floor_m.powi(2);
        let nearest = groups
            .iter()
            .enumerate()
            .filter_map(|(i, g)| {
                let m = combine(g);
                let d = s.position_ned_m - m.position_ned_m;
                let c = s.position_cov_m2 + m.position_cov_m2 + floor;
                let d2 = (d.transpose() * c.try_inverse()? * d)[(0, 0)];
                (d2 <= cfg.gate_sigma.powi(2)).then_some((i, d2))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((i, _)) => groups[i].push(s),
            None => groups.push(vec![s]),
        }
    }
    groups.iter().map(|g| combine(g)).collect()
}

/// The inverse-covariance mean of `values` and its covariance.
fn weighted(values: impl Iterator<Item = (Vector3<f64>, Matrix3<f64>)>) -> (Vector3<f64>, Matrix3<f64>) {
    let (mut info, mut info_x) = (Matrix3::zeros(), Vector3::zeros());
    for (v, c) in values {
        let i = c.try_inverse().unwrap_or_else(Matrix3::zeros);
        info += i;
        info_x += i * v;
    }
    let cov = info.try_inverse().unwrap_or_else(|| Matrix3::identity() * f64::INFINITY);
    (cov * info_x, cov)
}

fn combine(passes: &[&WorldSolution]) -> MergedTarget {
    let (x, cov) = weighted(passes.iter().map(|p| (p.position_ned_m, p.position_cov_m2)));
    let (moment, moment_cov) = weighted(passes.iter().map(|p| (p.moment_ned_am2, p.moment_cov_am4)));
    let chi2: f64 = passes
        .iter()
        .filter_map(|p| {
            let d = p.position_ned_m - x;
            Some((d.transpose() * p.position_cov_m2.try_inverse()? * d)[(0, 0)])
        })
        .sum();
    let dof = 3.0 * (passes.len() as f64 - 1.0);
    let chi2_per_dof = if dof > 0.0 { chi2 / dof } else { f64::NAN };
    // Passes that scatter more than their σ say (each locator solution is
    // biased by the field its line did not see) widen the combination by
    // the excess, as the whole-turn fit does.
    let widen = if chi2_per_dof > 1.0 { chi2_per_dof } else { 1.0 };
    let mut seqs: Vec<(f64, u64)> = passes.iter().map(|p| (p.t_s, p.seq)).collect();
    seqs.sort_by(|a, b| a.0.total_cmp(&b.0));
    MergedTarget {
        position_ned_m: x,
        position_cov_m2: cov * widen,
        moment_ned_am2: moment,
        moment_cov_am4: moment_cov * widen,
        t_s: seqs[0].0,
        passes: seqs.into_iter().map(|s| s.1).collect(),
        chi2_per_dof,
        nss_peak_nt_per_m: passes.iter().map(|p| p.nss_peak_nt_per_m).fold(f64::NAN, f64::max),
        misfit_rel: passes.iter().map(|p| p.misfit_rel).fold(f64::NAN, f64::min),
        middle_eigenvalue_ratio: passes.iter().map(|p| p.middle_eigenvalue_ratio).fold(f64::NAN, f64::max),
        range_m: passes.iter().map(|p| p.range_m).fold(f64::NAN, f64::min),
        anchor: passes.iter().find_map(|p| p.anchor),
    }
}

impl MergedTarget {
    /// A dipole, not a line or an unexplained field (eq. 24).
    pub fn is_point(&self, cfg: &MergeConfig) -> bool {
        !(self.misfit_rel > cfg.misfit_limit || self.middle_eigenvalue_ratio < cfg.line_limit)
    }
}

/// The merged targets as rows, in the order of their first pass, placed on
/// WGS84 from their anchors.
pub fn target_frames(targets: &[MergedTarget], cfg: &MergeConfig) -> Vec<GeoTargetFrame> {
    let mut order: Vec<&MergedTarget> = targets.iter().collect();
    order.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    order
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            let geodetic = t.anchor.map_or([f64::NAN; 3], |(ned, g)| g.offset_by(&(t.position_ned_m - ned)).to_deg());
            let mut quality = 0;
            let mut sigma = t.position_cov_m2.diagonal().map(|v| v.max(0.0).sqrt());
            if !t.is_point(cfg) {
                quality |= target_quality::NOT_A_DIPOLE;
                // Not a point: where "the source" is, is known to within
                // the distance it was seen from (eq. 24a).
                sigma = sigma.map(|s| s.max(t.range_m));
            }
            if t.chi2_per_dof > 10.0 {
                quality |= target_quality::PASSES_DISAGREE;
            }
            GeoTargetFrame {
                seq: i as u64,
                t_s: t.t_s,
                position_ned_m: t.position_ned_m.into(),
                position_sigma_m: sigma.into(),
                geodetic,
                moment_ned_am2: t.moment_ned_am2.into(),
                moment_sigma_am2: t.moment_cov_am4.diagonal().map(|v| v.max(0.0).sqrt()).into(),
                nss_peak_nt_per_m: t.nss_peak_nt_per_m,
                chi2_per_dof: t.chi2_per_dof,
                misfit_rel: t.misfit_rel,
                middle_eigenvalue_ratio: t.middle_eigenvalue_ratio,
                passes: t.passes.len() as u32,
                quality,
            }
        })
        .collect()
}

/// The targets and the line sources as a GeoJSON `FeatureCollection`
/// (RFC 7946: WGS84 longitude, latitude, height; one without a geodetic
/// position has a null geometry), for a GIS: each point target a `Point`
/// with its NED position and σ from the local origin, moment, passes,
/// `χ²/dof`, misfit and quality as properties; each segment of a line a
/// `LineString` from end to end with its azimuth, dip, current or moment
/// per length and their σ.
pub fn geojson(targets: &[GeoTargetFrame], lines: &[GeoLineFrame]) -> serde_json::Value {
    let num = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
    let mut features: Vec<serde_json::Value> = targets
        .iter()
        .map(|t| {
            let [lat, lon, h] = t.geodetic;
            let geometry = if lat.is_finite() && lon.is_finite() {
                serde_json::json!({ "type": "Point", "coordinates": [lon, lat, h] })
            } else {
                serde_json::Value::Null
            };
            let m = Vector3::from(t.moment_ned_am2);
            serde_json::json!({
                "type": "Feature",
                "geometry": geometry,
                "properties": {
                    "target": t.seq,
                    "north_m": t.position_ned_m[0],
                    "east_m": t.position_ned_m[1],
                    "down_m": t.position_ned_m[2],
                    "sigma_north_m": t.position_sigma_m[0],
                    "sigma_east_m": t.position_sigma_m[1],
                    "sigma_down_m": t.position_sigma_m[2],
                    "moment_am2": m.norm(),
                    "moment_ned_am2": t.moment_ned_am2,
                    "passes": t.passes,
                    "chi2_per_dof": num(t.chi2_per_dof),
                    "misfit_rel": num(t.misfit_rel),
                    "middle_eigenvalue_ratio": num(t.middle_eigenvalue_ratio),
                    "dipole": t.quality & target_quality::NOT_A_DIPOLE == 0,
                    "quality": t.quality,
                },
            })
        })
        .collect();
    features.extend(lines.iter().map(|l| {
        let position = |g: [f64; 3]| g[0].is_finite() && g[1].is_finite();
        let geometry = if position(l.a_geodetic) && position(l.b_geodetic) {
            let at = |[lat, lon, h]: [f64; 3]| serde_json::json!([lon, lat, h]);
            serde_json::json!({ "type": "LineString", "coordinates": [at(l.a_geodetic), at(l.b_geodetic)] })
        } else {
            serde_json::Value::Null
        };
        serde_json::json!({
            "type": "Feature",
            "geometry": geometry,
            "properties": {
                "line_segment": l.seq,
                "source": l.source,
                "a_ned_m": l.a_ned_m,
                "b_ned_m": l.b_ned_m,
                "azimuth_deg": l.azimuth_deg,
                "sigma_azimuth_deg": num(l.azimuth_sigma_deg),
                "dip_deg": l.dip_deg,
                "sigma_across_m": num(l.across_sigma_m),
                "sigma_down_m": num(l.down_sigma_m),
                "current_a": num(l.current_a),
                "sigma_current_a": num(l.current_sigma_a),
                "moment_per_length_am": num(l.moment_across_am.hypot(l.moment_normal_am)),
                "moment_across_am": num(l.moment_across_am),
                "moment_normal_am": num(l.moment_normal_am),
                "passes": l.passes,
                "chi2_per_dof": num(l.chi2_per_dof),
                "joined": l.joined,
            },
        })
    }));
    serde_json::json!({ "type": "FeatureCollection", "features": features })
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_physics::dipole;

    fn solution(seq: u64, at: [f64; 3], sigma_m: f64) -> WorldSolution {
        WorldSolution {
            seq,
            t_s: seq as f64,
            position_ned_m: Vector3::from(at),
            position_cov_m2: Matrix3::identity() * sigma_m * sigma_m,
            moment_ned_am2: Vector3::new(1.0, 0.0, 0.0),
            moment_cov_am4: Matrix3::identity() * 0.01,
            nss_peak_nt_per_m: 10.0,
            misfit_rel: 0.02,
            anchor: None,
            range_m: 2.0,
            middle_eigenvalue_ratio: 0.4,
        }
    }

    const CROSS_M: [[f64; 3]; 4] = [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]];

    /// A straight pass at 2 m/s over a dipole 2.5 m below, heading north,
    /// exact fields at four sensors and the analytic tensor at the centre
    /// on the main field, the track wandering sideways.
    fn exact_pass(m: Vector3<f64>, source: Vector3<f64>) -> Vec<GeoFrame> {
        let main = Vector3::new(17_000.0, 2_300.0, 48_000.0);
        (0..1500u64)
            .map(|i| {
                let t = i as f64 * 0.01;
                let x = Vector3::new(-15.0 + 2.0 * t, 0.3 * (0.5 * t).sin(), 0.0);
                let r = x - source;
                let g = dipole::jacobian_position(&r, &m);
                let b: [[f64; 3]; 4] =
                    CROSS_M.map(|o| (main + dipole::field_nt(&(x + Vector3::from(o) - source), &m)).into());
                GeoFrame {
                    seq: i,
                    t_s: t,
                    position_ned_m: x.into(),
                    quaternion: [1.0, 0.0, 0.0, 0.0],
                    b_ned_nt: b,
                    centre_ned_nt: (b.iter().map(|v| Vector3::from(*v)).sum::<Vector3<f64>>() / 4.0).into(),
                    gradient_ned_nt_per_m: [g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]],
                    flags: 0,
                    ..GeoFrame::default()
                }
            })
            .collect()
    }

    #[test]
    fn a_pass_over_a_dipole_is_located_where_it_is_with_its_moment_and_a_small_misfit() {
        let (m, source) = (Vector3::new(2.0, 1.0, 4.0), Vector3::new(0.5, 0.8, 2.5));
        let fit = WorldFitConfig {
            attitude_sigma_deg: 0.05,
            field_sigma_nt: 0.5,
            sensor_offsets_m: CROSS_M.map(Vector3::from),
        };
        let mut loc = WorldLocator::new(LocateConfig::default(), fit);
        exact_pass(m, source).iter().for_each(|f| loc.push(f));
        loc.finish();
        let solutions = loc.solutions();
        assert_eq!(solutions.len(), 1, "{:?}", loc.counts());
        let s = &solutions[0];
        // Exact data: the fit to the sensors is exact too.
        assert!((s.position_ned_m - source).norm() < 1e-4, "{}", s.position_ned_m);
        assert!((s.moment_ned_am2 - m).norm() < 1e-4 * m.norm(), "{}", s.moment_ned_am2);
        assert!(s.misfit_rel < 1e-3, "{}", s.misfit_rel);
        assert!((0.2..0.6).contains(&s.middle_eigenvalue_ratio), "{}", s.middle_eigenvalue_ratio);
    }

    #[test]
    fn two_sources_three_metres_apart_stay_two_targets_and_each_combines_its_passes() {
        let s = [
            solution(1, [0.0, 0.0, 2.0], 0.1),
            solution(2, [0.1, -0.05, 2.1], 0.2),
            solution(3, [3.0, 0.0, 2.0], 0.1),
            solution(4, [-0.1, 0.05, 1.9], 0.2),
            solution(5, [3.05, 0.1, 2.05], 0.1),
        ];
        let mut m = merge(&s, &MergeConfig::default());
        m.sort_by(|a, b| a.position_ned_m.x.total_cmp(&b.position_ned_m.x));
        assert_eq!(m.len(), 2);
        assert_eq!(m[0].passes, vec![1, 2, 4]);
        assert_eq!(m[1].passes, vec![3, 5]);
        // Inverse-variance weights 100, 25, 25: x = (0 + 2.5 − 2.5)/150 = 0.
        assert!(m[0].position_ned_m.x.abs() < 1e-12 && (m[0].position_ned_m.z - 2.0).abs() < 1e-12);
        // Two passes of σ 0.1 m that differ by (0.05, 0.1, 0.05) m: χ² 0.75
        // over 3 dof, under 1, so σ is the plain combination 0.1/√2.
        assert!((m[1].position_cov_m2[(0, 0)].sqrt() - 0.1 / 2f64.sqrt()).abs() < 1e-12);
        // On a map: 3 m east of a point at 55.75° N, 150 m up, is 3/((N + h) cos φ) of longitude.
        use crate::geodesy::{Geodetic, LocalFrame};
        let frame = LocalFrame::new(Geodetic::from_deg(55.75, 37.62, 150.0));
        let mut near = m[0].clone();
        near.anchor = Some((Vector3::new(0.0, 1.0, 0.0), frame.geodetic_of(&Vector3::new(0.0, 1.0, 0.0))));
        near.position_ned_m = Vector3::zeros();
        let mut east = near.clone();
        east.position_ned_m = Vector3::new(0.0, 3.0, 0.0);
        east.t_s = 100.0;
        let rows = target_frames(&[near, east], &MergeConfig::default());
        let g = geojson(&rows, &[]);
        let c = &g["features"][1]["geometry"]["coordinates"];
        let e2 = 0.006_694_379_990_14_f64;
        let n_m = 6_378_137.0 / (1.0 - e2 * 55.75f64.to_radians().sin().powi(2)).sqrt();
        let dlon_deg = (3.0 / ((n_m + 150.0) * 55.75f64.to_radians().cos())).to_degrees();
        assert!((c[0].as_f64().unwrap() - 37.62 - dlon_deg).abs() < 1e-9, "{c}");
        assert!((c[1].as_f64().unwrap() - 55.75).abs() < 1e-6 && (c[2].as_f64().unwrap() - 150.0).abs() < 1e-3);
        assert_eq!(g["features"][0]["properties"]["passes"], 3);
        assert_eq!(g["features"][0]["properties"]["dipole"], true);
        assert!(geojson(&target_frames(&m, &MergeConfig::default()), &[])["features"][0]["geometry"].is_null());
    }
}
