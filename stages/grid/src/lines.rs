//! The survey's lines as the maps use them (docs/method.md §10): the geo
//! stream's `line` numbers (the georeference stage splits the track at its
//! turns, §9), the lines' common direction and their spacing. A line
//! flown across the others (a tie line) is left out of the along-line
//! averaging.

use magpipe_georeference::{LineConfig, LineTracker};
use magpipe_schemas::GeoFrame;
use nalgebra::Vector2;

/// How far a line's direction may be from the survey's to be one of its
/// lines (a tie line is near 90° off).
pub const MAX_OFF_DIRECTION_DEG: f64 = 20.0;

/// The lines of a track.
#[derive(Debug, Clone, PartialEq)]
pub struct Lines {
    /// Per sample: its line; 0 in a turn or on a tie line.
    pub line: Vec<u32>,
    /// The lines' direction (north, east), a unit vector, the first line's way.
    pub direction: Vector2<f64>,
    /// The median distance between neighbouring lines, m.
    pub spacing_m: f64,
}

/// Numbers the lines of `frames` (the geo stream, in order) as the
/// georeference stage does, where the stream carries none (one recorded
/// before lines were numbered, or made outside the stage). Returns whether
/// it did.
pub fn number(frames: &mut [GeoFrame]) -> bool {
    if frames.iter().any(|f| f.line != 0) {
        return false;
    }
    let mut tracker = LineTracker::new(LineConfig::default());
    let mut out = Vec::with_capacity(frames.len());
    tracker.push(frames, &mut out);
    tracker.finish(&mut out);
    for (f, labelled) in frames.iter_mut().zip(out) {
        f.line = labelled.line;
    }
    true
}

/// The lines of samples at `positions_m` (north, east) numbered `numbers`.
pub fn of(positions_m: &[Vector2<f64>], numbers: &[u32]) -> Option<Lines> {
    let count = numbers.iter().copied().max().unwrap_or(0) as usize;
    if count == 0 {
        return None;
    }
    // Each line's chord, first sample to last.
    let mut ends: Vec<Option<(Vector2<f64>, Vector2<f64>)>> = vec![None; count + 1];
    for (p, &l) in positions_m.iter().zip(numbers) {
        if l > 0 {
            let e = &mut ends[l as usize];
            *e = Some(e.map_or((*p, *p), |(a, _)| (a, *p)));
        }
    }
    // The direction: the mean of the doubled chord angles (a line flown
    // back is the same direction), weighted by length.
    let (mut c, mut s) = (0.0, 0.0);
    for (a, b) in ends.iter().flatten() {
        let d = b - a;
        let angle = d.y.atan2(d.x);
        c += d.norm() * (2.0 * angle).cos();
        s += d.norm() * (2.0 * angle).sin();
    }
    let mean = 0.5 * s.atan2(c);
    let mut direction = Vector2::new(mean.cos(), mean.sin());
    let cos_max = MAX_OFF_DIRECTION_DEG.to_radians().cos();
    let along: Vec<bool> = ends
        .iter()
        .map(|e| e.is_some_and(|(a, b)| (b - a).norm() > 0.0 && ((b - a).normalize().dot(&direction)).abs() >= cos_max))
        .collect();
    let line: Vec<u32> = numbers.iter().map(|&l| if along[l as usize] { l } else { 0 }).collect();
    let first = (1..=count).find(|&l| along[l])?;
    if let Some((a, b)) = ends[first]
        && (b - a).dot(&direction) < 0.0
    {
        direction = -direction;
    }
    let spacing_m = spacing(positions_m, &line, count, &direction);
    Some(Lines { line, direction, spacing_m })
}

/// The median gap between the lines' mean cross-line positions.
fn spacing(positions_m: &[Vector2<f64>], line: &[u32], lines: usize, direction: &Vector2<f64>) -> f64 {
    let across = Vector2::new(-direction.y, direction.x);
    let mut sum = vec![(0.0, 0usize); lines + 1];
    for (p, &l) in positions_m.iter().zip(line) {
        if l > 0 {
            sum[l as usize].0 += p.dot(&across);
            sum[l as usize].1 += 1;
        }
    }
    let mut at: Vec<f64> = sum[1..].iter().filter(|(_, c)| *c > 0).map(|(s, c)| s / *c as f64).collect();
    at.sort_by(f64::total_cmp);
    let mut gaps: Vec<f64> = at.windows(2).map(|w| w[1] - w[0]).filter(|g| *g > 0.0).collect();
    if gaps.is_empty() {
        return f64::NAN;
    }
    gaps.sort_by(f64::total_cmp);
    gaps[gaps.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_give_their_direction_and_spacing_and_a_tie_line_is_left_out() {
        // Five lines north-east and back, 3 m apart, then a tie line across.
        let d = Vector2::new(1.0, 1.0).normalize();
        let across = Vector2::new(-d.y, d.x);
        let (mut p, mut n) = (Vec::new(), Vec::new());
        for l in 0..5 {
            for i in 0..=100 {
                let t = if l % 2 == 0 { i as f64 * 0.4 } else { 40.0 - i as f64 * 0.4 };
                p.push(d * t + across * (3.0 * l as f64));
                n.push(l as u32 + 1);
            }
        }
        for i in 0..=60 {
            p.push(d * 20.0 + across * (i as f64 * 0.2));
            n.push(6);
        }
        let lines = of(&p, &n).unwrap();
        assert!((lines.direction - d).norm() < 1e-3, "{:?}", lines.direction);
        assert!((lines.spacing_m - 3.0).abs() < 1e-9, "{}", lines.spacing_m);
        assert!(lines.line[505..].iter().all(|&l| l == 0), "the tie line is out");
        assert_eq!(lines.line[..505], n[..505]);
        assert!(of(&p, &vec![0; p.len()]).is_none());
    }

    #[test]
    fn a_stream_without_line_numbers_is_numbered_and_one_with_them_is_kept() {
        // Two lines 40 m north and back, 4 m apart, joined by a half circle.
        let mut frames = Vec::new();
        let mut push = |n: f64, e: f64| {
            let k = frames.len();
            frames.push(GeoFrame {
                seq: k as u64,
                t_s: k as f64 * 0.02,
                position_ned_m: [n, e, 0.0],
                ..Default::default()
            });
        };
        (0..=1000).for_each(|i| push(i as f64 * 0.04, 0.0));
        (1..157).for_each(|i| {
            let a = std::f64::consts::PI * i as f64 / 157.0;
            push(40.0 + 2.0 * a.sin(), 2.0 - 2.0 * a.cos());
        });
        (0..=1000).for_each(|i| push(40.0 - i as f64 * 0.04, 4.0));
        assert!(number(&mut frames));
        assert_eq!((frames[500].line, frames[1157 + 500].line, frames[1078].line), (1, 2, 0));
        frames[500].line = 7;
        assert!(!number(&mut frames), "numbers there are kept");
        assert_eq!(frames[500].line, 7);
    }
}
