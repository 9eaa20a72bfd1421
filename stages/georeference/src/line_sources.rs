//! Pipes and cables in the world frame (docs/method.md §9 eqs. 27–28): a
//! pass that is not a dipole's fitted with a line ([`crate::line_fit`]);
//! the passes whose lines agree grouped into one straight segment and
//! fitted together, the segment running from its first crossing to its
//! last; segments that meet at a bend joined at their intersection, two
//! that cross kept two; each segment fitted again with the others' fields
//! taken out of its frames.

use magpipe_physics::geodesy::Geodetic;
use magpipe_physics::line_source::Segment;
use magpipe_physics::tensor_invariants::nss_of_components;
use magpipe_schemas::{GeoFrame, GeoLineFrame, N_SENSORS};
use nalgebra::Vector3;

use crate::line_fit::{LineFit, LineGeometry, LineModel, Strengths, fit_line};

/// A pass that a line explains better than a dipole.
#[derive(Debug, Clone)]
pub struct LinePass {
    /// The pass's (`WorldSolution::seq`).
    pub seq: u64,
    pub t_s: f64,
    /// In [0°, 180°) ([`LineGeometry::canonical`]).
    pub fit: LineFit,
    /// Where the array's track at the pass's peak crosses over the line:
    /// the foot of the peak's position on it.
    pub crossing_ned_m: Vector3<f64>,
    pub nss_peak_nt_per_m: f64,
    pub anchor: Option<(Vector3<f64>, Geodetic)>,
}

/// One straight segment of a line source.
#[derive(Debug, Clone)]
pub struct LineSegment {
    /// Its ends, NED from the origin, m.
    pub a_ned_m: Vector3<f64>,
    pub b_ned_m: Vector3<f64>,
    /// In [0°, 180°); its point is the middle of the segment's crossings.
    pub fit: LineFit,
    /// The passes' `seq`, in time order.
    pub passes: Vec<u64>,
    /// Segments joined at bends share it.
    pub source: u32,
    /// Whether each end is joined to another segment (a bend).
    pub joined: [bool; 2],
    /// The median distance between its consecutive crossings, m: the survey
    /// lines' spacing along it.
    pub spacing_m: f64,
    pub t_s: f64,
    pub nss_peak_nt_per_m: f64,
    pub anchor: Option<(Vector3<f64>, Geodetic)>,
}

impl LineSegment {
    /// Its line as the fit's model: ending at a joined end, on beyond a
    /// free one (`free_end_m`).
    pub fn model(&self, free_end_m: f64) -> LineGeometry {
        let g = self.fit.geometry;
        let (u, p) = (g.direction(), g.point_ned_m);
        let at = |x: &Vector3<f64>, joined: bool, sign: f64| {
            if joined { (x - p).dot(&u) } else { sign * free_end_m }
        };
        LineGeometry {
            ends: Some([at(&self.a_ned_m, self.joined[0], -1.0), at(&self.b_ned_m, self.joined[1], 1.0)]),
            ..g
        }
    }

    /// As a piece of pipe for the field it makes: a joined end where it is,
    /// a free end `free_end_m` on. Taking a line out of the frames beside
    /// it, a line that the survey saw to its edge goes on beyond it; while
    /// segments are still sought, one that may bend just past its last
    /// crossing should not reach onto the next leg.
    pub fn as_segment(&self, free_end_m: f64) -> Segment {
        let (g, s) = (&self.fit.geometry, &self.fit.strengths);
        let u = g.direction();
        let on = |joined: bool, sign: f64| if joined { 0.0 } else { sign * free_end_m };
        Segment {
            a: self.a_ned_m + u * on(self.joined[0], -1.0),
            b: self.b_ned_m + u * on(self.joined[1], 1.0),
            current_a: s.current_a,
            moment_am: g.across() * s.moment_across_am + g.normal() * s.moment_normal_am,
        }
    }
}

/// The first guesses of a line from one pass (time order, with the
/// smoothed strength of each frame): its azimuth from the tensor at the
/// peak, whose eigenvalue along a line is zero; its point below the peak
/// (the strength of a 2-D source is greatest straight above it), at the
/// distance Euler's homogeneity gives, `ρ = N |ΔB| / NSS` with `N` 1 for a
/// current and 2 for a magnetised line.
pub fn guesses(pass: &[(GeoFrame, f64)], smooth_frames: usize) -> Vec<LineGeometry> {
    let Some(top) = (0..pass.len()).max_by(|&a, &b| pass[a].1.total_cmp(&pass[b].1)) else { return Vec::new() };
    let h = smooth_frames / 2;
    let near = &pass[top.saturating_sub(h)..(top + h + 1).min(pass.len())];
    let mean5: [f64; 5] =
        std::array::from_fn(|i| near.iter().map(|(f, _)| f.gradient_ned_nt_per_m[i]).sum::<f64>() / near.len() as f64);
    let field = |f: &GeoFrame| {
        let main = Vector3::from(f.main_field_ned_nt);
        let b = Vector3::from(f.centre_ned_nt);
        if main.iter().all(|v| v.is_finite()) { b - main } else { b }
    };
    let ends = (pass.len() / 10).max(1);
    let bg = pass[..ends].iter().chain(&pass[pass.len() - ends..]).map(|(f, _)| field(f)).sum::<Vector3<f64>>()
        / (2 * ends) as f64;
    let peak = near.iter().map(|(f, _)| field(f)).sum::<Vector3<f64>>() / near.len() as f64;
    let eig = crate::tensor(&mean5).symmetric_eigen();
    let flat = (0..3).min_by(|&a, &b| eig.eigenvalues[a].abs().total_cmp(&eig.eigenvalues[b].abs())).unwrap_or(0);
    let v = eig.eigenvectors.column(flat);
    let azimuth_rad = v[1].atan2(v[0]);
    let nss = nss_of_components(&mean5).max(f64::MIN_POSITIVE);
    let x = Vector3::from(pass[top].0.position_ned_m);
    [1.0, 2.0]
        .into_iter()
        .map(|n| LineGeometry {
            point_ned_m: x + Vector3::z() * (n * (peak - bg).norm() / nss),
            azimuth_rad,
            dip_rad: 0.0,
            ends: None,
        })
        .filter(|g| g.point_ned_m.iter().all(|v| v.is_finite()))
        .collect()
}

/// The best line to one pass's `frames` from [`guesses`]: the lowest
/// `χ²/dof` of those that converge, turned into [0°, 180°).
pub fn fit_pass(
    pass: &[(GeoFrame, f64)],
    frames: &[GeoFrame],
    offsets_m: &[Vector3<f64>; N_SENSORS],
    smooth_frames: usize,
) -> Option<LineFit> {
    let best = guesses(pass, smooth_frames)
        .iter()
        .filter_map(|g| fit_line(&[frames], offsets_m, g, false))
        .min_by(|a, b| a.chi2_per_dof.total_cmp(&b.chi2_per_dof))?;
    Some(canonical(best))
}

fn canonical(mut f: LineFit) -> LineFit {
    let flipped = f.geometry.canonical(&f.strengths);
    if flipped.0.azimuth_rad != f.geometry.azimuth_rad {
        // Across, the dip, the current and the across moment change sign
        // with û: their covariances with the rest do.
        const TURNED: [usize; 4] = [0, 3, 4, 5];
        for i in TURNED {
            for j in 0..crate::line_fit::GLOBALS {
                if !TURNED.contains(&j) {
                    f.cov[(i, j)] = -f.cov[(i, j)];
                    f.cov[(j, i)] = -f.cov[(j, i)];
                }
            }
        }
    }
    (f.geometry, f.strengths) = flipped;
    f
}

/// The difference of two azimuths of lines (undirected), rad, in [0, π/2].
pub fn azimuth_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::PI);
    d.min(std::f64::consts::PI - d)
}

/// The horizontal distance of `x` from the line `g`, m.
fn distance_across(g: &LineGeometry, x: &Vector3<f64>) -> f64 {
    (x - g.point_ned_m).dot(&g.across())
}

/// How passes are grouped into segments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupConfig {
    /// Passes whose azimuths differ by more are different segments, deg…
    pub azimuth_gate_deg: f64,
    /// …and whose crossings lie further from the group's line, in σ of the
    /// difference, plus `floor_m`.
    pub gate_sigma: f64,
    pub floor_m: f64,
}

impl Default for GroupConfig {
    fn default() -> Self {
        Self { azimuth_gate_deg: 10.0, gate_sigma: 4.0, floor_m: 0.3 }
    }
}

/// Whether the pass `p` lies on the line `r` within the gates: its
/// crossing's distance across `r` when it does.
pub fn agrees(r: &LineFit, p: &LinePass, cfg: &GroupConfig) -> Option<f64> {
    let d_az = azimuth_difference(r.geometry.azimuth_rad, p.fit.geometry.azimuth_rad);
    if d_az > cfg.azimuth_gate_deg.to_radians() {
        return None;
    }
    let across = distance_across(&r.geometry, &p.crossing_ned_m);
    let along = (p.crossing_ned_m - r.geometry.point_ned_m).dot(&r.geometry.direction());
    let sigma = (r.sigma(0).powi(2) + p.fit.sigma(0).powi(2) + (along * r.sigma(2)).powi(2)).sqrt();
    let down = p.fit.geometry.point_ned_m.z - (r.geometry.point_ned_m.z + along * r.geometry.dip_rad.tan());
    let sigma_down = (r.sigma(1).powi(2) + p.fit.sigma(1).powi(2) + (along * r.sigma(3)).powi(2)).sqrt();
    let gate = |e: f64, s: f64| e.abs() <= cfg.gate_sigma * s + cfg.floor_m;
    (gate(across, sigma) && gate(down, sigma_down)).then_some(across.abs())
}

/// Groups `passes` (best-determined first, each joins the group whose
/// first, best pass's line passes nearest its crossing within the gates,
/// or starts one): indices into `passes`.
pub fn group(passes: &[LinePass], cfg: &GroupConfig) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..passes.len()).collect();
    order.sort_by(|&a, &b| passes[a].fit.sigma(0).total_cmp(&passes[b].fit.sigma(0)));
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for i in order {
        let nearest = groups
            .iter()
            .enumerate()
            .filter_map(|(k, g)| agrees(&passes[g[0]].fit, &passes[i], cfg).map(|d| (k, d)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((k, _)) => groups[k].push(i),
            None => groups.push(vec![i]),
        }
    }
    groups
}

/// The segment of the passes `members`, fitted to `frames` (each member's,
/// in the same order), or `None` when the joint fit fails.
pub fn segment(
    members: &[&LinePass],
    frames: &[&[GeoFrame]],
    offsets_m: &[Vector3<f64>; N_SENSORS],
    start: &LineGeometry,
) -> Option<LineSegment> {
    let crossings: Vec<Vector3<f64>> = members.iter().map(|p| p.crossing_ned_m).collect();
    let along = |g: &LineGeometry, x: &Vector3<f64>| (x - g.point_ned_m).dot(&g.direction());
    // The guess's point in the middle of the crossings: the fit's across and
    // down are then the line's where it is best seen.
    let t: Vec<f64> = crossings.iter().map(|x| along(start, x)).collect();
    let mid =
        (t.iter().copied().fold(f64::INFINITY, f64::min) + t.iter().copied().fold(f64::NEG_INFINITY, f64::max)) / 2.0;
    // Its dip is fitted where four passes and more see it along a free
    // line; a leg that ends at a bend is held level: the passes near the
    // bend cannot tell its dip from what is left of the other leg's field.
    let free_dip = members.len() >= 4 && start.ends.is_none();
    let guess = LineGeometry {
        point_ned_m: start.point_ned_m + start.direction() * mid,
        ends: start.ends.map(|[a, b]| [a - mid, b - mid]),
        dip_rad: if free_dip { start.dip_rad } else { 0.0 },
        ..*start
    };
    let mut fit = canonical(fit_line(frames, offsets_m, &guess, free_dip)?);
    // Passes that scatter about the joint line more than their own σ say
    // (each is biased by what its own background model leaves) widen it by
    // the excess, as the merged dipoles' (eq. 22).
    let (mut chi2, mut dof) = (0.0f64, 0.0f64);
    for p in members {
        let across = distance_across(&fit.geometry, &p.crossing_ned_m);
        let t = (p.crossing_ned_m - fit.geometry.point_ned_m).dot(&fit.geometry.direction());
        let down = p.crossing_ned_m.z - (fit.geometry.point_ned_m.z + t * fit.geometry.dip_rad.tan());
        chi2 += (across / p.fit.sigma(0)).powi(2) + (down / p.fit.sigma(1)).powi(2);
        dof += 2.0;
    }
    let widen = chi2 / (dof - 2.0).max(1.0);
    if widen > 1.0 {
        fit.cov *= widen;
    }
    let g = LineGeometry { ends: None, ..fit.geometry };
    let t: Vec<f64> = crossings.iter().map(|x| along(&g, x)).collect();
    let mut sorted = t.clone();
    sorted.sort_by(f64::total_cmp);
    let (lo, hi) = (sorted[0], sorted[sorted.len() - 1]);
    let mut gaps: Vec<f64> = sorted.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let mut seqs: Vec<(f64, u64)> = members.iter().map(|p| (p.t_s, p.seq)).collect();
    seqs.sort_by(|a, b| a.0.total_cmp(&b.0));
    Some(LineSegment {
        a_ned_m: g.point_ned_m + g.direction() * lo,
        b_ned_m: g.point_ned_m + g.direction() * hi,
        fit,
        t_s: seqs[0].0,
        passes: seqs.into_iter().map(|s| s.1).collect(),
        source: 0,
        joined: [false; 2],
        spacing_m: gaps.get(gaps.len() / 2).copied().unwrap_or(0.0),
        nss_peak_nt_per_m: members.iter().map(|p| p.nss_peak_nt_per_m).fold(f64::NAN, f64::max),
        anchor: members.iter().find_map(|p| p.anchor),
    })
}

/// Two segments that meet at a bend: the `i`th's end `ei` (0: `a`, 1: `b`)
/// and the `j`th's end `ej`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bend {
    pub i: usize,
    pub ei: usize,
    pub j: usize,
    pub ej: usize,
}

/// Where the lines of `p` and `q` cross seen from above, on each; `None`
/// for parallel lines.
fn intersection(p: &LineSegment, q: &LineSegment) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let flat = |v: Vector3<f64>| nalgebra::Vector2::new(v.x, v.y);
    let (gp, gq) = (&p.fit.geometry, &q.fit.geometry);
    let (up, uq) = (flat(gp.direction()), flat(gq.direction()));
    let inv = nalgebra::Matrix2::from_columns(&[up, -uq]).try_inverse()?;
    let t = inv * (flat(gq.point_ned_m) - flat(gp.point_ned_m));
    let x = |g: &LineGeometry, t: f64| g.point_ned_m + g.direction() * (t / g.dip_rad.cos());
    Some((x(gp, t[0]), x(gq, t[1])))
}

/// The bends among `segments`: two whose azimuths differ by more than the
/// gate and whose lines cross, seen from above, within two crossing
/// spacings of an end of each (and not inside either beyond that: those
/// cross, or one meets the other's side).
pub fn find_bends(segments: &[LineSegment], cfg: &GroupConfig) -> Vec<Bend> {
    let flat = |v: Vector3<f64>| nalgebra::Vector2::new(v.x, v.y);
    let mut bends = Vec::new();
    for i in 0..segments.len() {
        for j in i + 1..segments.len() {
            let (p, q) = (&segments[i], &segments[j]);
            if azimuth_difference(p.fit.geometry.azimuth_rad, q.fit.geometry.azimuth_rad)
                <= cfg.azimuth_gate_deg.to_radians()
            {
                continue;
            }
            let Some((xp, xq)) = intersection(p, q) else { continue };
            let end = |s: &LineSegment, at: &Vector3<f64>| {
                let (da, db) = ((flat(s.a_ned_m) - flat(*at)).norm(), (flat(s.b_ned_m) - flat(*at)).norm());
                if da <= db { (0, da) } else { (1, db) }
            };
            let ((ei, di), (ej, dj)) = (end(p, &xp), end(q, &xq));
            // The passes at a bend fit neither straight line: its last
            // crossings are a spacing or two short of it.
            let reach = |s: &LineSegment| 2.0 * s.spacing_m.max(1.5);
            let inside = |s: &LineSegment, at: &Vector3<f64>| {
                let u = flat(s.b_ned_m - s.a_ned_m);
                let t = (flat(*at) - flat(s.a_ned_m)).dot(&u) / u.norm();
                t > reach(s) && t < u.norm() - reach(s)
            };
            // An end joins one bend at most.
            let taken =
                |k: usize, e: usize| bends.iter().any(|b: &Bend| (b.i, b.ei) == (k, e) || (b.j, b.ej) == (k, e));
            if di <= reach(p) && dj <= reach(q) && !inside(p, &xp) && !inside(q, &xq) && !taken(i, ei) && !taken(j, ej)
            {
                bends.push(Bend { i, ei, j, ej });
            }
        }
    }
    bends
}

/// Moves the ends of each bend to where its segments' lines cross seen
/// from above, each at its own depth there (found
/// by [`find_bends`], on these segments or earlier fits of them), marks
/// them joined, and numbers the sources 0, 1, … in the order of their
/// first segment: the segments of one bent pipe share theirs.
pub fn join_bends(segments: &mut [LineSegment], bends: &[Bend]) {
    let mut source: Vec<usize> = (0..segments.len()).collect();
    for s in segments.iter_mut() {
        s.joined = [false; 2];
    }
    for b in bends {
        let Some((xi, xj)) = intersection(&segments[b.i], &segments[b.j]) else { continue };
        // One place seen from above; each leg's own depth there.
        for (k, e, x) in [(b.i, b.ei, xi), (b.j, b.ej, xj)] {
            let seg = &mut segments[k];
            if e == 0 {
                seg.a_ned_m = x
            } else {
                seg.b_ned_m = x
            }
            seg.joined[e] = true;
        }
        let (keep, old) = (source[b.i].min(source[b.j]), source[b.i].max(source[b.j]));
        source.iter_mut().filter(|s| **s == old).for_each(|s| *s = keep);
    }
    let mut seen: Vec<usize> = Vec::new();
    for (s, src) in segments.iter_mut().zip(source) {
        let k = seen.iter().position(|v| *v == src).unwrap_or_else(|| {
            seen.push(src);
            seen.len() - 1
        });
        s.source = k as u32;
    }
}

/// The segments as rows, in the order of their first pass, their ends
/// placed on WGS84 from their anchors.
pub fn line_frames(segments: &[LineSegment]) -> Vec<GeoLineFrame> {
    let mut order: Vec<&LineSegment> = segments.iter().collect();
    order.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    order
        .into_iter()
        .enumerate()
        .map(|(i, s)| {
            let place = |x: &Vector3<f64>| s.anchor.map_or([f64::NAN; 3], |(ned, g)| g.offset_by(&(x - ned)).to_deg());
            let f = &s.fit;
            let current = f.model != LineModel::Magnetised;
            let moment = f.model != LineModel::Current;
            let or_nan = |on: bool, v: f64| if on { v } else { f64::NAN };
            let Strengths { current_a, moment_across_am, moment_normal_am } = f.strengths;
            GeoLineFrame {
                seq: i as u64,
                t_s: s.t_s,
                a_ned_m: s.a_ned_m.into(),
                b_ned_m: s.b_ned_m.into(),
                a_geodetic: place(&s.a_ned_m),
                b_geodetic: place(&s.b_ned_m),
                azimuth_deg: f.geometry.azimuth_rad.to_degrees(),
                azimuth_sigma_deg: f.sigma(2).to_degrees(),
                dip_deg: f.geometry.dip_rad.to_degrees(),
                dip_sigma_deg: f.sigma(3).to_degrees(),
                across_sigma_m: f.sigma(0),
                down_sigma_m: f.sigma(1),
                current_a: or_nan(current, current_a),
                current_sigma_a: or_nan(current, f.sigma(4)),
                moment_across_am: or_nan(moment, moment_across_am),
                moment_normal_am: or_nan(moment, moment_normal_am),
                moment_sigma_across_am: or_nan(moment, f.sigma(5)),
                moment_sigma_normal_am: or_nan(moment, f.sigma(6)),
                nss_peak_nt_per_m: s.nss_peak_nt_per_m,
                chi2_per_dof: f.chi2_per_dof,
                misfit_rel: f.misfit_rel,
                passes: s.passes.len() as u32,
                source: s.source,
                joined: u32::from(s.joined[0]) | u32::from(s.joined[1]) << 1,
                ..GeoLineFrame::default()
            }
        })
        .collect()
}
