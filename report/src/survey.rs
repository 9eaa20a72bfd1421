//! The survey part of a report: from the `corrected` and `targets` streams
//! and the calibrations the correction applied; in the world frame (a map,
//! the targets on it) when the run has a `geo` stream.

use std::path::Path;

use magpipe_schemas::frame::flags;
use magpipe_schemas::io::parquet::schema_name;
use magpipe_schemas::{CorrectedFrame, GeoFrame, GeoLineFrame, GeoTargetFrame, Record, TargetFrame, target_quality};

use crate::html::{Page, text};
use crate::map::{self, MapAxes, Overlay, Raster};
use crate::plot::{self, Axes, PALETTE, Range, Series};
use crate::{ReportError, read_stream};

const MAX_POINTS: usize = 2000;

/// The schema of a recorded stream's first part, if it has one.
fn stream_schema(dir: &Path) -> Option<String> {
    let mut parts: Vec<_> = std::fs::read_dir(dir).ok()?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    parts.sort();
    parts.iter().find(|p| p.extension().is_some_and(|x| x == "parquet")).and_then(|p| schema_name(p).ok())
}

pub fn section(page: &mut Page, run: &Path) -> Result<(), ReportError> {
    page.heading(2, "Survey");
    let corrected: Vec<CorrectedFrame> =
        if run.join("corrected").is_dir() { read_stream(&run.join("corrected"))? } else { Vec::new() };
    let world = stream_schema(&run.join("targets")).as_deref() == Some(GeoTargetFrame::SCHEMA_NAME);
    let (targets, world_targets): (Vec<TargetFrame>, Vec<GeoTargetFrame>) = match (run.join("targets").is_dir(), world)
    {
        (false, _) => (Vec::new(), Vec::new()),
        (true, false) => (read_stream(&run.join("targets"))?, Vec::new()),
        (true, true) => (Vec::new(), read_stream(&run.join("targets"))?),
    };
    let applied = calibrations(run)?;
    let invalid = corrected.iter().filter(|f| f.flags & flags::TENSOR_INVALID != 0).count();
    let problems = problems(run)?;
    let lines: Vec<GeoLineFrame> =
        if run.join("lines").is_dir() { read_stream(&run.join("lines"))? } else { Vec::new() };
    let points = world_targets.iter().filter(|t| t.quality & target_quality::NOT_A_DIPOLE == 0).count();
    let sources = lines.iter().map(|l| l.source).collect::<std::collections::BTreeSet<_>>().len();
    let located = if world {
        format!(
            "{points} point targets, {sources} line sources in {} segments, {} other sources",
            lines.len(),
            world_targets.len() - points
        )
    } else {
        format!("{} targets located", targets.len())
    };
    let counts = format!(
        "{} frames corrected{}; {} of them without a valid tensor; {located}",
        corrected.len(),
        if applied.is_empty() { String::new() } else { format!(" with {}", applied.join(", then ")) },
        invalid,
    );
    if problems.is_empty() {
        page.verdict(true, &format!("Survey complete: every frame arrived once. {counts}."));
    } else {
        page.verdict(false, &format!("Survey INCOMPLETE: {}. {counts}.", problems.join("; ")));
    }
    if run.join("geo").is_dir() {
        let geo: Vec<GeoFrame> = read_stream(&run.join("geo"))?;
        return world_section(page, run, &geo, &world_targets, &lines);
    }
    if !corrected.is_empty() {
        let frames = plot::thin(&corrected, MAX_POINTS);
        let series = |f: &dyn Fn(&CorrectedFrame) -> f64| frames.iter().map(|c| (c.t_s, f(c))).collect::<Vec<_>>();
        let mean = |i: usize| {
            let v: Vec<f64> = corrected.iter().map(|c| c.centre_nt[i]).filter(|v| v.is_finite()).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let (mx, my, mz) = (mean(0), mean(1), mean(2));
        page.note(
            "No navigation in this run: the track is shown along time, in the platform frame (x forward, y right, z down).",
        );
        page.figures(vec![
            nss_figure(series(&|c| c.nss_nt_per_m))?,
            plot::xy(
                &Axes { title: "Field at the array centre, minus its mean", x: "t, s", y: "nT" },
                &[
                    Series::line(format!("x − {mx:.0}"), PALETTE[0], series(&|c| c.centre_nt[0] - mx)),
                    Series::line(format!("y − {my:.0}"), PALETTE[1], series(&|c| c.centre_nt[1] - my)),
                    Series::line(format!("z − {mz:.0}"), PALETTE[2], series(&|c| c.centre_nt[2] - mz)),
                ],
                Range::Data,
                Range::Data,
            )?,
            tensor_figure("Gradient tensor", &["xx", "xy", "xz", "yy", "yz"], |i| series(&|c| c.gradient_nt_per_m[i]))?,
        ]);
    }
    if targets.is_empty() {
        page.paragraph("No target was located.");
        return Ok(());
    }
    page.heading(3, "Targets");
    let marks: Vec<_> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            (t.position_m[0], t.position_m[1], t.position_sigma_m[0], t.position_sigma_m[1], format!(" {}", i + 1))
        })
        .collect();
    page.figures(vec![plot::ellipses(
        &Axes { title: "Targets from the array centre at their pass (1σ and 2σ)", x: "x, m", y: "y, m" },
        &marks,
    )?]);
    let pm = |v: f64, s: f64| format!("{v:+.2} ± {s:.2}");
    let rows: Vec<_> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let m = t.moment_am2;
            vec![
                text((i + 1).to_string()),
                text(format!("{:.2}", t.t_s)),
                text(t.seq.to_string()),
                text(pm(t.position_m[0], t.position_sigma_m[0])),
                text(pm(t.position_m[1], t.position_sigma_m[1])),
                text(pm(t.position_m[2], t.position_sigma_m[2])),
                text(format!("{:.2}", (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt())),
                text(format!("{:.1}", t.nss_peak_nt_per_m)),
                text(format!("{} of {}", t.frames_used, t.frames)),
            ]
        })
        .collect();
    page.table(&["target", "t, s", "seq", "x, m", "y, m", "z, m", "|m|, A·m²", "peak NSS, nT/m", "frames used"], &rows);
    Ok(())
}

/// The normalised source strength along time.
fn nss_figure(points: Vec<(f64, f64)>) -> Result<String, ReportError> {
    plot::xy(
        &Axes { title: "Normalised source strength along the track", x: "t, s", y: "NSS, nT/m" },
        &[Series::line("NSS", PALETTE[3], points)],
        Range::Data,
        Range::Data,
    )
}

/// The tensor's five components along time, `points(i)` of component `names[i]`.
fn tensor_figure(
    title: &str,
    names: &[&str; 5],
    points: impl Fn(usize) -> Vec<(f64, f64)>,
) -> Result<String, ReportError> {
    let series: Vec<Series> =
        names.iter().enumerate().map(|(i, n)| Series::line(format!("G{n}"), PALETTE[i], points(i))).collect();
    plot::xy(&Axes { title, x: "t, s", y: "nT/m" }, &series, Range::Data, Range::Data)
}

/// The survey on the map: the track, the field and tensor along it in
/// north-east-down, the targets where they are.
fn world_section(
    page: &mut Page,
    run: &Path,
    geo: &[GeoFrame],
    targets: &[GeoTargetFrame],
    lines: &[GeoLineFrame],
) -> Result<(), ReportError> {
    let placed: Vec<GeoFrame> = geo.iter().filter(|g| g.flags & flags::NAV_MISSING == 0).copied().collect::<Vec<_>>();
    let frames = plot::thin(&placed, MAX_POINTS);
    let series = |f: &dyn Fn(&GeoFrame) -> f64| frames.iter().map(|g| (g.t_s, f(g))).collect::<Vec<_>>();
    let missing = geo.len() - placed.len();
    page.note(&format!(
        "Positions from the navigation, east and north of the survey origin; vectors and tensor in north-east-down.{}",
        if missing > 0 { format!(" {missing} frames had no navigation and are not drawn.") } else { String::new() }
    ));
    let is_point = |t: &&GeoTargetFrame| t.quality & target_quality::NOT_A_DIPOLE == 0;
    maps(page, run, &frames, targets, lines)?;
    let mut map = vec![Series::line(
        "track",
        PALETTE[2],
        frames.iter().map(|g| (g.position_ned_m[1], g.position_ned_m[0])).collect(),
    )];
    map.push(Series::dots(
        "point targets",
        PALETTE[0],
        targets.iter().filter(is_point).map(|t| (t.position_ned_m[1], t.position_ned_m[0])).collect(),
    ));
    map.push(Series::dots(
        "not dipoles",
        PALETTE[3],
        targets.iter().filter(|t| !is_point(t)).map(|t| (t.position_ned_m[1], t.position_ned_m[0])).collect(),
    ));
    for (i, l) in lines.iter().enumerate() {
        let ends = vec![(l.a_ned_m[1], l.a_ned_m[0]), (l.b_ned_m[1], l.b_ned_m[0])];
        map.push(Series::line(if i == 0 { "lines (pipes, cables)" } else { "" }, PALETTE[4], ends));
    }
    page.figures(vec![
        plot::xy(&Axes { title: "Track and targets", x: "east, m", y: "north, m" }, &map, Range::Data, Range::Data)?,
        nss_figure(series(&|g| g.nss_nt_per_m))?,
        plot::xy(
            &Axes { title: "Total-field anomaly |B| − |B main| (World Magnetic Model)", x: "t, s", y: "nT" },
            &[Series::line("anomaly", PALETTE[1], series(&|g| g.anomaly_total_nt))],
            Range::Data,
            Range::Data,
        )?,
        tensor_figure("Gradient tensor, north-east-down", &["nn", "ne", "nd", "ee", "ed"], |i| {
            series(&|g| g.gradient_ned_nt_per_m[i])
        })?,
    ]);
    line_table(page, lines);
    if targets.is_empty() {
        page.paragraph("No point target was located.");
        return Ok(());
    }
    page.heading(3, "Targets");
    // On the map the point targets' σ are centimetres: their own figure.
    let sigma = |axis: usize| -> Vec<(f64, f64)> {
        targets.iter().filter(is_point).map(|t| (t.seq as f64, 100.0 * t.position_sigma_m[axis])).collect()
    };
    if targets.iter().any(|t| is_point(&t)) {
        page.figures(vec![plot::xy(
            &Axes { title: "Point targets: position σ", x: "target", y: "σ, cm" },
            &[
                Series::dots("north", PALETTE[0], sigma(0)),
                Series::dots("east", PALETTE[1], sigma(1)),
                Series::dots("down", PALETTE[2], sigma(2)),
            ],
            Range::Data,
            Range::Fixed(
                0.0,
                100.0 * targets.iter().filter(is_point).flat_map(|t| t.position_sigma_m).fold(0.0, f64::max) * 1.2,
            ),
        )?]);
    }
    let pm = |v: f64, s: f64| format!("{v:+.2} ± {s:.2}");
    let rows: Vec<_> = targets
        .iter()
        .map(|t| {
            let m = t.moment_ned_am2;
            vec![
                text(t.seq.to_string()),
                text(if is_point(&t) { "dipole".to_string() } else { "not a dipole".to_string() }),
                text(format!("{:.7}, {:.7}", t.geodetic[0], t.geodetic[1])),
                text(pm(t.position_ned_m[0], t.position_sigma_m[0])),
                text(pm(t.position_ned_m[1], t.position_sigma_m[1])),
                text(pm(t.position_ned_m[2], t.position_sigma_m[2])),
                text(format!("{:.2}", (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt())),
                text(t.passes.to_string()),
                text(format!("{:.2}", t.misfit_rel)),
                text(format!("{:.2}", t.middle_eigenvalue_ratio)),
            ]
        })
        .collect();
    page.table(
        &["target", "kind", "lat, lon, deg", "north, m", "east, m", "down, m", "|m|, A·m²", "passes", "misfit", "λ₂/λ"],
        &rows,
    );
    Ok(())
}

/// The line sources, one row per segment: where, how deep, which way, and
/// the current or the magnetisation, with σ.
fn line_table(page: &mut Page, lines: &[GeoLineFrame]) {
    if lines.is_empty() {
        return;
    }
    page.heading(3, "Lines (pipes, cables)");
    page.note(
        "Each straight segment fitted to the passes over it (docs/method.md §9 eqs. 25–28): a current (field ∝ 1/ρ) or a magnetised pipe (∝ 1/ρ²), chosen by fit; \
         segments of one source meet at a bend. Depth and σ at the middle of the segment's crossings.",
    );
    let na = |v: f64, s: f64, unit: &str| if v.is_finite() { format!("{v:.3} ± {s:.3} {unit}") } else { "—".into() };
    let rows: Vec<_> = lines
        .iter()
        .map(|l| {
            let moment = l.moment_across_am.hypot(l.moment_normal_am);
            let moment_sigma = if moment > 0.0 {
                (l.moment_across_am * l.moment_sigma_across_am).hypot(l.moment_normal_am * l.moment_sigma_normal_am)
                    / moment
            } else {
                f64::NAN
            };
            vec![
                text(l.seq.to_string()),
                text(l.source.to_string()),
                text(format!("{:.7}, {:.7}", l.a_geodetic[0], l.a_geodetic[1])),
                text(format!("{:.7}, {:.7}", l.b_geodetic[0], l.b_geodetic[1])),
                text(format!("{:.2} ± {:.2}", l.azimuth_deg, l.azimuth_sigma_deg)),
                text(format!("{:+.2} ± {:.2}", (l.a_ned_m[2] + l.b_ned_m[2]) / 2.0, l.down_sigma_m)),
                text(format!("{:.3}", l.across_sigma_m)),
                text(na(l.current_a, l.current_sigma_a, "A")),
                text(na(moment, moment_sigma, "A·m²/m")),
                text(l.passes.to_string()),
                text(format!("{:.2}", l.chi2_per_dof)),
            ]
        })
        .collect();
    page.table(
        &[
            "segment",
            "source",
            "from lat, lon, deg",
            "to lat, lon, deg",
            "azimuth, deg",
            "down, m",
            "σ across, m",
            "current",
            "magnetisation",
            "passes",
            "χ²/dof",
        ],
        &rows,
    );
}

/// The maps of `RUN/maps/` (the `grid` kind's or `magpipe grid`'s), the
/// anomaly and the NSS, with the track, the targets and the lines on them.
fn maps(
    page: &mut Page,
    run: &Path,
    track: &[GeoFrame],
    targets: &[GeoTargetFrame],
    lines: &[GeoLineFrame],
) -> Result<(), ReportError> {
    let wanted =
        [("anomaly_total_nt", "Total-field anomaly", "nT"), ("nss_nt_per_m", "Normalised source strength", "nT/m")];
    let mut figures = Vec::new();
    for (name, title, unit) in wanted {
        let path = run.join("maps").join(format!("{name}.tif"));
        if !path.is_file() {
            continue;
        }
        let r = magpipe_grid::geotiff::read(&path).map_err(ReportError::Map)?;
        let zone = r.placement.zone;
        let on_map = |lat: f64, lon: f64| {
            let [e, n] = zone.project(lat, lon);
            (e, n)
        };
        let placed: Vec<(f64, f64)> = track
            .iter()
            .filter(|g| g.geodetic[0].is_finite() && g.geodetic[1].is_finite())
            .map(|g| on_map(g.geodetic[0], g.geodetic[1]))
            .collect();
        let located = targets.iter().filter(|t| t.geodetic[0].is_finite() && t.geodetic[1].is_finite());
        let overlay = Overlay {
            track: stretches(&placed),
            dipoles: located
                .clone()
                .filter(|t| t.quality & target_quality::NOT_A_DIPOLE == 0)
                .map(|t| {
                    let (e, n) = on_map(t.geodetic[0], t.geodetic[1]);
                    (e, n, t.seq.to_string())
                })
                .collect(),
            others: located
                .filter(|t| t.quality & target_quality::NOT_A_DIPOLE != 0)
                .map(|t| on_map(t.geodetic[0], t.geodetic[1]))
                .collect(),
            lines: lines
                .iter()
                .filter(|l| l.a_geodetic.iter().chain(&l.b_geodetic).all(|v| v.is_finite()))
                .map(|l| [on_map(l.a_geodetic[0], l.a_geodetic[1]), on_map(l.b_geodetic[0], l.b_geodetic[1])])
                .collect(),
        };
        let p = r.placement;
        let centre = track.get(track.len() / 2).map_or([f64::NAN; 3], |g| g.geodetic);
        let convergence_deg = utm_convergence_deg(zone.number, centre[0], centre[1]);
        let zone_name = format!("UTM {}{}", zone.number, if zone.north { "N" } else { "S" });
        let title = format!("{title}, {unit}");
        let (x, y) = (format!("easting, m ({zone_name})"), format!("northing, m (EPSG {})", zone.epsg()));
        let raster = Raster {
            west_m: p.west_m,
            north_m: p.north_m,
            cell_m: p.cell_m,
            columns: p.columns,
            rows: p.rows,
            values: &r.values,
        };
        figures.push(map::map(&MapAxes { title: &title, unit, x: &x, y: &y, convergence_deg }, &raster, &overlay)?);
    }
    if figures.is_empty() {
        return Ok(());
    }
    page.heading(3, "Maps");
    page.note(
        "Gridded from the anomaly and the measured tensor (docs/method.md §10); colours equalised over the map's values, lit from the north-west. \
         Track in grey, point targets as numbered circles, lines (pipes, cables) in black, other sources as triangles; the arrow points to true north. \
         The GeoTIFFs are in maps/.",
    );
    page.figures(figures);
    Ok(())
}

/// A track broken where it jumps (a gap in the navigation or the thinning).
fn stretches(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let step = |a: &(f64, f64), b: &(f64, f64)| ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    let mut steps: Vec<f64> = points.windows(2).map(|w| step(&w[0], &w[1])).collect();
    steps.sort_by(f64::total_cmp);
    let jump = steps.get(steps.len() / 2).map_or(f64::INFINITY, |m| 10.0 * m.max(1e-3));
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        if i == 0 || step(&points[i - 1], p) > jump {
            out.push(Vec::new());
        }
        if let Some(s) = out.last_mut() {
            s.push(*p);
        }
    }
    out
}

/// True north from grid north at a point, deg clockwise (the meridian
/// convergence, spherical approximation: well within a drawn arrow).
fn utm_convergence_deg(zone: u8, lat_deg: f64, lon_deg: f64) -> f64 {
    let central = f64::from(zone) * 6.0 - 183.0;
    let g = ((lon_deg - central).to_radians().tan() * lat_deg.to_radians().sin()).atan().to_degrees();
    if g.is_finite() { -g } else { 0.0 }
}

/// What the run's manifest says was lost or duplicated (empty: nothing).
fn problems(run: &Path) -> Result<Vec<String>, ReportError> {
    use magpipe_pipeline::manifest::{Manifest, ManifestError};
    match Manifest::read(run) {
        Ok(m) => Ok(m.problems),
        Err(ManifestError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Ok(vec!["the run has no manifest.json (interrupted? `magpipe recover` finalises it)".into()])
        }
        Err(e) => Err(ReportError::Manifest(e)),
    }
}

/// The calibrations `correct` applied, in order (`correct.calibrations.json`).
fn calibrations(run: &Path) -> Result<Vec<String>, ReportError> {
    let path = run.join("correct.calibrations.json");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(Vec::new()) };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ReportError::Json { path: path.clone(), source: e })?;
    Ok(v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|c| {
                    let id = c.get("calibration_id")?.as_str()?;
                    let from = c.get("from_seq")?.as_u64()?;
                    Some(format!("{id} from seq {from}"))
                })
                .collect()
        })
        .unwrap_or_default())
}
