//! Dipole targets located as the platform passes them.
//!
//! For a dipole the field is homogeneous of degree −3 in the vector `r` from
//! the source to the observer, so Euler's relation `G r = −3 B` (structural
//! index 3) holds for the target's own field — the closed form of Nara et
//! al. (2006), `r = −3 G⁻¹ B`, frame by frame. The measured centre field
//! also holds the Earth field, unknown in the platform frame, so the pass is
//! solved as one Euler deconvolution: over the frames of a pass the target
//! sits at `q(t) = q₀ + v t` from the array centre (a straight track at
//! constant attitude and speed) and the background `B_bg` is constant, and
//! `G_j q(t_j) + 3 B_bg = 3 B_j` is linear in the nine unknowns.
//!
//! A *pass* is a run of frames whose normalised source strength exceeds the
//! threshold (with hysteresis). At its end one [`TargetFrame`] is emitted at
//! the strongest frame, fitted on the pass's core (frames above a fraction of
//! the peak): the position `q(t_peak)` (platform frame at the peak, from the
//! array centre: the raw stream carries no navigation), the moment from
//! docs/method.md eq. (3) with the background removed, and standard errors from
//! the fit's residuals.

#[cfg(feature = "stage")]
pub mod stage;

use magpipe_physics::dipole;
use magpipe_physics::tensor_invariants::nss_of_components;
use magpipe_schemas::frame::{CorrectedFrame, GeoFrame, TargetFrame, flags};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

#[derive(Debug, Clone, PartialEq)]
pub struct LocateConfig {
    /// A pass begins when the normalised source strength exceeds this, nT/m…
    pub threshold_nt_per_m: f64,
    /// …and ends after this many consecutive frames below half of it (the
    /// hysteresis keeps noise at the edges from splitting a pass).
    pub quiet_frames: usize,
    /// The fit uses the frames of the pass above this fraction of its peak
    /// (where the tensor is well above its noise: the tensor is also the
    /// fit's design matrix).
    pub core_fraction: f64,
    /// The strength is that of the tensor averaged over this many frames
    /// (sensor noise alone gives single-frame strengths of a few nT/m).
    pub smooth_frames: usize,
    /// Shorter passes are not located.
    pub min_pass_frames: usize,
    /// A pass longer than this is closed and located.
    pub max_pass_frames: usize,
}

impl Default for LocateConfig {
    fn default() -> Self {
        Self {
            threshold_nt_per_m: 5.0,
            quiet_frames: 20,
            core_fraction: 0.5,
            smooth_frames: 25,
            min_pass_frames: 20,
            max_pass_frames: 20_000,
        }
    }
}

/// What the locator saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LocateCounts {
    pub frames: u64,
    /// Frames with an invalid tensor, skipped.
    pub invalid: u64,
    pub passes: u64,
    /// Passes too short, or whose fit was singular.
    pub passes_not_located: u64,
}

/// A frame the pass detector can read: its `seq` and its tensor.
pub trait PassFrame: Copy {
    fn seq(&self) -> u64;
    /// The five independent tensor components (`xx, xy, xz, yy, yz` in
    /// the frame's own axes), `None` when the frame has no valid tensor.
    fn tensor(&self) -> Option<[f64; 5]>;
}

impl PassFrame for CorrectedFrame {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn tensor(&self) -> Option<[f64; 5]> {
        (self.flags & flags::TENSOR_INVALID == 0 && self.gradient_nt_per_m.iter().all(|v| v.is_finite()))
            .then_some(self.gradient_nt_per_m)
    }
}

/// World-frame frames: the tensor in north-east-down, usable where the
/// navigation placed the frame.
impl PassFrame for GeoFrame {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn tensor(&self) -> Option<[f64; 5]> {
        let usable = self.flags & (flags::TENSOR_INVALID | flags::NAV_MISSING) == 0
            && self
                .gradient_ned_nt_per_m
                .iter()
                .chain(&self.position_ned_m)
                .chain(&self.centre_ned_nt)
                .all(|v| v.is_finite());
        usable.then_some(self.gradient_ned_nt_per_m)
    }
}

/// Cuts a stream into passes: runs of frames whose smoothed normalised
/// source strength exceeds the threshold (with hysteresis). The strength is
/// rotation invariant, so the frames' axes do not matter.
pub struct Passes<T> {
    cfg: LocateConfig,
    /// The pass's frames with their smoothed strength.
    pass: Vec<(T, f64)>,
    /// The last `smooth_frames` tensors.
    recent: std::collections::VecDeque<[f64; 5]>,
    /// Consecutive frames below half the threshold inside a pass.
    quiet: usize,
    pub counts: LocateCounts,
}

impl<T: PassFrame> Passes<T> {
    pub fn new(cfg: LocateConfig) -> Self {
        Self {
            cfg,
            pass: Vec::new(),
            recent: std::collections::VecDeque::new(),
            quiet: 0,
            counts: LocateCounts::default(),
        }
    }

    pub fn config(&self) -> &LocateConfig {
        &self.cfg
    }

    /// Takes a frame; returns the passes (their frames with their smoothed
    /// strength) that have just ended and are long enough to locate.
    pub fn push(&mut self, f: &T) -> Vec<Vec<(T, f64)>> {
        self.counts.frames += 1;
        let Some(g) = f.tensor() else {
            self.counts.invalid += 1;
            return Vec::new();
        };
        let nss = self.smoothed(&g);
        let above = nss >= self.cfg.threshold_nt_per_m;
        if self.pass.is_empty() && !above {
            return Vec::new();
        }
        self.pass.push((*f, nss));
        self.quiet = if nss < 0.5 * self.cfg.threshold_nt_per_m { self.quiet + 1 } else { 0 };
        if self.quiet >= self.cfg.quiet_frames || self.pass.len() >= self.cfg.max_pass_frames {
            return self.close();
        }
        Vec::new()
    }

    /// The strength of the mean of the last `smooth_frames` tensors, summed
    /// afresh each frame: a running sum would carry rounding from the whole
    /// history, and a locator restarted on a replay must give the same bits.
    fn smoothed(&mut self, g: &[f64; 5]) -> f64 {
        self.recent.push_back(*g);
        if self.recent.len() > self.cfg.smooth_frames.max(1) {
            self.recent.pop_front();
        }
        let mut sum = [0.0; 5];
        for r in &self.recent {
            for (s, v) in sum.iter_mut().zip(r) {
                *s += v;
            }
        }
        let n = self.recent.len() as f64;
        nss_of_components(&sum.map(|v| v / n))
    }

    /// Ends the stream: the open pass, if any.
    pub fn finish(&mut self) -> Vec<Vec<(T, f64)>> {
        self.close()
    }

    /// A pass that could not be located (too short, its fit singular or
    /// not a source outside the array), counted (the stage's summary says
    /// how many) and named in the debug log.
    pub fn not_located(&mut self, pass: &[(T, f64)]) {
        self.counts.passes_not_located += 1;
        tracing::debug!(seq = pass[0].0.seq(), frames = pass.len(), "a target pass could not be located");
    }

    /// The run of frames just ended, cut at its valleys into one pass per
    /// source it went by.
    fn close(&mut self) -> Vec<Vec<(T, f64)>> {
        if self.pass.is_empty() {
            return Vec::new();
        }
        let run = std::mem::take(&mut self.pass);
        self.quiet = 0;
        let mut out = Vec::new();
        for pass in split_at_valleys(run, self.cfg.threshold_nt_per_m) {
            self.counts.passes += 1;
            if pass.len() < self.cfg.min_pass_frames {
                self.not_located(&pass);
            } else {
                out.push(pass);
            }
        }
        out
    }
}

/// A valley deeper than this fraction of the lower of the two peaks
/// around it separates two sources (two dipoles a few metres apart along a
/// line): each is located on its own.
const VALLEY_FRACTION: f64 = 0.5;

/// `run` cut at every valley where the strength falls below
/// [`VALLEY_FRACTION`] of the lower peak beside it, both peaks above
/// `threshold` (a ripple of the noise in a pass's tail splits nothing).
fn split_at_valleys<T>(run: Vec<(T, f64)>, threshold: f64) -> Vec<Vec<(T, f64)>> {
    let n = run.len();
    let s: Vec<f64> = run.iter().map(|(_, v)| *v).collect();
    let mut left = vec![f64::NEG_INFINITY; n];
    let mut right = vec![f64::NEG_INFINITY; n];
    for k in 1..n {
        left[k] = left[k - 1].max(s[k - 1]);
        right[n - 1 - k] = right[n - k].max(s[n - k]);
    }
    // The deepest valley relative to its lower peak.
    let cut = (1..n.saturating_sub(1))
        .filter(|&k| left[k].min(right[k]) >= threshold)
        .map(|k| (k, s[k] / left[k].min(right[k])))
        .filter(|&(_, depth)| depth < VALLEY_FRACTION)
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((k, _)) = cut else { return vec![run] };
    let mut run = run;
    let tail = run.split_off(k);
    let mut out = split_at_valleys(run, threshold);
    out.extend(split_at_valleys(tail, threshold));
    out
}

/// The means of `rows` over a window of `2·half + 1` centred on each (cut
/// at the ends): the tensor is also the Euler fit's design matrix, so its
/// noise must be small.
pub fn centred_means<const N: usize>(rows: &[[f64; N]], half: usize) -> Vec<[f64; N]> {
    (0..rows.len())
        .map(|j| {
            let (lo, hi) = (j.saturating_sub(half), (j + half + 1).min(rows.len()));
            let n = (hi - lo) as f64;
            std::array::from_fn(|i| rows[lo..hi].iter().map(|r| r[i]).sum::<f64>() / n)
        })
        .collect()
}

/// Targets in the platform frame, one per pass.
pub struct Locator(Passes<CorrectedFrame>);

impl Locator {
    pub fn new(cfg: LocateConfig) -> Self {
        Self(Passes::new(cfg))
    }

    pub fn counts(&self) -> LocateCounts {
        self.0.counts
    }

    /// Takes a frame; returns the targets of the passes that have just ended.
    pub fn push(&mut self, f: &CorrectedFrame) -> Vec<TargetFrame> {
        let passes = self.0.push(f);
        passes.into_iter().filter_map(|p| self.locate(p)).collect()
    }

    /// Ends the stream: locates an open pass.
    pub fn finish(&mut self) -> Vec<TargetFrame> {
        let passes = self.0.finish();
        passes.into_iter().filter_map(|p| self.locate(p)).collect()
    }

    fn locate(&mut self, pass: Vec<(CorrectedFrame, f64)>) -> Option<TargetFrame> {
        let cfg = self.0.config();
        let found = locate_pass(&pass, cfg.core_fraction, cfg.smooth_frames);
        if found.is_none() {
            self.0.not_located(&pass);
        }
        found
    }
}

fn matrix(f: &CorrectedFrame) -> Matrix3<f64> {
    Matrix3::from_row_slice(&f.gradient_matrix().concat())
}

/// The Euler deconvolution of one pass (see the module documentation).
fn locate_pass(all: &[(CorrectedFrame, f64)], core_fraction: f64, smooth: usize) -> Option<TargetFrame> {
    let top = (0..all.len()).max_by(|&a, &b| all[a].1.total_cmp(&all[b].1))?;
    let floor = core_fraction * all[top].1;
    // Tensor and field averaged over a centred window along the track: the
    // tensor is also the fit's design matrix, so its noise must be small.
    let h = smooth / 2;
    let g = centred_means(&all.iter().map(|(f, _)| f.gradient_nt_per_m).collect::<Vec<_>>(), h);
    let b = centred_means(&all.iter().map(|(f, _)| f.centre_nt).collect::<Vec<_>>(), h);
    let averaged: Vec<CorrectedFrame> =
        (0..all.len()).map(|j| CorrectedFrame { gradient_nt_per_m: g[j], centre_nt: b[j], ..all[j].0 }).collect();
    let pass: Vec<CorrectedFrame> =
        averaged.iter().zip(all).filter(|(_, (_, s))| *s >= floor).map(|(f, _)| *f).collect();
    let peak = pass.iter().position(|f| f.seq == all[top].0.seq)?;
    let t0 = pass[peak].t_s;
    let n = pass.len();
    // Unknowns: q₀ (3), v (3), B_bg (3); rows: G_j q₀ + (t_j − t₀) G_j v + 3 B_bg = 3 B_j.
    let mut a = DMatrix::zeros(3 * n, 9);
    let mut z = DVector::zeros(3 * n);
    for (j, f) in pass.iter().enumerate() {
        let g = matrix(f);
        let dt = f.t_s - t0;
        for i in 0..3 {
            for c in 0..3 {
                a[(3 * j + i, c)] = g[(i, c)];
                a[(3 * j + i, 3 + c)] = g[(i, c)] * dt;
            }
            a[(3 * j + i, 6 + i)] = 3.0;
            z[3 * j + i] = 3.0 * f.centre_nt[i];
        }
    }
    let normal = a.tr_mul(&a);
    let cov_unit = normal.clone().try_inverse()?;
    let x = &cov_unit * a.tr_mul(&z);
    if x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let rss = (&a * &x - &z).norm_squared();
    // The averaged frames are correlated over `smooth` frames: about
    // 3n/smooth independent equations.
    let s2 = rss / ((3 * n) as f64 - 9.0).max(1.0) * smooth.max(1) as f64;
    let q = Vector3::new(x[0], x[1], x[2]);
    let background = Vector3::new(x[6], x[7], x[8]);
    let b = Vector3::from(pass[peak].centre_nt) - background;
    let m = dipole::moment_from_field(&(-q), &b);
    // σ of q₀ (the position at the peak time, dt = 0); of the moment by
    // propagating q₀ and B_bg (with their correlation) through eq. (3).
    let cov = cov_unit * s2;
    let q_sigma = Vector3::new(cov[(0, 0)], cov[(1, 1)], cov[(2, 2)]).map(|v| v.max(0.0).sqrt());
    let mut jac = nalgebra::SMatrix::<f64, 3, 9>::zeros();
    for (col, step) in [(0, 1e-4), (1, 1e-4), (2, 1e-4), (6, 1e-3), (7, 1e-3), (8, 1e-3)] {
        let shifted = |sign: f64| {
            let mut y = x.clone();
            y[col] += sign * step;
            let qy = Vector3::new(y[0], y[1], y[2]);
            let by = Vector3::from(pass[peak].centre_nt) - Vector3::new(y[6], y[7], y[8]);
            dipole::moment_from_field(&(-qy), &by)
        };
        jac.set_column(col, &((shifted(1.0) - shifted(-1.0)) / (2.0 * step)));
    }
    let cov9 = nalgebra::SMatrix::<f64, 9, 9>::from_iterator(cov.iter().copied());
    let m_var = (jac * cov9 * jac.transpose()).diagonal();
    let p = &pass[peak];
    Some(TargetFrame {
        seq: p.seq,
        t_s: p.t_s,
        position_m: q.into(),
        position_sigma_m: q_sigma.into(),
        moment_am2: m.into(),
        moment_sigma_am2: m_var.map(|v| v.max(0.0).sqrt()).into(),
        nss_peak_nt_per_m: all[top].1,
        frames: all.len() as u32,
        frames_used: n as u32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact frames of a straight pass over a dipole: the platform moves
    /// along x at 1 m/s, 100 Hz, the target 2.5 m below the track; the
    /// field at the centre and the analytic tensor, plus a uniform Earth.
    fn pass(earth: Vector3<f64>, target: Vector3<f64>, m: Vector3<f64>) -> Vec<CorrectedFrame> {
        (0..2000u64)
            .map(|i| {
                let t = i as f64 * 0.01;
                let x = Vector3::new(-10.0 + t, 0.0, 0.0);
                let r = x - target;
                let g = dipole::jacobian_position(&r, &m);
                let mut f = CorrectedFrame { seq: i, t_s: t, flags: 0, ..Default::default() };
                f.centre_nt = (earth + dipole::field_nt(&r, &m)).into();
                f.gradient_nt_per_m = [g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]];
                f.nss_nt_per_m = {
                    let e = g.symmetric_eigen().eigenvalues;
                    let mut l: Vec<f64> = e.iter().copied().collect();
                    l.sort_by(|a, b| b.total_cmp(a));
                    (-l[1] * l[1] - l[0] * l[2]).max(0.0).sqrt()
                };
                f
            })
            .collect()
    }

    #[test]
    fn a_pass_over_a_dipole_is_located_at_its_position_and_moment() {
        let target = Vector3::new(0.0, 0.3, 2.5);
        let m = Vector3::new(2.0, 1.0, 4.0);
        let mut loc = Locator::new(LocateConfig::default());
        let frames = pass(Vector3::new(17_000.0, 2_300.0, 48_000.0), target, m);
        let mut found: Vec<TargetFrame> = frames.iter().flat_map(|f| loc.push(f)).collect();
        found.extend(loc.finish());
        assert_eq!(found.len(), 1, "{:?}", loc.counts());
        let t = &found[0];
        // At the peak the platform is above the target (x = 0 at t = 10 s).
        let x_peak = -10.0 + t.t_s;
        let want = target - Vector3::new(x_peak, 0.0, 0.0);
        let got = Vector3::from(t.position_m);
        assert!((got - want).norm() < 0.01, "{got} vs {want}");
        assert!((Vector3::from(t.moment_am2) - m).norm() < 0.01 * m.norm(), "{:?}", t.moment_am2);
        assert!(t.frames > 100 && t.frames_used > 20 && t.frames_used < t.frames);
    }

    #[test]
    fn invalid_frames_are_counted_and_short_passes_are_not_located() {
        let frames = pass(Vector3::new(0.0, 0.0, 50_000.0), Vector3::new(0.0, 0.0, 2.5), Vector3::new(0.0, 0.0, 50.0));
        let mut loc = Locator::new(LocateConfig { min_pass_frames: 5000, ..Default::default() });
        let mut bad = frames[0];
        bad.flags |= flags::TENSOR_INVALID;
        assert!(loc.push(&bad).is_empty());
        let mut found: Vec<_> = frames.iter().flat_map(|f| loc.push(f)).collect();
        found.extend(loc.finish());
        assert!(found.is_empty());
        let c = loc.counts();
        assert_eq!((c.invalid, c.passes, c.passes_not_located), (1, 1, 1));
    }
}
