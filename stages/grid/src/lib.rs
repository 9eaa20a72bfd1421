//! Survey maps from the measured gradients (docs/method.md §10): the geo
//! stream split into lines ([`lines`]), averaged along each line, fitted
//! tile by tile with equivalent sources that honour the anomaly *and* the
//! tensor ([`equivalent_sources`]), their depth and damping chosen by
//! cross-validation on the data, and the anomaly, the normalised source
//! strength and the five tensor components written as GeoTIFFs in the
//! survey's UTM zone ([`geotiff`], [`utm`]).

pub mod equivalent_sources;
pub mod export;
pub mod geotiff;
pub mod lines;
#[cfg(feature = "stage")]
pub mod stage;
pub mod utm;

use std::path::{Path, PathBuf};

use magpipe_physics::tensor_invariants::nss_of_components;
use magpipe_schemas::GeoFrame;
use magpipe_schemas::frame::flags;
use nalgebra::{Matrix3, Vector2, Vector3};

use equivalent_sources::{Design, Point};
use geotiff::Placement;

#[derive(Debug, thiserror::Error)]
pub enum GridError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: writing the GeoTIFF: {why}")]
    Write { path: PathBuf, why: String },
    #[error("{path}: reading the map: {why} (maps are read as `magpipe grid` writes them)")]
    Read { path: PathBuf, why: String },
    #[error(
        "{usable} of {total} geo frames can be mapped (each needs its navigation, a valid tensor and an anomaly — the georeference stage's `date` and a geodetic origin); at least 100 are needed"
    )]
    TooFew { usable: usize, total: usize },
    #[error(
        "no survey lines in the geo stream: no frame has a line number (the georeference stage numbers the straight stretches of at least 10 m)"
    )]
    NoLines,
    #[error("the equivalent-source fit is singular at every depth and damping tried ({points} points)")]
    Singular { points: usize },
}

/// What a map is made of: one geo frame's position and measurements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub position_ned_m: Vector3<f64>,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub anomaly_nt: f64,
    pub gradient_ned_nt_per_m: [f64; 5],
    pub main_field_ned_nt: Vector3<f64>,
    /// Its survey line (0 in a turn).
    pub line: u32,
}

impl Sample {
    /// The frame's values, or `None` where it cannot be mapped (no
    /// navigation, a saturated or missing sensor, no valid tensor, NaN).
    pub fn from_geo(g: &GeoFrame) -> Option<Self> {
        let unusable = flags::NAV_MISSING | flags::TENSOR_INVALID | 0xff;
        let s = Self {
            position_ned_m: g.position_ned_m.into(),
            lat_deg: g.geodetic[0],
            lon_deg: g.geodetic[1],
            anomaly_nt: g.anomaly_total_nt,
            gradient_ned_nt_per_m: g.gradient_ned_nt_per_m,
            main_field_ned_nt: g.main_field_ned_nt.into(),
            line: g.line,
        };
        let finite = s.position_ned_m.iter().chain(s.gradient_ned_nt_per_m.iter()).all(|v| v.is_finite())
            && [s.lat_deg, s.lon_deg, s.anomaly_nt].iter().all(|v| v.is_finite())
            && s.main_field_ned_nt.norm() > 0.0;
        (g.flags & unusable == 0 && finite).then_some(s)
    }
}

/// How to grid.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GridOptions {
    /// The cell, m (default: a quarter of the line spacing).
    pub cell_m: Option<f64>,
}

/// The quantities mapped: file name, what it holds.
pub const QUANTITIES: [(&str, &str); 7] = [
    ("anomaly_total_nt", "total-field anomaly, nT"),
    ("nss_nt_per_m", "normalised source strength, nT/m"),
    ("gradient_nn_nt_per_m", "gradient tensor dBn/dn, NED, nT/m"),
    ("gradient_ne_nt_per_m", "gradient tensor dBn/de, NED, nT/m"),
    ("gradient_nd_nt_per_m", "gradient tensor dBn/dd, NED, nT/m"),
    ("gradient_ee_nt_per_m", "gradient tensor dBe/de, NED, nT/m"),
    ("gradient_ed_nt_per_m", "gradient tensor dBe/dd, NED, nT/m"),
];

/// What the gridding found and chose.
#[derive(Debug, Clone, PartialEq)]
pub struct GridReport {
    pub samples: usize,
    pub lines: usize,
    pub line_spacing_m: f64,
    /// Averaged stretches of line the sources were fitted to.
    pub points: usize,
    pub tiles: usize,
    /// The data's own scatter per sample: anomaly, nT; tensor, nT/m.
    pub sigma_anomaly_nt: f64,
    pub sigma_gradient_nt_per_m: [f64; 5],
    /// Chosen by cross-validation: the sources' depth below the survey, m,
    /// and the damping (a fraction of the mean diagonal).
    pub source_depth_m: f64,
    pub damping: f64,
    /// The height the maps are at: down from the survey's origin, m.
    pub map_down_m: f64,
}

/// The maps, row by row from the north, NaN outside the surveyed area.
#[derive(Debug, Clone)]
pub struct Maps {
    pub placement: Placement,
    /// In the order of [`QUANTITIES`].
    pub values: [Vec<f64>; 7],
    pub report: GridReport,
}

impl Maps {
    /// Writes one GeoTIFF per quantity into `dir` (created if needed).
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, GridError> {
        std::fs::create_dir_all(dir).map_err(|e| GridError::Io { path: dir.to_path_buf(), source: e })?;
        QUANTITIES
            .iter()
            .zip(&self.values)
            .map(|((name, what), values)| {
                let path = dir.join(format!("{name}.tif"));
                geotiff::write(&path, &self.placement, values, what)?;
                Ok(path)
            })
            .collect()
    }
}

/// Cross-validation folds: spatial blocks, a line spacing long, dealt round.
const FOLDS: usize = 5;
/// Tiles: a core this many line spacings wide, fitted with the data this
/// many spacings around it too (memory and time per tile do not grow with
/// the survey).
const TILE_SPACINGS: f64 = 8.0;
const MARGIN_SPACINGS: f64 = 2.0;
/// Depths below the survey tried, in line spacings, and dampings.
const DEPTHS_SPACINGS: [f64; 5] = [0.5, 0.75, 1.0, 1.5, 2.0];
const DAMPINGS: &[f64] = &[1e-5, 1e-4, 1e-3, 1e-2];
/// Tiles the choice is cross-validated on (those with the most points).
const VALIDATION_TILES: usize = 2;

/// A grid node's cell and the layer's anomaly and tensor there.
type Node = (usize, [f64; 6]);

/// Grids `samples` (in the order flown).
pub fn grid(samples: &[Sample], opts: &GridOptions) -> Result<Maps, GridError> {
    let horizontal: Vec<Vector2<f64>> = samples.iter().map(|s| s.position_ned_m.xy()).collect();
    let numbers: Vec<u32> = samples.iter().map(|s| s.line).collect();
    let lines = lines::of(&horizontal, &numbers).ok_or(GridError::NoLines)?;
    let spacing = lines.spacing_m;
    if !spacing.is_finite() {
        return Err(GridError::NoLines);
    }
    let (sigma_t, sigma_g) = scatter(samples, &lines.line);
    let mut points = average_along_lines(samples, &lines, spacing / 4.0, sigma_t, &sigma_g);
    for p in &mut points {
        // Keep the sources' geometry well posed where a σ came out zero.
        p.sigma_anomaly_nt = p.sigma_anomaly_nt.max(1e-3);
        p.sigma_gradient_nt_per_m.iter_mut().for_each(|s| *s = s.max(1e-3));
    }
    let b_hat = samples.iter().map(|s| s.main_field_ned_nt.normalize()).sum::<Vector3<f64>>().normalize();
    let tiles = tiles(&points, spacing);
    let mut downs: Vec<f64> = samples.iter().map(|s| s.position_ned_m.z).collect();
    downs.sort_by(f64::total_cmp);
    let down = downs[downs.len() / 2];
    let (depth, damping) = choose(&points, &tiles, spacing, down, b_hat)?;

    let placement = placement(samples, opts.cell_m.unwrap_or(spacing / 4.0));
    let to_local = local_of_grid(samples, &placement);
    let near = Near::new(&points, spacing);
    let cells = placement.rows * placement.columns;
    let mut values: [Vec<f64>; 7] = std::array::from_fn(|_| vec![f64::NAN; cells]);
    let to_grid = to_local.try_inverse().unwrap_or_else(Matrix3::zeros);
    // Tiles are fitted apart (each its own sources and normal equations):
    // one thread a core, each taking the next tile.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let fit_tiles = || -> Result<Vec<Node>, GridError> {
        let mut nodes = Vec::new();
        loop {
            let Some(tile) = tiles.get(next.fetch_add(1, std::sync::atomic::Ordering::Relaxed)) else {
                return Ok(nodes);
            };
            let used: Vec<Point> = tile.with_margin.iter().map(|&i| points[i]).collect();
            let layer = Design::new(&used, tile.sources(spacing, down + depth), b_hat, 1)
                .fit(None, damping)
                .ok_or(GridError::Singular { points: used.len() })?;
            let (rows, columns) = tile.cells(&to_grid, &placement);
            for row in rows {
                for column in columns.clone() {
                    let [e, n] = placement.centre_m(row, column);
                    let local = to_local * Vector3::new(e, n, 1.0);
                    if tile.core_contains(&local.xy()) && near.within(&local.xy(), spacing) {
                        nodes.push((row * placement.columns + column, layer.at(&Vector3::new(local.x, local.y, down))));
                    }
                }
            }
        }
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(tiles.len().max(1));
    let fitted: Vec<Result<Vec<Node>, GridError>> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads).map(|_| scope.spawn(fit_tiles)).collect();
        workers.into_iter().map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    });
    for nodes in fitted {
        for (k, v) in nodes? {
            let g = [v[1], v[2], v[3], v[4], v[5]];
            values[0][k] = v[0];
            values[1][k] = nss_of_components(&g);
            for c in 0..5 {
                values[2 + c][k] = g[c];
            }
        }
    }
    let report = GridReport {
        samples: samples.len(),
        lines: lines.line.iter().filter(|&&l| l > 0).collect::<std::collections::BTreeSet<_>>().len(),
        line_spacing_m: spacing,
        points: points.len(),
        tiles: tiles.len(),
        sigma_anomaly_nt: sigma_t,
        sigma_gradient_nt_per_m: sigma_g,
        source_depth_m: depth,
        damping,
        map_down_m: down,
    };
    tracing::debug!(?report, "gridded");
    Ok(Maps { placement, values, report })
}

/// The data's white-noise σ per channel (eq. 28's weights), from second differences along
/// each line (`x_{i-1} − 2x_i + x_{i+1}` has variance `6σ²` while the signal
/// is smooth over three samples), robust to spikes (median absolute value).
fn scatter(samples: &[Sample], line: &[u32]) -> (f64, [f64; 5]) {
    let mut d: [Vec<f64>; 6] = std::array::from_fn(|_| Vec::new());
    for i in 1..samples.len().saturating_sub(1) {
        if line[i] == 0 || line[i - 1] != line[i] || line[i + 1] != line[i] {
            continue;
        }
        let v = |s: &Sample| {
            let g = s.gradient_ned_nt_per_m;
            [s.anomaly_nt, g[0], g[1], g[2], g[3], g[4]]
        };
        let (a, b, c) = (v(&samples[i - 1]), v(&samples[i]), v(&samples[i + 1]));
        for k in 0..6 {
            d[k].push((a[k] - 2.0 * b[k] + c[k]).abs());
        }
    }
    let sigma = |v: &mut Vec<f64>| {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        // The median of |N(0, 6σ²)| is 0.6745 √6 σ.
        v[v.len() / 2] / (0.674_49 * 6f64.sqrt())
    };
    let s: Vec<f64> = d.iter_mut().map(sigma).collect();
    (s[0], [s[1], s[2], s[3], s[4], s[5]])
}

/// Each line cut into stretches `length_m` long along the track; a
/// stretch's mean and its σ (the samples' scatter over √count).
fn average_along_lines(
    samples: &[Sample],
    lines: &lines::Lines,
    length_m: f64,
    sigma_t: f64,
    sigma_g: &[f64; 5],
) -> Vec<Point> {
    let mut points = Vec::new();
    let mut i = 0;
    while i < samples.len() {
        let l = lines.line[i];
        if l == 0 {
            i += 1;
            continue;
        }
        let start = i;
        while i < samples.len() && lines.line[i] == l {
            i += 1;
        }
        let run = &samples[start..i];
        let origin = run[0].position_ned_m.xy();
        let mut bin_start = 0;
        for j in 1..=run.len() {
            let along = |k: usize| (run[k].position_ned_m.xy() - origin).dot(&lines.direction).abs();
            let end = j == run.len() || along(j) - along(bin_start) >= length_m;
            if !end {
                continue;
            }
            let bin = &run[bin_start..j];
            let n = bin.len() as f64;
            let mean = |f: &dyn Fn(&Sample) -> f64| bin.iter().map(f).sum::<f64>() / n;
            let position = bin.iter().map(|s| s.position_ned_m).sum::<Vector3<f64>>() / n;
            // Blocks a line spacing long, dealt round the folds so that
            // neighbours along and across lines are held out apart.
            let block = (along(bin_start) / (4.0 * length_m)).floor() as usize;
            points.push(Point {
                position_m: position,
                anomaly_nt: mean(&|s| s.anomaly_nt),
                gradient_nt_per_m: std::array::from_fn(|c| mean(&|s| s.gradient_ned_nt_per_m[c])),
                sigma_anomaly_nt: sigma_t / n.sqrt(),
                sigma_gradient_nt_per_m: sigma_g.map(|s| s / n.sqrt()),
                fold: (block + 2 * l as usize) % FOLDS,
            });
            bin_start = j;
        }
    }
    points
}

/// A tile: the points of its core and margin, and its core's extent.
struct Tile {
    with_margin: Vec<usize>,
    north: [f64; 2],
    east: [f64; 2],
}

impl Tile {
    fn core_contains(&self, p: &Vector2<f64>) -> bool {
        p.x >= self.north[0] && p.x < self.north[1] && p.y >= self.east[0] && p.y < self.east[1]
    }

    /// The raster's rows and columns that can hold the core's nodes (its
    /// corners taken to the grid, a cell either side).
    fn cells(&self, to_grid: &Matrix3<f64>, at: &Placement) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (mut r, mut c) = ([f64::INFINITY, f64::NEG_INFINITY], [f64::INFINITY, f64::NEG_INFINITY]);
        for n in self.north {
            for e in self.east {
                let g = to_grid * Vector3::new(n, e, 1.0);
                let (column, row) = ((g.x - at.west_m) / at.cell_m, (at.north_m - g.y) / at.cell_m);
                r = [r[0].min(row), r[1].max(row)];
                c = [c[0].min(column), c[1].max(column)];
            }
        }
        let span = |v: [f64; 2], n: usize| {
            let lo = (v[0].floor() - 1.0).clamp(0.0, n as f64) as usize;
            let hi = (v[1].ceil() + 1.0).clamp(0.0, n as f64) as usize;
            lo..hi
        };
        (span(r, at.rows), span(c, at.columns))
    }

    /// Sources on a square lattice half a line spacing apart over the core
    /// and its margin, `down_m` down (between the lines too: the tensor
    /// tells what is there).
    fn sources(&self, spacing: f64, down_m: f64) -> Vec<Vector3<f64>> {
        let pitch = spacing / 2.0;
        let margin = MARGIN_SPACINGS * spacing;
        let count = |a: f64, b: f64| ((b - a + 2.0 * margin) / pitch).round() as usize + 1;
        let (rows, columns) = (count(self.north[0], self.north[1]), count(self.east[0], self.east[1]));
        let mut out = Vec::with_capacity(rows * columns);
        for r in 0..rows {
            for c in 0..columns {
                let n = self.north[0] - margin + r as f64 * pitch;
                let e = self.east[0] - margin + c as f64 * pitch;
                out.push(Vector3::new(n, e, down_m));
            }
        }
        out
    }
}

fn tiles(points: &[Point], spacing: f64) -> Vec<Tile> {
    let size = TILE_SPACINGS * spacing;
    let margin = MARGIN_SPACINGS * spacing;
    let (mut lo, mut hi) = (Vector2::repeat(f64::INFINITY), Vector2::repeat(f64::NEG_INFINITY));
    for p in points {
        lo = lo.inf(&p.position_m.xy());
        hi = hi.sup(&p.position_m.xy());
    }
    // The grid reaches a line spacing past the outermost samples.
    lo -= Vector2::repeat(spacing);
    hi += Vector2::repeat(spacing);
    let count = |a: f64, b: f64| (((b - a) / size).ceil() as usize).max(1);
    let (rows, columns) = (count(lo.x, hi.x), count(lo.y, hi.y));
    let mut out = Vec::new();
    for r in 0..rows {
        for c in 0..columns {
            let north = [lo.x + r as f64 * size, lo.x + (r + 1) as f64 * size];
            let east = [lo.y + c as f64 * size, lo.y + (c + 1) as f64 * size];
            let with_margin: Vec<usize> = (0..points.len())
                .filter(|&i| {
                    let p = points[i].position_m;
                    p.x >= north[0] - margin
                        && p.x < north[1] + margin
                        && p.y >= east[0] - margin
                        && p.y < east[1] + margin
                })
                .collect();
            if !with_margin.is_empty() {
                out.push(Tile { with_margin, north, east });
            }
        }
    }
    out
}

/// The depth and damping whose held-out anomaly misfit is least, on the
/// tiles with the most points (eq. 29).
fn choose(
    points: &[Point],
    tiles: &[Tile],
    spacing: f64,
    down: f64,
    b_hat: Vector3<f64>,
) -> Result<(f64, f64), GridError> {
    let mut order: Vec<&Tile> = tiles.iter().collect();
    order.sort_by_key(|t| std::cmp::Reverse(t.with_margin.len()));
    let mut best: Option<(f64, f64, f64)> = None;
    for depth in DEPTHS_SPACINGS.map(|d| d * spacing) {
        let mut sums = vec![0.0; DAMPINGS.len()];
        for tile in order.iter().take(VALIDATION_TILES) {
            let used: Vec<Point> = tile.with_margin.iter().map(|&i| points[i]).collect();
            let design = Design::new(&used, tile.sources(spacing, down + depth), b_hat, FOLDS);
            for (k, &damping) in DAMPINGS.iter().enumerate() {
                sums[k] += design.cross_validation(&used, damping).unwrap_or(f64::INFINITY);
            }
        }
        for (k, &damping) in DAMPINGS.iter().enumerate() {
            tracing::debug!(depth, damping, misfit = sums[k], "cross-validation");
            if sums[k].is_finite() && best.is_none_or(|(m, _, _)| sums[k] < m) {
                best = Some((sums[k], depth, damping));
            }
        }
    }
    best.map(|(_, d, l)| (d, l)).ok_or(GridError::Singular { points: points.len() })
}

/// The raster over the samples in their UTM zone, whole cells, north up.
fn placement(samples: &[Sample], cell_m: f64) -> Placement {
    let n = samples.len() as f64;
    let lat = samples.iter().map(|s| s.lat_deg).sum::<f64>() / n;
    let lon = samples.iter().map(|s| s.lon_deg).sum::<f64>() / n;
    let zone = utm::Zone::of(lat, lon);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for s in samples {
        let p = zone.project(s.lat_deg, s.lon_deg);
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let west_m = (lo[0] / cell_m).floor() * cell_m;
    let north_m = (hi[1] / cell_m).ceil() * cell_m;
    let columns = (((hi[0] - west_m) / cell_m).ceil() as usize).max(1);
    let rows = (((north_m - lo[1]) / cell_m).ceil() as usize).max(1);
    Placement { zone, west_m, north_m, cell_m, columns, rows }
}

/// The affine map from grid coordinates `(E, N, 1)` to the survey's local
/// `(north, east, 1)`, fitted to the samples (their UTM and local
/// positions): over a survey's extent the projection is affine to well
/// under a millimetre per hundred metres.
fn local_of_grid(samples: &[Sample], at: &Placement) -> Matrix3<f64> {
    let step = (samples.len() / 20_000).max(1);
    let mut ata = Matrix3::zeros();
    let mut atb = [Vector3::zeros(); 2];
    // Centred on the first sample so the normal equations are well conditioned.
    let o = at.zone.project(samples[0].lat_deg, samples[0].lon_deg);
    for s in samples.iter().step_by(step) {
        let p = at.zone.project(s.lat_deg, s.lon_deg);
        let x = Vector3::new(p[0] - o[0], p[1] - o[1], 1.0);
        ata += x * x.transpose();
        atb[0] += x * s.position_ned_m.x;
        atb[1] += x * s.position_ned_m.y;
    }
    let inv = ata.try_inverse().unwrap_or_else(Matrix3::zeros);
    let (rn, re) = (inv * atb[0], inv * atb[1]);
    // Back from the centred coordinates: x' = x − o.
    let row = |r: Vector3<f64>| [r.x, r.y, r.z - r.x * o[0] - r.y * o[1]];
    let (n, e) = (row(rn), row(re));
    Matrix3::new(n[0], n[1], n[2], e[0], e[1], e[2], 0.0, 0.0, 1.0)
}

/// The points binned a line spacing wide, to tell whether a node is
/// within the surveyed area.
struct Near {
    cell: f64,
    bins: std::collections::HashMap<(i64, i64), Vec<Vector2<f64>>>,
}

impl Near {
    fn new(points: &[Point], cell: f64) -> Self {
        let mut bins: std::collections::HashMap<(i64, i64), Vec<Vector2<f64>>> = Default::default();
        for p in points {
            let q = p.position_m.xy();
            bins.entry(((q.x / cell).floor() as i64, (q.y / cell).floor() as i64)).or_default().push(q);
        }
        Self { cell, bins }
    }

    fn within(&self, q: &Vector2<f64>, distance: f64) -> bool {
        let (i, j) = ((q.x / self.cell).floor() as i64, (q.y / self.cell).floor() as i64);
        let reach = (distance / self.cell).ceil() as i64;
        (-reach..=reach).any(|di| {
            (-reach..=reach).any(|dj| {
                self.bins.get(&(i + di, j + dj)).is_some_and(|v| v.iter().any(|p| (p - q).norm() <= distance))
            })
        })
    }
}
