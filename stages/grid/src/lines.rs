//! The track split into survey lines at its turns (docs/method.md §10):
//! a sample is on a line where the track, over a baseline either side,
//! runs within [`MAX_OFF_COURSE_DEG`] of the survey's line direction; a run
//! of such samples flown one way is a line. Turns are line 0.

use nalgebra::Vector2;

/// How far the course may swing from the line direction on a line (sway
/// and steering; a turn crosses it within a few metres).
pub const MAX_OFF_COURSE_DEG: f64 = 20.0;

/// The lines of a track.
#[derive(Debug, Clone, PartialEq)]
pub struct Lines {
    /// Per sample: its line, 1, 2, … in the order flown; 0 in a turn.
    pub line: Vec<u32>,
    /// The lines' direction (north, east), a unit vector; its sign is the first line's.
    pub direction: Vector2<f64>,
    /// The median distance between neighbouring lines, m.
    pub spacing_m: f64,
}

/// Splits the track `positions_m` (north, east, in the order flown) into
/// lines; `baseline_m` is the stretch of track either side that gives a
/// sample's course (about one line spacing).
pub fn split(positions_m: &[Vector2<f64>], baseline_m: f64) -> Option<Lines> {
    let n = positions_m.len();
    if n < 3 {
        return None;
    }
    // Distance along the track, for a baseline in metres whatever the speed.
    let mut along = vec![0.0; n];
    for i in 1..n {
        along[i] = along[i - 1] + (positions_m[i] - positions_m[i - 1]).norm();
    }
    let mut course = vec![Vector2::zeros(); n];
    let (mut lo, mut hi) = (0, 0);
    for i in 0..n {
        while along[i] - along[lo] > baseline_m {
            lo += 1;
        }
        while hi + 1 < n && along[hi] - along[i] < baseline_m {
            hi += 1;
        }
        let d = positions_m[hi] - positions_m[lo];
        course[i] = if d.norm() > 0.0 { d / d.norm() } else { Vector2::zeros() };
    }
    // The line direction: the mean of the doubled course angles (a line
    // flown back is the same line direction), weighted by the distance.
    let (mut c, mut s) = (0.0, 0.0);
    for i in 1..n {
        let a = course[i].y.atan2(course[i].x);
        let w = along[i] - along[i - 1];
        c += w * (2.0 * a).cos();
        s += w * (2.0 * a).sin();
    }
    let mean = 0.5 * s.atan2(c);
    let mut direction = Vector2::new(mean.cos(), mean.sin());
    let cos_max = MAX_OFF_COURSE_DEG.to_radians().cos();
    let mut line = vec![0u32; n];
    let (mut current, mut next, mut sign) = (0u32, 1u32, 0.0);
    for i in 0..n {
        let c = course[i].dot(&direction);
        if c.abs() >= cos_max {
            if current == 0 || c.signum() != sign {
                current = next;
                next += 1;
                sign = c.signum();
            }
            line[i] = current;
        } else {
            current = 0;
        }
    }
    // Lines shorter than a tenth of the longest are pieces of turns.
    let count = next as usize;
    let mut length = vec![0.0; count];
    for i in 1..n {
        if line[i] != 0 && line[i] == line[i - 1] {
            length[line[i] as usize] += along[i] - along[i - 1];
        }
    }
    let longest = length.iter().copied().fold(0.0, f64::max);
    let mut renumber = vec![0u32; count];
    let mut k = 0;
    for l in 1..count {
        if length[l] >= 0.1 * longest {
            k += 1;
            renumber[l] = k;
        }
    }
    line.iter_mut().for_each(|l| *l = renumber[*l as usize]);
    if k == 0 {
        return None;
    }
    if line.iter().position(|&l| l == 1).is_some_and(|i| course[i].dot(&direction) < 0.0) {
        direction = -direction;
    }
    let spacing_m = spacing(positions_m, &line, k as usize, &direction);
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

    /// A lawnmower track: `lines` lines north and back, `spacing` apart,
    /// joined by half circles, sampled every 2 cm.
    fn lawnmower(lines: usize, length: f64, spacing: f64) -> (Vec<Vector2<f64>>, Vec<u32>) {
        let mut p = Vec::new();
        let mut truth = Vec::new();
        let step = 0.02;
        for l in 0..lines {
            let e = l as f64 * spacing;
            let (from, to) = if l % 2 == 0 { (0.0, length) } else { (length, 0.0) };
            let k = (length / step) as usize;
            for i in 0..=k {
                p.push(Vector2::new(from + (to - from) * i as f64 / k as f64, e));
                truth.push(l as u32 + 1);
            }
            if l + 1 < lines {
                let r = spacing / 2.0;
                let m = (std::f64::consts::PI * r / step) as usize;
                for i in 1..m {
                    let a = std::f64::consts::PI * i as f64 / m as f64;
                    let n = if l % 2 == 0 { length + r * a.sin() } else { -r * a.sin() };
                    p.push(Vector2::new(n, e + r - r * a.cos()));
                    truth.push(0);
                }
            }
        }
        (p, truth)
    }

    #[test]
    fn a_lawnmower_track_splits_into_its_lines_with_its_spacing() {
        for spacing in [2.0, 4.0, 25.0] {
            let (p, truth) = lawnmower(7, 56.0, spacing);
            let lines = split(&p, spacing.min(5.0)).unwrap();
            assert!((lines.spacing_m - spacing).abs() < 1e-6, "{} against {spacing}", lines.spacing_m);
            assert!((lines.direction - Vector2::new(1.0, 0.0)).norm() < 1e-4, "{:?}", lines.direction);
            assert_eq!(lines.line.iter().max(), Some(&7));
            // On each line's straight part (a baseline away from its ends) the
            // line is the true one; in the turns' middles it is 0.
            let wrong = p
                .iter()
                .zip(&truth)
                .zip(&lines.line)
                .filter(|&((q, &t), &l)| {
                    let inside = q.x > spacing.min(5.0) && q.x < 56.0 - spacing.min(5.0);
                    (t > 0 && inside && l != t) || (t == 0 && (q.x - 28.0).abs() > 28.0 + spacing / 4.0 && l != 0)
                })
                .count();
            assert_eq!(wrong, 0, "spacing {spacing}");
        }
    }
}
