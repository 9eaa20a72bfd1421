//! Gridding time and memory against the survey's size: `cargo bench -p
//! magpipe-grid --features stage --bench grid` grids a synthetic survey of
//! `MAGPIPE_GRID_SAMPLES` samples (default 10⁶; 10⁷ runs on a 24 GiB
//! machine) and prints the time per 10⁶ samples and the peak memory.
//!
//! The survey: lines 2 m apart and 500 m long, a sample every 4 cm (2 m/s
//! at 50 Hz), 1.5 m over dipoles one per 20 m × 20 m (0.5–2.5 m deep, 1–20
//! A·m²; each sample sees those of the nine cells around it); the anomaly and the tensor are the dipoles' with the twin's white
//! noise (0.5 nT, 2.75 nT/m), the lines numbered as flown.

use std::time::Instant;

use magpipe_grid::{GridOptions, Sample, grid};
use magpipe_physics::dipole::{field_nt, jacobian_position};
use magpipe_physics::geodesy::{Geodetic, LocalFrame};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

const SPACING_M: f64 = 2.0;
const LENGTH_M: f64 = 500.0;
const STEP_M: f64 = 0.04;

fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

fn main() {
    let samples: usize = std::env::var("MAGPIPE_GRID_SAMPLES").ok().and_then(|v| v.parse().ok()).unwrap_or(1_000_000);
    let per_line = (LENGTH_M / STEP_M) as usize + 1;
    let lines = samples.div_ceil(per_line);
    let width_m = (lines - 1) as f64 * SPACING_M;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    // A dipole per 20 m cell, centred: row by row from the south.
    let cells = ((LENGTH_M / 20.0).ceil() as usize, (width_m / 20.0).ceil() as usize + 1);
    let dipoles: Vec<Vec<(Vector3<f64>, Vector3<f64>)>> = (0..cells.0)
        .map(|i| {
            (0..cells.1)
                .map(|j| {
                    let depth = rng.random_range(0.5..2.5);
                    let m =
                        Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize() * rng.random_range(1.0..20.0);
                    (Vector3::new(10.0 + 20.0 * i as f64, 5.0 + 20.0 * j as f64, 1.5 + depth), m)
                })
                .collect()
        })
        .collect();
    let frame = LocalFrame::new(Geodetic::from_deg(55.75, 37.62, 150.0));
    let main_ned_nt = Vector3::new(15_000.0, 2_500.0, 48_000.0);
    let b_hat = main_ned_nt.normalize();
    let (noise_t, noise_g) = (Normal::new(0.0, 0.5).unwrap(), Normal::new(0.0, 2.75).unwrap());
    let built = Instant::now();
    let mut survey = Vec::with_capacity(lines * per_line);
    for l in 0..lines {
        let east = l as f64 * SPACING_M;
        for i in 0..per_line {
            let along = i as f64 * STEP_M;
            let north = if l % 2 == 0 { along } else { LENGTH_M - along };
            let at = Vector3::new(north, east, 0.0);
            let (mut b, mut g) = (Vector3::zeros(), nalgebra::Matrix3::zeros());
            // The dipoles of the nine cells around: farther ones leave under 0.05 nT.
            let (ci, cj) = ((north / 20.0) as isize, (east / 20.0) as isize);
            for i in (ci - 1).max(0)..=(ci + 1).min(cells.0 as isize - 1) {
                for j in (cj - 1).max(0)..=(cj + 1).min(cells.1 as isize - 1) {
                    let (p, m) = &dipoles[i as usize][j as usize];
                    b += field_nt(&(at - p), m);
                    g += jacobian_position(&(at - p), m);
                }
            }
            let [lat, lon, _] = frame.geodetic_of(&at).to_deg();
            survey.push(Sample {
                position_ned_m: at,
                lat_deg: lat,
                lon_deg: lon,
                anomaly_nt: b_hat.dot(&b) + noise_t.sample(&mut rng),
                gradient_ned_nt_per_m: [g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]]
                    .map(|v| v + noise_g.sample(&mut rng)),
                main_field_ned_nt: main_ned_nt,
                line: l as u32 + 1,
            });
            if survey.len() == samples {
                break;
            }
        }
    }
    let built_s = built.elapsed().as_secs_f64();
    let started = Instant::now();
    let maps = grid(&survey, &GridOptions::default()).expect("the survey grids");
    let s = started.elapsed().as_secs_f64();
    let r = &maps.report;
    println!("| samples | lines | area, m | points | tiles | cells | grid, s | s per 10⁶ samples | peak memory, MiB |");
    println!("|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {} | {:.0} × {:.0} | {} | {} | {} × {} | {s:.1} | {:.1} | {} |",
        r.samples,
        r.lines,
        LENGTH_M,
        width_m,
        r.points,
        r.tiles,
        maps.placement.columns,
        maps.placement.rows,
        s * 1e6 / r.samples as f64,
        peak_memory_mib().map_or("?".into(), |m| format!("{m:.0}")),
    );
    eprintln!("(survey built in {built_s:.1} s; sources {:.2} m deep, damping {:e})", r.source_depth_m, r.damping);
}
