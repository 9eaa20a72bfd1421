//! The survey's navigation as a GNSS/INS records it: the platform's true
//! pose at the navigation's own rate, with white noise, on WGS84 around the
//! lab frame's zero. Its reference point and axes are where the instrument
//! file's `[navigation]` says, so georeferencing with that file is exact
//! but for the noise.

use magpipe_physics::geodesy::{Geodetic, LocalFrame};
use magpipe_physics::rotation;
use magpipe_schemas::{NavFrame, Phase, TruthFrame};
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::Twin;
use crate::scenario::NavigationSim;

/// Makes navigation rows from the twin's truth frames, in order.
#[derive(Debug, Clone)]
pub struct NavigationSimulator {
    spec: NavigationSim,
    frame: LocalFrame,
    /// One row per this many frames.
    every: u64,
    /// The array's axes into the navigation's: the inverse boresight.
    array_to_nav: Rotation3<f64>,
    /// The base sensor's calibrated axes (the array's) into the platform's.
    r_platform_array: Rotation3<f64>,
    /// The true array centre, platform frame, m.
    centre_m: Vector3<f64>,
    lever_m: Vector3<f64>,
    rng: ChaCha8Rng,
    next_seq: u64,
    /// The session's last frame: the navigation spans the whole survey.
    last_seq: u64,
}

impl NavigationSimulator {
    /// `None` when the scenario's survey has no `[survey.navigation]`.
    pub fn new(twin: &Twin) -> Option<Self> {
        let sc = &twin.loaded.scenario;
        let spec = sc.survey.as_ref()?.navigation.clone()?;
        let [lat, lon, h] = spec.origin_deg.unwrap_or([
            sc.earth.latitude_deg.unwrap_or(0.0),
            sc.earth.longitude_deg.unwrap_or(0.0),
            0.0,
        ]);
        let inst = &twin.loaded.instrument;
        let nav = &inst.navigation;
        let mut rng = ChaCha8Rng::seed_from_u64(sc.seed);
        rng.set_stream(3);
        Some(Self {
            every: (sc.rate_hz / spec.rate_hz).round().max(1.0) as u64,
            frame: LocalFrame::new(Geodetic::from_deg(lat, lon, h)),
            array_to_nav: rotation::exact(&Vector3::from(nav.boresight_deg).map(f64::to_radians)).inverse(),
            r_platform_array: twin.sensors[inst.base_index()].r_platform_cal,
            centre_m: twin.sensors.iter().map(|s| s.position_m).sum::<Vector3<f64>>() / twin.sensors.len() as f64,
            lever_m: Vector3::from(nav.lever_m),
            spec,
            rng,
            next_seq: 0,
            last_seq: twin.frame_count().saturating_sub(1),
        })
    }

    /// The navigation's origin on WGS84.
    pub fn origin(&self) -> Geodetic {
        self.frame.origin
    }

    /// The rows that fall among `truth` (survey frames only).
    pub fn rows(&mut self, truth: &[TruthFrame]) -> Vec<NavFrame> {
        let mut out = Vec::new();
        let (every, last) = (self.every, self.last_seq);
        for t in truth.iter().filter(|t| t.phase == Phase::Survey as u8 && (t.seq % every == 0 || t.seq == last)) {
            let [h, p, r] = t.attitude_deg.map(f64::to_radians);
            let r_lab = rotation::from_heading_pitch_roll(h, p, r);
            let r_nav = r_lab * self.r_platform_array * self.array_to_nav;
            let centre = Vector3::from(t.position_ned_m) + r_lab * self.centre_m;
            let sigma_m = self.spec.position_noise_m;
            let sigma_rad = self.spec.attitude_noise_deg.to_radians();
            let noise_m = Vector3::from_fn(|_, _| sigma_m * self.rng.sample::<f64, _>(StandardNormal));
            let noise_rad = Vector3::from_fn(|_, _| sigma_rad * self.rng.sample::<f64, _>(StandardNormal));
            let point = centre - r_nav * self.lever_m + noise_m;
            let g = self.frame.geodetic_of(&point);
            let (hn, pn, rn) = rotation::heading_pitch_roll(&(rotation::exact(&noise_rad) * r_nav));
            out.push(NavFrame {
                seq: self.next_seq,
                t_s: t.t_s,
                geodetic: g.to_deg(),
                attitude_deg: [rn.to_degrees(), pn.to_degrees(), hn.to_degrees()],
                ..NavFrame::default()
            });
            self.next_seq += 1;
        }
        out
    }
}
