//! Georeferencing throughput, in process, one core:
//! `cargo bench -p magpipe-georeference --bench georeference`.
//! 10⁶ corrected frames at 100 Hz along a swaying, turning track, joined
//! with a 10 Hz and a 50 Hz GNSS/INS on WGS84 (slerp attitude, linear
//! position; each navigation row costs its own trigonometry), turned
//! into north-east-down, placed on WGS84 and given the main field — in
//! batches of 256 with their navigation rows, as the `georeference` stage
//! receives them — against a plain copy of the same frames, best of 7
//! passes each, in one run.

use std::hint::black_box;
use std::time::Instant;

use magpipe_georeference::geodesy::{Geodetic, LocalFrame};
use magpipe_georeference::{Georeferencer, Join, MainField, Mounting, NavTrack};
use magpipe_physics::rotation;
use magpipe_schemas::{CorrectedFrame, GeoFrame, NavFrame};
use nalgebra::Vector3;

const FRAMES: usize = 1_000_000;
const BATCH: usize = 256;

fn best_of(mut f: impl FnMut()) -> f64 {
    (0..7)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let origin = Geodetic::from_deg(55.75, 37.62, 150.0);
    let frame = LocalFrame::new(origin);
    let frames: Vec<CorrectedFrame> = (0..FRAMES as u64)
        .map(|i| {
            let x = i as f64;
            CorrectedFrame {
                seq: i,
                t_s: x * 0.01,
                b_nt: std::array::from_fn(|k| [17_000.0 + k as f64, 2_300.0 + (x * 1e-3).sin(), 48_000.0]),
                centre_nt: [17_000.0, 2_300.0 + (x * 1e-3).sin(), 48_000.0],
                gradient_nt_per_m: [1.0, 2.0, 3.0, 4.0, (x * 1e-2).cos()],
                nss_nt_per_m: 3.0,
                ..Default::default()
            }
        })
        .collect();
    let nav_at = |rate_hz: f64| -> Vec<NavFrame> {
        let n = (FRAMES as f64 * 0.01 * rate_hz) as u64;
        (0..=n)
            .map(|i| {
                let t_s = i as f64 / rate_hz;
                let p = Vector3::new(2.0 * t_s, 30.0 * (t_s / 60.0).sin(), -1.5);
                let g = frame.geodetic_of(&p);
                NavFrame {
                    seq: i,
                    t_s,
                    geodetic: g.to_deg(),
                    attitude_deg: [2.0 * (t_s * 1.6).sin(), (t_s * 1.0).cos(), (t_s / 30.0).to_degrees() % 360.0],
                    ..NavFrame::default()
                }
            })
            .collect()
    };
    let geo = Georeferencer {
        mounting: Mounting::new(rotation::exact(&Vector3::new(0.005, -0.003, 0.02)), Vector3::new(0.6, 0.0, 0.4)),
        main_field: Some(MainField::new(&frame, "2026-06-01").expect("WMM")),
    };
    let mut out: Vec<GeoFrame> = Vec::with_capacity(2 * BATCH);
    let mut join_with = |nav: &[NavFrame]| {
        best_of(|| {
            let mut join = Join::new(geo, NavTrack::empty(Some(origin)));
            let mut k = 0;
            for chunk in frames.chunks(BATCH) {
                // The navigation rows up to just past this batch's last time.
                let end = chunk[chunk.len() - 1].t_s;
                let from = k;
                while k < nav.len() && nav[k].t_s <= end + 0.1 {
                    k += 1;
                }
                out.clear();
                join.push_nav(black_box(&nav[from..k]), &mut out).expect("in order");
                join.push_frames(black_box(chunk), &mut out);
                black_box(&out);
            }
            out.clear();
            join.finish(&mut out).expect("overlap");
            black_box(&out);
        })
    };
    let gnss = join_with(&nav_at(10.0));
    let ins = join_with(&nav_at(50.0));
    let mut copy = vec![CorrectedFrame::default(); BATCH];
    let copied = best_of(|| {
        for chunk in frames.chunks(BATCH) {
            copy[..chunk.len()].copy_from_slice(black_box(chunk));
            black_box(&copy);
        }
    });
    let rate = |secs: f64| FRAMES as f64 / secs / 1e6;
    println!("{FRAMES} corrected frames at 100 Hz, in batches of {BATCH} (join, NED, WGS84, main field):");
    println!("  navigation at 10 Hz          {:7.2} M frames/s", rate(gnss));
    println!("  navigation at 50 Hz          {:7.2} M frames/s", rate(ins));
    println!("  memcpy of the same frames    {:7.2} M frames/s", rate(copied));
}
