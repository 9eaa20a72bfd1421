//! The live join of corrected frames with the navigation (docs/method.md
//! §9 eq. 19): a frame waits until the navigation has passed its time, then
//! goes out in the world frame. Frames the navigation does not cover go out
//! flagged [`flags::NAV_MISSING`](magpipe_schemas::flags::NAV_MISSING) and
//! are counted; a stream that overlaps the navigation nowhere is refused.

use std::collections::VecDeque;

use magpipe_schemas::{CorrectedFrame, GeoFrame, NavFrame};

use crate::{Georeferencer, NavError, NavTrack};

/// What the join did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JoinCounts {
    pub joined: u64,
    /// Frames before the navigation's first sample.
    pub before: u64,
    /// Frames after its last.
    pub after: u64,
    /// Time span of the magnetic frames, s.
    pub mag_span_s: (f64, f64),
}

/// Corrected frames and navigation rows in, geo frames out in the
/// corrected frames' order.
#[derive(Debug)]
pub struct Join {
    geo: Georeferencer,
    track: NavTrack,
    /// The navigation is complete: nothing later will come.
    nav_ended: bool,
    pending: VecDeque<CorrectedFrame>,
    /// Where on the track the last frame was ([`NavTrack::at_near`]).
    hint: usize,
    /// The navigation's span over the whole run (the track forgets).
    nav_span_s: (f64, f64),
    /// The survey's date, for a main field whose origin the first
    /// navigation row sets.
    main_field_date: Option<String>,
    pub counts: JoinCounts,
}

impl Join {
    pub fn new(geo: Georeferencer, track: NavTrack) -> Self {
        Self {
            geo,
            track,
            nav_ended: false,
            pending: VecDeque::new(),
            hint: 0,
            nav_span_s: (f64::NAN, f64::NAN),
            main_field_date: None,
            counts: JoinCounts { mag_span_s: (f64::NAN, f64::NAN), ..Default::default() },
        }
    }

    /// The track (its local frame is set by the first row).
    pub fn track(&self) -> &NavTrack {
        &self.track
    }

    /// The main field on `date`, around the origin the first navigation
    /// row sets (when the track was made without one); no frame goes out
    /// before it is known.
    pub fn with_main_field_on(mut self, date: &str) -> Self {
        self.main_field_date = Some(date.into());
        self
    }

    /// Navigation rows, in time order after the ones before.
    pub fn push_nav(&mut self, rows: &[NavFrame], out: &mut Vec<GeoFrame>) -> Result<(), NavError> {
        for r in rows {
            self.track.push(r)?;
        }
        if let (Some(date), Some(frame)) = (&self.main_field_date, self.track.frame())
            && self.geo.main_field.is_none()
        {
            self.geo.main_field = Some(crate::MainField::new(frame, date).map_err(NavError::MainField)?);
        }
        if let Some(first) = rows.first() {
            if self.nav_span_s.0.is_nan() {
                self.nav_span_s.0 = first.t_s;
            }
            self.nav_span_s.1 = rows[rows.len() - 1].t_s;
        }
        self.release(out);
        Ok(())
    }

    /// No more navigation rows: every waiting frame can go.
    pub fn end_nav(&mut self, out: &mut Vec<GeoFrame>) {
        self.nav_ended = true;
        self.release(out);
    }

    /// Corrected frames, in time order.
    pub fn push_frames(&mut self, frames: &[CorrectedFrame], out: &mut Vec<GeoFrame>) {
        if let (Some(a), Some(b)) = (frames.first(), frames.last()) {
            if self.counts.mag_span_s.0.is_nan() {
                self.counts.mag_span_s.0 = a.t_s;
            }
            self.counts.mag_span_s.1 = b.t_s;
        }
        // Frames the navigation already covers go straight out (the usual
        // case: the navigation leads); the others wait in order.
        let (start, end) = self.track.span_s();
        for f in frames {
            if self.pending.is_empty() && f.t_s >= start && f.t_s <= end {
                out.push(self.placed(f));
            } else {
                self.pending.push_back(*f);
            }
        }
        self.release(out);
    }

    /// Both streams ended: refuses a run whose clocks never overlapped.
    pub fn finish(&mut self, out: &mut Vec<GeoFrame>) -> Result<JoinCounts, NavError> {
        self.end_nav(out);
        let c = self.counts;
        if c.joined == 0 && c.before + c.after > 0 {
            let (nav_start_s, nav_end_s) = self.nav_span_s;
            return Err(NavError::NoOverlap {
                mag_start_s: c.mag_span_s.0,
                mag_end_s: c.mag_span_s.1,
                nav_start_s,
                nav_end_s,
            });
        }
        Ok(c)
    }

    /// A frame within the track's span, counted as joined when it has a
    /// place on it (a NaN time has none).
    fn placed(&mut self, f: &CorrectedFrame) -> GeoFrame {
        match self.geo.on_track(&self.track, f, &mut self.hint) {
            Some(g) => {
                self.counts.joined += 1;
                g
            }
            None => Georeferencer::without_navigation(f),
        }
    }

    fn release(&mut self, out: &mut Vec<GeoFrame>) {
        let (start, end) = self.track.span_s();
        while let Some(f) = self.pending.front() {
            let g = if self.track.is_empty() || f.t_s > end {
                if !self.nav_ended {
                    break;
                }
                self.counts.after += u64::from(!self.track.is_empty());
                self.counts.before += u64::from(self.track.is_empty());
                Georeferencer::without_navigation(f)
            } else if f.t_s < start {
                self.counts.before += 1;
                Georeferencer::without_navigation(f)
            } else {
                let f = *f;
                self.placed(&f)
            };
            out.push(g);
            self.pending.pop_front();
        }
        if let Some(f) = self.pending.front() {
            self.hint = self.hint.saturating_sub(self.track.forget_before(f.t_s));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Mounting;
    use magpipe_schemas::frame::flags;
    use nalgebra::{Rotation3, Vector3};

    fn nav(t_s: f64, seq: u64) -> NavFrame {
        NavFrame { seq, t_s, enu_m: [t_s, 0.0, 0.0], attitude_deg: [0.0, 0.0, 90.0], ..Default::default() }
    }

    fn frames(from_s: f64, n: u64) -> Vec<CorrectedFrame> {
        (0..n)
            .map(|i| CorrectedFrame {
                seq: i,
                t_s: from_s + 0.01 * i as f64,
                centre_nt: [1.0, 0.0, 0.0],
                gradient_nt_per_m: [0.0; 5],
                ..Default::default()
            })
            .collect()
    }

    fn join() -> Join {
        let geo = Georeferencer { mounting: Mounting::new(Rotation3::identity(), Vector3::zeros()), main_field: None };
        Join::new(geo, NavTrack::empty(None))
    }

    #[test]
    fn frames_wait_for_the_navigation_and_leave_in_order_with_the_uncovered_ones_flagged() {
        let mut j = join();
        let mut out = Vec::new();
        // Frames 0.00–2.99 s arrive first; the navigation covers 0.5–2.0 s.
        j.push_frames(&frames(0.0, 300), &mut out);
        assert!(out.is_empty(), "nothing is known yet");
        j.push_nav(&[nav(0.5, 0), nav(1.0, 1)], &mut out).unwrap();
        assert_eq!(out.len(), 101, "up to 1.00 s");
        j.push_nav(&[nav(1.5, 2), nav(2.0, 3)], &mut out).unwrap();
        assert_eq!(out.len(), 201);
        let c = j.finish(&mut out).unwrap();
        assert_eq!(out.len(), 300);
        assert!(out.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert_eq!((c.before, c.joined, c.after), (50, 151, 99));
        let missing = |g: &GeoFrame| g.flags & flags::NAV_MISSING != 0 && g.position_ned_m[0].is_nan();
        assert!(out[..50].iter().all(missing) && out[201..].iter().all(missing));
        // Heading 90°: platform x is east; the position is linear in time.
        let g = &out[120];
        assert!((g.centre_ned_nt[1] - 1.0).abs() < 1e-12 && (g.position_ned_m[1] - 1.2).abs() < 1e-12);
    }

    #[test]
    fn a_main_field_whose_origin_the_first_row_sets_is_on_every_frame() {
        let mut j = join().with_main_field_on("2026-06-01");
        let mut out = Vec::new();
        j.push_frames(&frames(0.0, 100), &mut out);
        let row = |t_s: f64, seq| NavFrame {
            seq,
            t_s,
            geodetic: [55.75, 37.62 + 1e-5 * t_s, 150.0],
            attitude_deg: [0.0; 3],
            ..Default::default()
        };
        j.push_nav(&[row(0.0, 0), row(1.0, 1)], &mut out).unwrap();
        j.finish(&mut out).unwrap();
        assert_eq!(out.len(), 100);
        // Moscow in 2026: about 52 000 nT.
        assert!(out.iter().all(|g| (50_000.0..55_000.0).contains(&Vector3::from(g.main_field_ned_nt).norm())));
        assert!(out.iter().all(|g| g.anomaly_total_nt.is_finite()));
    }

    #[test]
    fn clocks_that_never_overlap_are_refused_naming_both_ranges() {
        let mut j = join();
        let mut out = Vec::new();
        j.push_nav(&[nav(100.0, 0), nav(101.0, 1)], &mut out).unwrap();
        j.push_frames(&frames(0.0, 100), &mut out);
        let e = j.finish(&mut out).unwrap_err();
        assert_eq!(e, NavError::NoOverlap { mag_start_s: 0.0, mag_end_s: 0.99, nav_start_s: 100.0, nav_end_s: 101.0 });
        assert!(e.to_string().contains("0.000–0.990 s") && e.to_string().contains("100.000–101.000 s"), "{e}");
        assert_eq!(out.len(), 100, "every frame still goes out, flagged");
    }
}
