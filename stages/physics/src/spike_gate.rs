//! Spike gate: a Hampel-type filter on four channels at once (three raw
//! axes and the reference magnitude, or the source moment on the bench), with
//! a delay of `half_window` samples.
//!
//! The centre sample is compared with the median of its left and of its
//! right neighbours (±`half_window` samples), each moved along the local
//! slope; it is rejected when it disagrees with both by more than `k` robust
//! standard deviations and by more than `floor` (which keeps a quiet window
//! from rejecting ordinary noise). Slope and noise come from the window's
//! successive differences (median, and 1.4826 × MAD / √2), so a steady
//! rotation does not widen the gate, and a step between two static attitudes
//! passes because one side agrees. The first and last sample of a stream have
//! no neighbours on one side and pass unchecked. A sample within half the
//! floor of the mean of its two neighbours passes at once (the common case,
//! and what keeps the gate cheap).

use std::collections::VecDeque;

/// Channels gated together.
pub const CHANNELS: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    pub half_window: usize,
    pub k: f64,
    /// Per channel, in the channel's unit.
    pub floor: [f64; CHANNELS],
}

#[derive(Debug, Clone)]
pub struct HampelGate {
    cfg: GateConfig,
    /// Samples `base .. base + len`.
    buf: VecDeque<[f64; CHANNELS]>,
    base: u64,
    next: u64,
    /// Scratch space reused by every decision.
    scratch: [Vec<f64>; 3],
}

impl HampelGate {
    pub fn new(cfg: GateConfig) -> Self {
        let n = 2 * cfg.half_window + 2;
        Self {
            cfg,
            buf: VecDeque::with_capacity(n),
            base: 0,
            next: 0,
            scratch: [Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n)],
        }
    }

    /// Adds a sample; returns the sample `half_window` back, decided.
    pub fn push(&mut self, sample: [f64; CHANNELS]) -> Option<([f64; CHANNELS], bool)> {
        self.buf.push_back(sample);
        let end = self.base + self.buf.len() as u64;
        (end > self.next + self.cfg.half_window as u64).then(|| self.decide(end))
    }

    /// Decides the samples still waiting for their right-hand neighbours.
    pub fn flush(&mut self) -> Vec<([f64; CHANNELS], bool)> {
        let end = self.base + self.buf.len() as u64;
        let mut out = Vec::new();
        while self.next < end {
            out.push(self.decide(end));
        }
        out
    }

    fn decide(&mut self, end: u64) -> ([f64; CHANNELS], bool) {
        let h = self.cfg.half_window as u64;
        let lo = self.next.saturating_sub(h).max(self.base);
        let hi = (self.next + h + 1).min(end);
        let centre = self.buf[(self.next - self.base) as usize];
        let mut ok = true;
        let at = |i: u64, c: usize| self.buf[(i - self.base) as usize][c];
        // Fast path: a sample within half the floor of the mean of its two
        // neighbours on every channel is no spike (nor is a neighbour).
        let quiet = lo < self.next
            && self.next + 1 < hi
            && (0..CHANNELS).all(|c| {
                (centre[c] - 0.5 * (at(self.next - 1, c) + at(self.next + 1, c))).abs() <= 0.5 * self.cfg.floor[c]
            });
        if !quiet && hi - lo >= 3 && lo < self.next && self.next + 1 < hi {
            let [d, left, right] = &mut self.scratch;
            for (c, &centre_c) in centre.iter().enumerate() {
                // Successive differences give the local slope and, robustly,
                // the noise.
                d.clear();
                d.extend((lo..hi - 1).map(|i| at(i + 1, c) - at(i, c)));
                let slope = median(d);
                for v in d.iter_mut() {
                    *v = (*v - slope).abs();
                }
                let sigma = 1.4826 * median(d) / std::f64::consts::SQRT_2;
                // The centre is predicted from each side separately, so a
                // step between attitudes leaves one side that agrees.
                left.clear();
                right.clear();
                left.extend((lo..self.next).map(|i| at(i, c)));
                right.extend((self.next + 1..hi).map(|i| at(i, c)));
                let from_left = median(left) + slope * (left.len() as f64 + 1.0) / 2.0;
                let from_right = median(right) - slope * (right.len() as f64 + 1.0) / 2.0;
                let limit = (self.cfg.k * sigma).max(self.cfg.floor[c]) + slope.abs();
                if (centre_c - from_left).abs() > limit && (centre_c - from_right).abs() > limit {
                    ok = false;
                    break;
                }
            }
        }
        self.next += 1;
        while self.base + h < self.next && !self.buf.is_empty() {
            self.buf.pop_front();
            self.base += 1;
        }
        (centre, ok)
    }
}

/// Median of a short slice (an insertion sort: windows hold a dozen values).
fn median(v: &mut [f64]) -> f64 {
    for i in 1..v.len() {
        let x = v[i];
        let mut j = i;
        while j > 0 && v[j - 1] > x {
            v[j] = v[j - 1];
            j -= 1;
        }
        v[j] = x;
    }
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(samples: &[[f64; CHANNELS]]) -> Vec<bool> {
        let mut g = HampelGate::new(GateConfig { half_window: 5, k: 5.0, floor: [5.0; CHANNELS] });
        let mut out: Vec<bool> = samples.iter().filter_map(|s| g.push(*s)).map(|(_, ok)| ok).collect();
        out.extend(g.flush().into_iter().map(|(_, ok)| ok));
        out
    }

    #[test]
    fn rejects_exactly_the_spikes_and_keeps_steps_and_ramps() {
        let mut s: Vec<[f64; CHANNELS]> = (0..200)
            .map(|i| {
                let step = if i < 100 { 0.0 } else { 30_000.0 };
                let ramp = i as f64 * 80.0;
                let wiggle = ((i * 7919) % 13) as f64 * 0.2 - 1.2;
                [step + wiggle, ramp + wiggle, -ramp, 50_000.0 + wiggle]
            })
            .collect();
        s[40][1] += 500.0;
        s[101][3] -= 300.0;
        s[198][0] += 1000.0;
        let ok = run(&s);
        assert_eq!(ok.len(), 200);
        let rejected: Vec<usize> = (0..200).filter(|&i| !ok[i]).collect();
        assert_eq!(rejected, vec![40, 101, 198]);
    }
}
