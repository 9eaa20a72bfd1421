//! The maps of the twin's grid survey against the field of its sources,
//! computed here from the scenario file (dipoles and a line current, the
//! total-field anomaly on the twin's main field), at every node between the
//! first and the last line: on 2 m lines and on the same area flown at 4 m.
//!
//! The bar is the acceptance of the maps' issue: a plain spline of the same
//! samples (verde's `Spline`, measured outside on this survey) leaves
//! 0.555 nT RMS on 2 m lines and 3.145 nT on 4 m lines; the maps must reach
//! 0.7× and 0.5× of that. The asserted values sit 20 % above what is
//! measured here (figures in the failure message and with `--nocapture`).
//!
//! The error is taken about its mean: the anomaly's level rests on the
//! main-field model (here the georeference puts the origin 150 m up where
//! the twin's field is at the ground, 3.6 nT apart), which no map can know;
//! the mean is printed.

use std::path::Path;

use magpipe_correction::{Correction, Level};
use magpipe_georeference::{Georeferencer, MainField, Mounting, NavTrack, geodesy::LocalFrame};
use magpipe_grid::{GridOptions, Maps, Sample, utm::Zone};
use magpipe_twin::navigation::NavigationSimulator;
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;

const SPLINE_2M_NT: f64 = 0.555;
const SPLINE_4M_NT: f64 = 3.145;
/// What the maps leave, measured here and published in docs/method.md §10
/// (tests/integration/docs.rs checks the text).
const MAP_2M_NT: f64 = 0.215;
const MAP_4M_NT: f64 = 1.19;

fn repo(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(path)
}

/// The survey of `examples/scenarios/survey-grid.toml` (its lines `spacing`
/// apart over the same width), corrected with the true calibration and
/// georeferenced in process.
fn survey(spacing_m: f64) -> (Twin, Vec<Sample>, LocalFrame) {
    let (twin, mut geo, frame) = geo_stream(spacing_m);
    // Numbered as the georeference stage numbers them.
    assert!(magpipe_grid::lines::number(&mut geo));
    let samples = geo.iter().filter_map(Sample::from_geo).collect();
    (twin, samples, frame)
}

/// The survey's geo frames (see [`survey`]).
fn geo_stream(spacing_m: f64) -> (Twin, Vec<magpipe_schemas::GeoFrame>, LocalFrame) {
    let mut l = Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let s = l.scenario.survey.as_mut().unwrap();
    let width = (s.lines - 1) as f64 * s.line_spacing_m;
    s.lines = (width / spacing_m).round() as usize + 1;
    s.line_spacing_m = spacing_m;
    let twin = Twin::new(l).unwrap();
    let (raw, truth) = twin.generate_all();
    let inst = &twin.loaded.instrument;
    let correction = Correction::new(&twin.truth_calibration(), inst, Level::Full).unwrap();
    let mut sim = NavigationSimulator::new(&twin).unwrap();
    let origin = sim.origin();
    let track = NavTrack::new(&sim.rows(&truth), Some(origin)).unwrap();
    let frame = LocalFrame::new(origin);
    let geo = Georeferencer {
        mounting: Mounting::from_spec(&inst.navigation),
        main_field: Some(MainField::new(&frame, "2026-06-01").unwrap()),
    };
    let mut hint = 0;
    let frames = raw.iter().filter_map(|f| geo.on_track(&track, &correction.apply(f), &mut hint)).collect();
    (twin, frames, frame)
}

/// The sources' field at `r` (NED from the survey's origin, m), nT:
/// dipoles `100 (3(m·r̂)r̂ − m)/ρ³` (µ0/4π = 100 nT·m/A) and straight
/// currents `200 I (l̂ × ρ)/ρ²` (µ0/2π = 200 nT·m/A).
fn sources_field(twin: &Twin, r: &Vector3<f64>) -> Vector3<f64> {
    let survey = twin.loaded.scenario.survey.as_ref().unwrap();
    let mut b = Vector3::zeros();
    for t in &survey.targets {
        let (d, i) = (t.declination_deg.to_radians(), t.inclination_deg.to_radians());
        let m = t.moment_am2 * Vector3::new(i.cos() * d.cos(), i.cos() * d.sin(), i.sin());
        let x = r - Vector3::from(t.position_ned_m);
        let rho = x.norm();
        let u = x / rho;
        b += 100.0 * (3.0 * m.dot(&u) * u - m) / rho.powi(3);
    }
    // The scenario's pipe: one straight piece half a kilometre each way,
    // a current and no magnetisation — an infinite line here to 1e-6.
    for p in &survey.pipes {
        assert!(p.points_ned_m.len() == 2 && p.moment_per_length_am == [0.0; 3], "a straight current");
        let (a, e) = (Vector3::from(p.points_ned_m[0]), Vector3::from(p.points_ned_m[1]));
        let l = (e - a).normalize();
        let x = r - a;
        let perp = x - l * l.dot(&x);
        b += 200.0 * p.current_a * l.cross(&perp) / perp.norm_squared();
    }
    b
}

/// Latitude and longitude of a grid point, by Newton's method on the projection.
fn unproject(zone: &Zone, e: f64, n: f64, guess: [f64; 2]) -> [f64; 2] {
    let mut p = guess;
    for _ in 0..10 {
        let f = zone.project(p[0], p[1]);
        let h = 1e-6;
        let fa = zone.project(p[0] + h, p[1]);
        let fb = zone.project(p[0], p[1] + h);
        let j = nalgebra::Matrix2::new((fa[0] - f[0]) / h, (fb[0] - f[0]) / h, (fa[1] - f[1]) / h, (fb[1] - f[1]) / h);
        let step = j.try_inverse().unwrap() * nalgebra::Vector2::new(e - f[0], n - f[1]);
        p = [p[0] + step.x, p[1] + step.y];
    }
    p
}

struct Score {
    /// About the map's mean error, `level_nt`.
    rms_nt: f64,
    level_nt: f64,
    truth_rms_nt: f64,
    nodes: usize,
    unmapped: usize,
}

/// The anomaly map against the truth at every node between the first and
/// the last line, along the lines' length.
fn score(twin: &Twin, maps: &Maps, frame: &LocalFrame) -> Score {
    let s = twin.loaded.scenario.survey.as_ref().unwrap();
    let [n0, e0, _] = s.origin_ned_m;
    let (east, north) = ([e0, e0 + (s.lines - 1) as f64 * s.line_spacing_m], [n0, n0 + s.line_length_m]);
    let main = twin.earth.b0_ned_nt;
    let at = &maps.placement;
    let down = maps.report.map_down_m;
    let o = frame.origin.to_deg();
    let (mut errors, mut truth_sum, mut nodes, mut unmapped) = (Vec::new(), 0.0, 0, 0);
    for row in 0..at.rows {
        for column in 0..at.columns {
            let [e, n] = at.centre_m(row, column);
            let [lat, lon] = unproject(&at.zone, e, n, [o[0], o[1]]);
            let local = frame.ned_of(&magpipe_georeference::geodesy::Geodetic::from_deg(lat, lon, o[2]));
            if local.x < north[0] || local.x > north[1] || local.y < east[0] || local.y > east[1] {
                continue;
            }
            let r = Vector3::new(local.x, local.y, down);
            let truth = (main + sources_field(twin, &r)).norm() - main.norm();
            let v = maps.values[0][row * at.columns + column];
            nodes += 1;
            if !v.is_finite() {
                unmapped += 1;
                continue;
            }
            errors.push(v - truth);
            truth_sum += truth * truth;
        }
    }
    let mapped = errors.len().max(1) as f64;
    let level_nt = errors.iter().sum::<f64>() / mapped;
    let rms_nt = (errors.iter().map(|e| (e - level_nt).powi(2)).sum::<f64>() / mapped).sqrt();
    Score { rms_nt, level_nt, truth_rms_nt: (truth_sum / mapped).sqrt(), nodes, unmapped }
}

fn check(spacing_m: f64, spline_nt: f64, acceptance: f64, measured_nt: f64) {
    let (twin, samples, frame) = survey(spacing_m);
    let maps = magpipe_grid::grid(&samples, &GridOptions::default()).unwrap();
    let s = score(&twin, &maps, &frame);
    let r = &maps.report;
    let line = format!(
        "{spacing_m} m lines: anomaly RMS error {:.3} nT (level {:+.2} nT) over {} nodes ({} unmapped; truth RMS {:.1} nT) = {:.2}× the spline's {spline_nt} nT; \
         {} lines {:.2} m apart, {} points, {} tiles, σ per sample {:.2} nT / {:.2} nT/m, sources {:.2} m deep, damping {:e}",
        s.rms_nt,
        s.level_nt,
        s.nodes,
        s.unmapped,
        s.truth_rms_nt,
        s.rms_nt / spline_nt,
        r.lines,
        r.line_spacing_m,
        r.points,
        r.tiles,
        r.sigma_anomaly_nt,
        r.sigma_gradient_nt_per_m[0],
        r.source_depth_m,
        r.damping,
    );
    eprintln!("{line}");
    assert_eq!(s.unmapped, 0, "every node between the lines is mapped: {line}");
    assert!((r.line_spacing_m - spacing_m).abs() < 0.05 * spacing_m, "{line}");
    assert!(s.rms_nt < acceptance * spline_nt, "at most {acceptance}× the spline: {line}");
    assert!(s.rms_nt < 1.2 * measured_nt, "measured {measured_nt} nT: {line}");
}

#[test]
fn on_2_m_lines_the_anomaly_map_is_within_0_7_of_a_spline() {
    check(2.0, SPLINE_2M_NT, 0.7, MAP_2M_NT);
}

#[test]
fn on_4_m_lines_the_tensor_carries_the_map_between_them() {
    check(4.0, SPLINE_4M_NT, 0.5, MAP_4M_NT);
}

/// The GeoTIFFs as GDAL reads them (rasterio): float32, the survey's UTM
/// zone, nodata set; every track sample's lat/lon, projected by PROJ and
/// located through the file's own transform, lands in the pixel the map
/// was made for, whose value is the sources' anomaly at its centre (plus
/// the map's level): 0.29 nT RMS, 2.4 nT at worst (a line's end).
#[test]
fn the_geotiffs_read_back_in_rasterio_where_the_track_is() {
    let (twin, samples, frame) = survey(2.0);
    let maps = magpipe_grid::grid(&samples, &GridOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let files = maps.write(dir.path()).unwrap();
    assert_eq!(files.len(), magpipe_grid::QUANTITIES.len());
    let main = twin.earth.b0_ned_nt;
    let at = &maps.placement;
    let o = frame.origin.to_deg();
    let mut csv = String::from("lat_deg,lon_deg,row,column,edge_m,truth_nt\n");
    for s in samples.iter().step_by(97) {
        // The pixel the sample is in, and the truth at its centre.
        let [e, n] = at.zone.project(s.lat_deg, s.lon_deg);
        let (x, y) = ((e - at.west_m) / at.cell_m, (at.north_m - n) / at.cell_m);
        let (row, column) = (y.floor() as usize, x.floor() as usize);
        let edge_m =
            at.cell_m * [x.fract(), 1.0 - x.fract(), y.fract(), 1.0 - y.fract()].into_iter().fold(1.0, f64::min);
        let [ce, cn] = at.centre_m(row, column);
        let [lat, lon] = unproject(&at.zone, ce, cn, [o[0], o[1]]);
        let local = frame.ned_of(&magpipe_georeference::geodesy::Geodetic::from_deg(lat, lon, o[2]));
        let r = Vector3::new(local.x, local.y, maps.report.map_down_m);
        let truth = (main + sources_field(&twin, &r)).norm() - main.norm();
        csv += &format!("{:.10},{:.10},{row},{column},{edge_m:.4},{truth:.6}\n", s.lat_deg, s.lon_deg);
    }
    let track = dir.path().join("track.csv");
    std::fs::write(&track, csv).unwrap();
    let script = r#"
import csv, sys, glob, os
import numpy as np
import rasterio
from rasterio.warp import transform
d, epsg = sys.argv[1], int(sys.argv[2])
names = sorted(os.path.basename(p) for p in glob.glob(os.path.join(d, '*.tif')))
assert len(names) == 7, names
for p in names:
    with rasterio.open(os.path.join(d, p)) as f:
        assert f.crs.to_epsg() == epsg, (p, f.crs)
        assert f.dtypes[0] == 'float32' and f.nodata == -99999.0, (p, f.dtypes, f.nodata)
        a = f.read(1, masked=True)
        assert a.count() > 0.5 * a.size, (p, a.count(), a.size)
with rasterio.open(os.path.join(d, 'anomaly_total_nt.tif')) as f:
    a = f.read(1, masked=True)
    rows = list(csv.DictReader(open(sys.argv[3])))
    xs, ys = transform('EPSG:4326', f.crs, [float(r['lon_deg']) for r in rows], [float(r['lat_deg']) for r in rows])
    errs, placed = [], 0
    for (x, y, r) in zip(xs, ys, rows):
        i, j = f.index(x, y)
        # PROJ and the file's transform put the sample in the pixel the
        # map was made for (but within a millimetre of its edge).
        if float(r['edge_m']) > 1e-3:
            assert (i, j) == (int(r['row']), int(r['column'])), ((i, j), r)
            placed += 1
        assert not a.mask[i, j], ('a track sample on nodata', x, y)
        errs.append(float(a[i, j]) - float(r['truth_nt']))
    errs = np.array(errs)
    level = np.median(errs)
    dev = np.abs(errs - level)
    print(f'{len(errs)} track samples ({placed} checked pixel by pixel): map - truth {level:+.2f} nT (level), '
          f'RMS about it {np.sqrt(np.mean((errs - level) ** 2)):.3f} nT, worst {dev.max():.2f} nT')
    # Measured: RMS 0.291 nT, worst 2.37 nT (at a line's end).
    assert placed > 0.9 * len(errs), placed
    assert np.sqrt(np.mean((errs - level) ** 2)) < 0.35 and dev.max() < 3.0, dev.max()
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir.path())
        .arg(maps.placement.zone.epsg().to_string())
        .arg(&track)
        .output()
        .expect("python3 (with rasterio: pip install rasterio)");
    let text = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    eprintln!("{text}");
    assert!(out.status.success(), "rasterio: {text}");
}

/// The line data as the independent readers read it: the GDF2 package in
/// `aseg_gdf2` (every record, its channels' units from the `.dfn`, values to
/// the written precision), the CSV in pandas; the lines are the survey's
/// 13, in the order flown, with the turns as line 0 and left out of XYZ.
#[test]
fn the_line_data_reads_back_in_aseg_gdf2_and_pandas_record_for_record() {
    use magpipe_grid::export::{Format, export};
    let (_twin, mut geo, _frame) = geo_stream(2.0);
    magpipe_grid::lines::number(&mut geo);
    let dir = tempfile::tempdir().unwrap();
    for f in [Format::Gdf2, Format::Xyz, Format::Csv] {
        export(&geo, f, dir.path(), "geo").unwrap();
    }
    let mut truth = String::from("seq,line,anomaly,gnn,lat\n");
    for g in &geo {
        truth += &format!(
            "{},{},{:.6},{:.6},{:.10}\n",
            g.seq, g.line, g.anomaly_total_nt, g.gradient_ned_nt_per_m[0], g.geodetic[0]
        );
    }
    std::fs::write(dir.path().join("truth.csv"), truth).unwrap();
    let script = r#"
import sys, os, warnings
warnings.simplefilter('ignore')
import numpy as np, pandas as pd
import aseg_gdf2
d = sys.argv[1]
t = pd.read_csv(os.path.join(d, 'truth.csv'))
g = aseg_gdf2.read(os.path.join(d, 'geo.dfn'))
df = g.df()
assert len(df) == len(t), (len(df), len(t))
assert list(df.columns[:3]) == ['LINE', 'FIDUCIAL', 'TIME'], list(df.columns)
units = {f['name']: f['unit'] for f in g.record_types['']['fields']}
assert units['ANOMALY'] == 'nT' and units['GNN'] == 'nT/m' and units['EASTING'] == 'm', units
assert (df.FIDUCIAL.values == t.seq.values).all()
assert (df.LINE.values == t.line.values).all()
assert np.abs(df.ANOMALY.values - t.anomaly.values).max() <= 0.0005 + 1e-9
assert np.abs(df.GNN.values - t.gnn.values).max() <= 0.0005 + 1e-9
assert np.abs(df.LATITUDE.values - t.lat.values).max() <= 5e-10 + 1e-12
lines = sorted(set(df.LINE) - {0})
assert lines == list(range(1, 14)), lines
assert (np.diff(df.LINE[df.LINE > 0].values) >= 0).all(), 'lines in the order flown'
c = pd.read_csv(os.path.join(d, 'geo.csv'))
assert len(c) == len(t) and (c.fiducial.values == t.seq.values).all()
assert np.abs(c.anomaly_total_nt.values - t.anomaly.values).max() <= 0.0005 + 1e-9
xyz = open(os.path.join(d, 'geo.xyz')).read().splitlines()
heads = [l for l in xyz if l.startswith('Line ')]
records = [l for l in xyz if l and not l.startswith(('/', 'Line '))]
assert heads == [f'Line {k}' for k in range(1, 14)], heads
assert len(records) == int((t.line > 0).sum()), (len(records), int((t.line > 0).sum()))
print(f'{len(df)} records, {len(lines)} lines, {int((t.line == 0).sum())} in turns')
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir.path())
        .output()
        .expect("python3 (with aseg-gdf2 and pandas: pip install aseg-gdf2 pandas)");
    let text = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    eprintln!("{text}");
    assert!(out.status.success(), "aseg_gdf2: {text}");
}
