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
//! no neighbours on one side and pass unchecked.
//!
//! The noise also comes from the stream itself: a running mean of each
//! channel's `|x − (x₋₁ + x₊₁)/2|` (about σ for white noise; each value
//! clipped at a few times the mean, so spikes hardly move it) widens the
//! limit to `k` times it, and the recording's step (the smallest non-zero
//! change seen, the quantisation of a digital sensor) raises the floor to
//! three steps. So a sensor noisier than its configuration says, or one
//! that toggles a bit while still, is not gated sample after sample. A
//! sample within half that floor, or five running noise levels, of the
//! mean of its two neighbours passes at once: the common case, and what
//! keeps the gate cheap on any noise.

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
    /// Running mean of each channel's clipped `|x − (x₋₁ + x₊₁)/2|`.
    noise: [f64; CHANNELS],
    /// Smallest non-zero change between successive samples, per channel.
    step: [f64; CHANNELS],
    /// Updates of `noise` so far.
    updates: u64,
    /// A ring: sample `i` at `i & mask`, holding `next − half_window ..
    /// end` (the decided ones still needed as left neighbours).
    ring: Vec<[f64; CHANNELS]>,
    mask: u64,
    /// Samples pushed.
    end: u64,
    /// The next sample to decide.
    next: u64,
    /// Scratch space reused by every decision.
    scratch: [Vec<f64>; 3],
}

impl HampelGate {
    pub fn new(cfg: GateConfig) -> Self {
        let n = 2 * cfg.half_window + 2;
        let size = n.next_power_of_two();
        Self {
            cfg,
            // Until the stream says otherwise, the floor stands for 8σ.
            noise: cfg.floor.map(|f| f / 8.0),
            step: [f64::INFINITY; CHANNELS],
            updates: 0,
            ring: vec![[0.0; CHANNELS]; size],
            mask: size as u64 - 1,
            end: 0,
            next: 0,
            scratch: [Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n)],
        }
    }

    #[inline(always)]
    fn at(&self, i: u64) -> &[f64; CHANNELS] {
        &self.ring[(i & self.mask) as usize]
    }

    /// Adds a sample; returns the sample `half_window` back, decided.
    pub fn push(&mut self, sample: [f64; CHANNELS]) -> Option<([f64; CHANNELS], bool)> {
        if self.end > 0 {
            let last = *self.at(self.end - 1);
            for c in 0..CHANNELS {
                let d = (sample[c] - last[c]).abs();
                if d > 0.0 && d < self.step[c] {
                    self.step[c] = d;
                }
            }
        }
        self.ring[(self.end & self.mask) as usize] = sample;
        self.end += 1;
        (self.end > self.next + self.cfg.half_window as u64).then(|| self.decide())
    }

    /// Decides the samples still waiting for their right-hand neighbours.
    pub fn flush(&mut self) -> Vec<([f64; CHANNELS], bool)> {
        let mut out = Vec::new();
        while self.next < self.end {
            out.push(self.decide());
        }
        out
    }

    fn decide(&mut self) -> ([f64; CHANNELS], bool) {
        let h = self.cfg.half_window as u64;
        let (next, end) = (self.next, self.end);
        let lo = next.saturating_sub(h);
        let hi = (next + h + 1).min(end);
        let centre = *self.at(next);
        let mut ok = true;
        let inner = lo < next && next + 1 < hi;
        // Fast path: a sample near the mean of its two neighbours on every
        // channel is no spike (nor is a neighbour).
        let mut quiet = inner;
        let mut floor = self.cfg.floor;
        if inner {
            let (before, after) = (*self.at(next - 1), *self.at(next + 1));
            // A plain mean of the first samples replaces the configured
            // guess; clipping starts once it rests on enough of them.
            let rate = 1.0 / (self.updates + 1).min(MEMORY) as f64;
            let clip = if self.updates < WARM_UP { f64::INFINITY } else { CLIP };
            self.updates += 1;
            for c in 0..CHANNELS {
                let d = (centre[c] - 0.5 * (before[c] + after[c])).abs();
                self.noise[c] += (d.min((clip * self.noise[c]).max(self.step[c])) - self.noise[c]) * rate;
                floor[c] = floor[c].max(QUANTA * self.step[c]).max(self.cfg.k * self.noise[c]);
                quiet &= d <= (0.5 * floor[c]).max(FAST * self.noise[c]);
            }
        }
        if inner && !quiet {
            let ring = &self.ring;
            let at = |i: u64, c: usize| ring[(i & self.mask) as usize][c];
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
                left.extend((lo..next).map(|i| at(i, c)));
                right.extend((next + 1..hi).map(|i| at(i, c)));
                let from_left = median(left) + slope * (left.len() as f64 + 1.0) / 2.0;
                let from_right = median(right) - slope * (right.len() as f64 + 1.0) / 2.0;
                let limit = (self.cfg.k * sigma).max(floor[c]) + slope.abs();
                if (centre_c - from_left).abs() > limit && (centre_c - from_right).abs() > limit {
                    ok = false;
                    break;
                }
            }
        }
        self.next += 1;
        (centre, ok)
    }
}

/// A sample within this many running noise levels of its neighbours' mean
/// is quiet (3.9σ of that difference for white noise: the slow path runs
/// for about one sample in 2500 per channel).
const FAST: f64 = 5.0;
/// Each update of the running noise is clipped at this many times it.
const CLIP: f64 = 3.0;
/// The running noise is a mean of about this many samples.
const MEMORY: u64 = 64;
/// Samples before the running noise is clipped.
const WARM_UP: u64 = 16;
/// The floor is at least this many quantisation steps.
const QUANTA: f64 = 3.0;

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
        run_with(samples, GateConfig { half_window: 5, k: 5.0, floor: [5.0; CHANNELS] })
    }

    fn run_with(samples: &[[f64; CHANNELS]], cfg: GateConfig) -> Vec<bool> {
        let mut g = HampelGate::new(cfg);
        let mut out: Vec<bool> = samples.iter().filter_map(|s| g.push(*s)).map(|(_, ok)| ok).collect();
        out.extend(g.flush().into_iter().map(|(_, ok)| ok));
        out
    }

    /// A deterministic stand-in for white noise: the sum of four uniforms
    /// (σ ≈ 0.577 × `scale`), from a xorshift generator.
    fn noise(state: &mut u64, scale: f64) -> f64 {
        (0..4)
            .map(|_| {
                *state ^= *state << 13;
                *state ^= *state >> 7;
                *state ^= *state << 17;
                (*state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .sum::<f64>()
            * scale
    }

    #[test]
    fn noise_far_above_the_configured_floor_is_measured_not_gated() {
        // Configured for 1 nT (floor 8 nT); the sensor has 300 nT.
        let mut state = 0x9e37_79b9_7f4a_7c15;
        let sigma = 300.0;
        let mut s: Vec<[f64; CHANNELS]> = (0..20_000)
            .map(|i| {
                let turn = i as f64 * 2e-3;
                [
                    30_000.0 * turn.cos() + noise(&mut state, sigma / 0.577),
                    30_000.0 * turn.sin() + noise(&mut state, sigma / 0.577),
                    10_000.0 + noise(&mut state, sigma / 0.577),
                    50_000.0,
                ]
            })
            .collect();
        let mut g = HampelGate::new(GateConfig { half_window: 5, k: 6.0, floor: [8.0; CHANNELS] });
        let clean: usize = s.iter().filter_map(|x| g.push(*x)).filter(|(_, ok)| !ok).count()
            + g.flush().iter().filter(|(_, ok)| !ok).count();
        assert!(clean <= 2, "{clean} of 20 000 gated (at most 0.01 %)");
        // Spikes of 20σ are still found, once the noise is known.
        let at: Vec<usize> = (1..=20).map(|k| k * 900).collect();
        for &i in &at {
            s[i][i % 3] += 20.0 * sigma;
        }
        let ok = run_with(&s, GateConfig { half_window: 5, k: 6.0, floor: [8.0; CHANNELS] });
        let rejected: Vec<usize> = (0..s.len()).filter(|&i| !ok[i]).collect();
        assert!(at.iter().all(|i| rejected.contains(i)), "rejected {rejected:?}");
        assert!(rejected.len() <= at.len() + 2, "{rejected:?}");
    }

    #[test]
    fn a_still_digital_sensor_toggling_its_last_bit_is_not_gated() {
        // 92 nT steps (an HMC5883L's), configured for 1 nT: every toggle is
        // 11 floors high, and three steps of the recording.
        let mut state = 7u64;
        let s: Vec<[f64; CHANNELS]> = (0..10_000)
            .map(|_| {
                let bit = |st: &mut u64| if noise(st, 1.0) > 0.35 { 92.0 } else { 0.0 };
                [24_104.0 + bit(&mut state), -33_672.0 + bit(&mut state), -38_900.0 + bit(&mut state), 50_000.0]
            })
            .collect();
        let ok = run_with(&s, GateConfig { half_window: 5, k: 6.0, floor: [8.0; CHANNELS] });
        assert_eq!(ok.iter().filter(|ok| !**ok).count(), 0);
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
