//! The track split into survey lines as it is flown (docs/method.md §9,
//! *Lines*): a frame's course is the track's chord from a baseline behind
//! it to a baseline ahead; a straight stretch starts where the chords
//! behind and ahead agree within [`MAX_OFF_COURSE_DEG`] and goes on while
//! the course keeps within that of its mean course; a stretch that runs at least
//! [`LineConfig::min_line_m`] is a line, numbered 1, 2, … in the order
//! flown. Turns, stops, shorter stretches and frames without navigation are
//! line 0.
//!
//! Live, a frame waits until the track has run a baseline past it (and a
//! new stretch until it is long enough to be a line), at most
//! [`LineConfig::max_wait_s`]: the labels never change once out, and the
//! same frames give the same lines whatever the batches.

use std::collections::VecDeque;

use magpipe_schemas::GeoFrame;
use magpipe_schemas::frame::flags;
use nalgebra::Vector2;

/// How far the course may swing on a line (sway and steering; a turn
/// crosses it within a few metres).
pub const MAX_OFF_COURSE_DEG: f64 = 20.0;

/// How lines are told from turns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineConfig {
    /// The chord either side that gives a frame's course, m (about the
    /// line spacing: short enough to see a turn, long enough to average
    /// the sway).
    pub baseline_m: f64,
    /// A straight stretch shorter than this is part of a turn, m.
    pub min_line_m: f64,
    /// The longest a frame is held for its label, s (a stop, a slow line).
    pub max_wait_s: f64,
}

impl Default for LineConfig {
    fn default() -> Self {
        Self { baseline_m: 2.0, min_line_m: 10.0, max_wait_s: 30.0 }
    }
}

/// A frame held for its label, with where it is.
#[derive(Debug, Clone, Copy)]
struct Held {
    frame: GeoFrame,
    /// Horizontal position (north, east), m; `None` without navigation.
    at: Option<Vector2<f64>>,
    /// Distance along the track since the first frame, m.
    along_m: f64,
}

/// The straight stretch being flown.
#[derive(Debug, Clone, Copy)]
struct Stretch {
    /// Its frames' mean course (a unit vector), and their sum.
    course: Vector2<f64>,
    sum: Vector2<f64>,
    start_along_m: f64,
    start_t_s: f64,
    /// Its number once it is long enough to be a line.
    number: Option<u32>,
}

/// Geo frames in, the same frames out in order with their `line` set.
#[derive(Debug)]
pub struct LineTracker {
    cfg: LineConfig,
    /// Frames not yet out: `decided` of them have their course judged.
    held: VecDeque<Held>,
    decided: usize,
    /// Of the decided frames, those still waiting for their stretch to
    /// become a line (they are its first ones).
    waiting: usize,
    stretch: Option<Stretch>,
    /// The last frame with a position, for the distance along the track.
    last: Option<(Vector2<f64>, f64)>,
    /// Frames dropped from the front of `held` that a later frame's chord
    /// behind may still reach (the oldest within a baseline).
    behind: VecDeque<(Vector2<f64>, f64)>,
    lines: u32,
}

impl LineTracker {
    pub fn new(cfg: LineConfig) -> Self {
        Self {
            cfg,
            held: VecDeque::new(),
            decided: 0,
            waiting: 0,
            stretch: None,
            last: None,
            behind: VecDeque::new(),
            lines: 0,
        }
    }

    /// Lines found so far.
    pub fn lines(&self) -> u32 {
        self.lines
    }

    /// Frames in flown order; those whose line is known go to `out`.
    pub fn push(&mut self, frames: &[GeoFrame], out: &mut Vec<GeoFrame>) {
        for f in frames {
            let p = Vector2::new(f.position_ned_m[0], f.position_ned_m[1]);
            let at = (f.flags & flags::NAV_MISSING == 0 && p.iter().all(|v| v.is_finite())).then_some(p);
            let along_m = match (at, self.last) {
                (Some(p), Some((q, s))) => s + (p - q).norm(),
                (_, Some((_, s))) => s,
                (_, None) => 0.0,
            };
            if let Some(p) = at {
                self.last = Some((p, along_m));
            }
            self.held.push_back(Held { frame: *f, at, along_m });
            self.judge(false);
        }
        self.release(out, false);
    }

    /// The stream ended: every frame goes out, judged on the track there is.
    pub fn finish(&mut self, out: &mut Vec<GeoFrame>) {
        self.judge(true);
        self.release(out, true);
    }

    /// Judges the held frames that have a baseline of track ahead (all of
    /// them at the end, or when the oldest has waited too long).
    fn judge(&mut self, end: bool) {
        while self.decided < self.held.len() {
            let i = self.decided;
            let h = self.held[i];
            let newest = self.held[self.held.len() - 1];
            let waited = newest.frame.t_s - h.frame.t_s > self.cfg.max_wait_s;
            let ahead = newest.along_m - h.along_m >= self.cfg.baseline_m;
            if !(end || waited || ahead || h.at.is_none()) {
                return;
            }
            let course = h.at.and_then(|p| self.course(i, p));
            self.extend(i, course);
            self.decided += 1;
        }
    }

    /// The frame's course where the chords behind and ahead agree.
    fn course(&self, i: usize, p: Vector2<f64>) -> Option<Vector2<f64>> {
        let along = self.held[i].along_m;
        let b = self.cfg.baseline_m;
        // Behind: the oldest position within a baseline (one already out,
        // or one held); along the track is never less than before.
        let first = |from: usize| self.held.range(from..i).find_map(|o| o.at);
        let back = self
            .behind
            .iter()
            .find(|(_, s)| along - s <= b)
            .map(|(q, _)| *q)
            .or_else(|| first(self.held.partition_point(|o| along - o.along_m > b)));
        // Ahead: the first position a baseline on, or the last there is.
        let on = self.held.partition_point(|o| o.along_m - along < b).max(i + 1);
        let ahead =
            self.held.range(on..).find_map(|o| o.at).or_else(|| self.held.range(i + 1..).rev().find_map(|o| o.at));
        let (back, ahead) = (back?, ahead?);
        let chord = ahead - back;
        // Under a baseline end to end: a stop, or the track's ends.
        if chord.norm() < b {
            return None;
        }
        let course = chord.normalize();
        let cos_max = MAX_OFF_COURSE_DEG.to_radians().cos();
        // On a line the whole chord keeps to the line's course; off one, a
        // new one starts where the track runs straight through the frame.
        let (back, ahead) = (p - back, ahead - p);
        let straight =
            back.norm() >= 0.5 * b && ahead.norm() >= 0.5 * b && back.normalize().dot(&ahead.normalize()) >= cos_max;
        let on_line = self.stretch.is_some_and(|s| course.dot(&s.course) >= cos_max);
        (on_line || straight).then_some(course)
    }

    /// The stretch goes on with held frame `i` of `course` (`None`: not
    /// straight), which takes the stretch's line once it has one.
    fn extend(&mut self, i: usize, course: Option<Vector2<f64>>) {
        let cos_max = MAX_OFF_COURSE_DEG.to_radians().cos();
        let (along_m, t_s) = (self.held[i].along_m, self.held[i].frame.t_s);
        let goes_on = matches!((course, &self.stretch), (Some(c), Some(s)) if c.dot(&s.course) >= cos_max);
        if !goes_on {
            // The stretch ends; its frames that wait were part of a turn.
            self.waiting = 0;
            self.stretch = course.map(|c| Stretch {
                course: c,
                sum: Vector2::zeros(),
                start_along_m: along_m,
                start_t_s: t_s,
                number: None,
            });
        }
        let Some(s) = &mut self.stretch else { return };
        // The mean settles on the line's course (a stretch may start in the
        // last of a wide turn).
        if let Some(c) = course {
            s.sum += c;
            s.course = s.sum.normalize();
        }
        if let Some(n) = s.number {
            self.held[i].frame.line = n;
            return;
        }
        self.waiting += 1;
        if along_m - s.start_along_m >= self.cfg.min_line_m || t_s - s.start_t_s > self.cfg.max_wait_s {
            self.lines += 1;
            s.number = Some(self.lines);
            for h in self.held.range_mut(i + 1 - self.waiting..=i) {
                h.frame.line = self.lines;
            }
            self.waiting = 0;
        }
    }

    /// Sends the frames whose line is known: all judged ones but those of a
    /// stretch not yet long enough (at the end, all: a short one is 0).
    fn release(&mut self, out: &mut Vec<GeoFrame>, end: bool) {
        let labelled = if end { self.decided } else { self.decided - self.waiting };
        for h in self.held.drain(..labelled) {
            out.push(h.frame);
            if let Some(p) = h.at {
                self.behind.push_back((p, h.along_m));
            }
        }
        self.decided -= labelled;
        if end {
            self.waiting = 0;
        }
        // Behind a frame still held, a baseline is all a chord reaches.
        let next = self.held.front().map(|h| h.along_m).or(self.last.map(|(_, s)| s));
        let reach = next.unwrap_or(f64::INFINITY) - self.cfg.baseline_m;
        while self.behind.front().is_some_and(|(_, s)| *s < reach) {
            self.behind.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lawnmower track: `lines` lines north and back, `spacing` apart,
    /// joined by half circles, a frame every 4 cm, 50 frames a second; the
    /// true line of each (0 in the turns).
    fn lawnmower(lines: usize, length: f64, spacing: f64) -> (Vec<GeoFrame>, Vec<u32>) {
        let mut p = Vec::new();
        let mut truth = Vec::new();
        let step = 0.04;
        for l in 0..lines {
            let e = l as f64 * spacing;
            let (from, to) = if l % 2 == 0 { (0.0, length) } else { (length, 0.0) };
            let k = (length / step) as usize;
            for i in 0..=k {
                p.push([from + (to - from) * i as f64 / k as f64, e]);
                truth.push(l as u32 + 1);
            }
            if l + 1 < lines {
                let r = spacing / 2.0;
                let m = (std::f64::consts::PI * r / step) as usize;
                for i in 1..m {
                    let a = std::f64::consts::PI * i as f64 / m as f64;
                    let n = if l % 2 == 0 { length + r * a.sin() } else { -r * a.sin() };
                    p.push([n, e + r - r * a.cos()]);
                    truth.push(0);
                }
            }
        }
        let frames = p
            .iter()
            .enumerate()
            .map(|(i, q)| GeoFrame {
                seq: i as u64,
                t_s: i as f64 / 50.0,
                position_ned_m: [q[0], q[1], 0.0],
                ..Default::default()
            })
            .collect();
        (frames, truth)
    }

    /// The frames through a tracker in batches of `batch`.
    fn track(frames: &[GeoFrame], cfg: LineConfig, batch: usize) -> Vec<GeoFrame> {
        let mut t = LineTracker::new(cfg);
        let mut out = Vec::new();
        for b in frames.chunks(batch) {
            t.push(b, &mut out);
        }
        t.finish(&mut out);
        out
    }

    #[test]
    fn a_lawnmower_track_splits_into_its_lines_as_it_is_flown() {
        for spacing in [2.0, 4.0, 25.0] {
            let (frames, truth) = lawnmower(7, 56.0, spacing);
            let cfg = LineConfig { baseline_m: spacing.min(5.0), ..Default::default() };
            let out = track(&frames, cfg, 1);
            assert_eq!(out.len(), frames.len());
            assert!(out.iter().zip(&frames).all(|(a, b)| a.seq == b.seq), "every frame once, in order");
            assert_eq!(out.iter().map(|f| f.line).max(), Some(7), "spacing {spacing}");
            // A baseline from each line's ends the line is the true one; in
            // the middle of a turn it is 0.
            let b = cfg.baseline_m;
            let wrong: Vec<_> = out
                .iter()
                .zip(&truth)
                .filter(|&(f, &t)| {
                    let n = f.position_ned_m[0];
                    let inside = n > b && n < 56.0 - b;
                    (t > 0 && inside && f.line != t)
                        || (t == 0 && (n - 28.0).abs() > 28.0 + spacing / 4.0 && f.line != 0)
                })
                .map(|(f, t)| (f.seq, f.line, *t))
                .collect();
            assert!(
                wrong.is_empty(),
                "spacing {spacing}: {} wrong, first {:?}",
                wrong.len(),
                &wrong[..wrong.len().min(5)]
            );
            // Whatever the batches, the same lines.
            for batch in [7, 333, frames.len()] {
                let again = track(&frames, cfg, batch);
                assert!(again.iter().zip(&out).all(|(a, b)| a.line == b.line), "batches of {batch}");
            }
        }
    }

    #[test]
    fn a_frame_waits_no_longer_than_its_baseline_ahead_and_a_stop_is_a_turn() {
        // 20 m north at 1 m/s, 60 s standing with 1 cm of jitter, 20 m on.
        let mut frames = Vec::new();
        let mut at = |t: f64, n: f64| {
            let jitter = 0.01 * ((frames.len() as f64) * 1.7).sin();
            frames.push(GeoFrame {
                seq: frames.len() as u64,
                t_s: t,
                position_ned_m: [n + jitter, 0.0, 0.0],
                ..Default::default()
            })
        };
        for i in 0..=1000 {
            at(i as f64 / 50.0, 20.0 * i as f64 / 1000.0);
        }
        for i in 1..3000 {
            at(20.0 + i as f64 / 50.0, 20.0);
        }
        for i in 0..=1000 {
            at(80.0 + i as f64 / 50.0, 20.0 + 20.0 * i as f64 / 1000.0);
        }
        let mut t = LineTracker::new(LineConfig::default());
        let mut out = Vec::new();
        let mut most_held = 0;
        for f in &frames {
            t.push(std::slice::from_ref(f), &mut out);
            most_held = most_held.max(f.seq + 1 - out.len() as u64);
        }
        t.finish(&mut out);
        // On a line a frame waits for its baseline (2 m, 100 frames); a new
        // stretch for its 10 m (500 frames); the stop at most 30 s.
        assert!(most_held <= 1500, "held {most_held} frames");
        assert_eq!(t.lines(), 2);
        let standing: Vec<_> = out.iter().filter(|f| f.t_s > 22.0 && f.t_s < 78.0).collect();
        assert!(standing.iter().all(|f| f.line == 0), "standing still is no line");
        assert!(out.iter().filter(|f| f.t_s > 3.0 && f.t_s < 8.0).all(|f| f.line == 1));
        assert!(out.iter().filter(|f| f.t_s > 85.0 && f.t_s < 95.0).all(|f| f.line == 2));
    }

    #[test]
    fn frames_without_navigation_pass_at_once_as_line_0_and_break_the_line() {
        let (mut frames, _) = lawnmower(1, 40.0, 2.0);
        for f in &mut frames[400..420] {
            f.flags |= flags::NAV_MISSING;
            f.position_ned_m = [f64::NAN; 3];
        }
        let out = track(&frames, LineConfig::default(), 50);
        assert!(out[400..420].iter().all(|f| f.line == 0));
        let (before, after) = (out[300].line, out[600].line);
        assert!(before == 1 && after == 2, "{before} then {after}");
    }
}
