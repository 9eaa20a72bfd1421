//! A survey map as a geophysicist reads it first: the grid colour-shaded
//! (colours equalised over the data's histogram, lit from the north-west),
//! a colour bar in the quantity's unit, the track and the targets on top, a
//! scale bar and a north arrow. Drawn by `plotters` into inline SVG like the
//! other figures.

use plotters::prelude::*;

use crate::ReportError;

/// The raster as the map file holds it: row by row from the north, NaN
/// outside the surveyed area.
pub struct Raster<'a> {
    pub west_m: f64,
    pub north_m: f64,
    pub cell_m: f64,
    pub columns: usize,
    pub rows: usize,
    pub values: &'a [f64],
}

/// What is drawn over the raster, in the raster's coordinates (easting,
/// northing, m).
#[derive(Default)]
pub struct Overlay {
    /// The track, a polyline per stretch flown without a gap.
    pub track: Vec<Vec<(f64, f64)>>,
    /// Point targets and their labels.
    pub dipoles: Vec<(f64, f64, String)>,
    /// Sources that are not dipoles (several sources, a line no fit took in).
    pub others: Vec<(f64, f64)>,
    /// Line sources, each segment from end to end.
    pub lines: Vec<[(f64, f64); 2]>,
}

/// Labels of a map figure.
pub struct MapAxes<'a> {
    pub title: &'a str,
    /// The colour bar's unit, `nT`.
    pub unit: &'a str,
    pub x: &'a str,
    pub y: &'a str,
    /// True north from grid north (the meridian convergence), deg clockwise.
    pub convergence_deg: f64,
}

/// Cells drawn at most along either side: a larger raster is averaged in
/// blocks (the page stays light; the GeoTIFF has the full resolution).
const MAX_CELLS: usize = 200;
/// Colour levels of the stretch.
const LEVELS: usize = 64;
/// The largest the map's plot is drawn, px, and the colour bar's width.
const PLOT: (u32, u32) = (480, 480);
const BAR: u32 = 96;

/// The colours of the stretch, low to high (blue, cyan, green, yellow,
/// red, magenta: the usual colour table of magnetic maps).
const STOPS: [(f64, f64, f64); 6] =
    [(0.0, 0.0, 0.8), (0.0, 0.75, 1.0), (0.1, 0.8, 0.1), (1.0, 0.95, 0.0), (0.95, 0.1, 0.05), (0.85, 0.2, 0.85)];

/// The colour at `f` in [0, 1] of the stretch, dimmed by `shade`.
fn colour(f: f64, shade: f64) -> RGBColor {
    let x = f.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let t = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let c = |p: f64, q: f64| ((p + (q - p) * t) * shade * 255.0).round().clamp(0.0, 255.0) as u8;
    RGBColor(c(a.0, b.0), c(a.1, b.1), c(a.2, b.2))
}

/// The raster averaged in `k`×`k` blocks (NaN cells left out).
fn coarsen(r: &Raster) -> (usize, usize, usize, Vec<f64>) {
    let k = r.columns.max(r.rows).div_ceil(MAX_CELLS).max(1);
    let (columns, rows) = (r.columns.div_ceil(k), r.rows.div_ceil(k));
    let mut sum = vec![(0.0, 0usize); columns * rows];
    for row in 0..r.rows {
        for column in 0..r.columns {
            let v = r.values[row * r.columns + column];
            if v.is_finite() {
                let s = &mut sum[(row / k) * columns + column / k];
                s.0 += v;
                s.1 += 1;
            }
        }
    }
    (k, columns, rows, sum.into_iter().map(|(s, n)| if n > 0 { s / n as f64 } else { f64::NAN }).collect())
}

/// A length for the scale bar: 1, 2 or 5 × 10ⁿ m, near a fifth of `width_m`.
pub fn scale_bar_m(width_m: f64) -> f64 {
    let target = width_m / 5.0;
    let p = 10f64.powf(target.log10().floor());
    [5.0, 2.0, 1.0].into_iter().map(|m| m * p).find(|&l| l <= target).unwrap_or(p)
}

fn plot_error(e: impl std::fmt::Display) -> ReportError {
    ReportError::Plot(e.to_string())
}

/// The map figure.
pub fn map(axes: &MapAxes, raster: &Raster, overlay: &Overlay) -> Result<String, ReportError> {
    let (k, columns, rows, values) = coarsen(raster);
    let cell = raster.cell_m * k as f64;
    let (x0, y1) = (raster.west_m, raster.north_m);
    let (x1, y0) = (x0 + cell * columns as f64, y1 - cell * rows as f64);
    // The histogram equalisation: each cell's rank among the mapped ones.
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let rank = |v: f64| sorted.partition_point(|&s| s < v) as f64 / (sorted.len().max(2) - 1) as f64;
    let ranks: Vec<f64> = values.iter().map(|&v| if v.is_finite() { rank(v) } else { f64::NAN }).collect();
    // Square cells: the raster's shape fitted into the plot's box.
    let (label_x, label_y, caption, margin) = (40u32, 72u32, 24u32, 10u32);
    let scale = (f64::from(PLOT.0) / (x1 - x0)).min(f64::from(PLOT.1) / (y1 - y0));
    let plot_w = (((x1 - x0) * scale).round() as u32).max(160);
    let plot_h = (((y1 - y0) * scale).round() as u32).max(120);
    let width = plot_w + label_y + 2 * margin + BAR;
    let size = (width, plot_h + label_x + caption + 2 * margin);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let (left, bar) = root.split_horizontally(width - BAR);
        let mut chart = ChartBuilder::on(&left)
            .caption(axes.title, ("sans-serif", 15))
            .margin(margin)
            .x_label_area_size(label_x)
            .y_label_area_size(label_y)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .x_desc(axes.x)
            .y_desc(axes.y)
            .draw()
            .map_err(plot_error)?;
        // Lit from the north-west: a slope facing the light is brighter.
        let at = |row: usize, column: usize| ranks[row * columns + column];
        let mut cells = Vec::new();
        for row in 0..rows {
            let mut column = 0;
            while column < columns {
                let r = at(row, column);
                if !r.is_finite() {
                    column += 1;
                    continue;
                }
                let slope = |dr: isize, dc: isize| {
                    let (rr, cc) = (row as isize + dr, column as isize + dc);
                    if rr < 0 || cc < 0 || rr >= rows as isize || cc >= columns as isize {
                        return 0.0;
                    }
                    let v = at(rr as usize, cc as usize);
                    if v.is_finite() { v - r } else { 0.0 }
                };
                // Towards the light (up-left) minus away from it.
                let facing = slope(-1, -1) - slope(1, 1);
                let shade = (0.85 - 4.0 * facing).clamp(0.6, 1.0);
                let level = ((r * (LEVELS - 1) as f64).round() as usize, (shade * 20.0).round() as u32);
                // One rectangle for a run of cells of the same colour.
                let start = column;
                column += 1;
                while column < columns && at(row, column).is_finite() && {
                    let r2 = at(row, column);
                    (r2 * (LEVELS - 1) as f64).round() as usize == level.0
                } {
                    column += 1;
                }
                let c = colour(level.0 as f64 / (LEVELS - 1) as f64, f64::from(level.1) / 20.0);
                let (n, w) = (y1 - cell * row as f64, x0 + cell * start as f64);
                cells.push(Rectangle::new([(w, n), (x0 + cell * column as f64, n - cell)], c.filled()));
            }
        }
        chart.draw_series(cells).map_err(plot_error)?;
        for stretch in &overlay.track {
            chart
                .draw_series(std::iter::once(PathElement::new(stretch.clone(), BLACK.mix(0.45))))
                .map_err(plot_error)?;
        }
        for segment in &overlay.lines {
            chart
                .draw_series([
                    PathElement::new(segment.to_vec(), WHITE.stroke_width(5)),
                    PathElement::new(segment.to_vec(), BLACK.stroke_width(3)),
                ])
                .map_err(plot_error)?;
        }
        chart
            .draw_series(overlay.others.iter().map(|&(e, n)| TriangleMarker::new((e, n), 6, BLACK.filled())))
            .map_err(plot_error)?;
        for (e, n, label) in &overlay.dipoles {
            chart
                .draw_series([
                    Circle::new((*e, *n), 5, WHITE.filled()).into_dyn(),
                    Circle::new((*e, *n), 5, BLACK.stroke_width(2)).into_dyn(),
                ])
                .map_err(plot_error)?;
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at((*e, *n)) + Text::new(label.clone(), (7, -14), ("sans-serif", 12).into_font()),
                ))
                .map_err(plot_error)?;
        }
        // Scale bar, bottom left, and the north arrow, top right, inside
        // the frame.
        let width_m = x1 - x0;
        let length = scale_bar_m(width_m);
        let (sx, sy) = (x0 + 0.04 * width_m, y0 + 0.05 * (y1 - y0));
        let tick = 0.015 * (y1 - y0);
        chart
            .draw_series([
                Rectangle::new([(sx, sy), (sx + length, sy + tick)], BLACK.filled()).into_dyn(),
                Text::new(format!("{length} m"), (sx, sy + 3.0 * tick), ("sans-serif", 12).into_font()).into_dyn(),
            ])
            .map_err(plot_error)?;
        let (ax, ay) = (x1 - 0.06 * width_m, y1 - 0.2 * (y1 - y0));
        let arrow = 0.12 * (y1 - y0).min(width_m);
        let g = axes.convergence_deg.to_radians();
        let tip = (ax + arrow * g.sin(), ay + arrow * g.cos());
        chart
            .draw_series([
                PathElement::new(vec![(ax, ay), tip], BLACK.stroke_width(2)).into_dyn(),
                TriangleMarker::new(tip, 6, BLACK.filled()).into_dyn(),
                Text::new("N", (tip.0 - 0.01 * width_m, tip.1 + 0.07 * (y1 - y0)), ("sans-serif", 13).into_font())
                    .into_dyn(),
            ])
            .map_err(plot_error)?;
        colour_bar(&bar, axes.unit, &sorted, (margin + caption, plot_h))?;
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

/// The colour bar: the stretch from low (bottom) to high, labelled with
/// the values at its quantiles (the equalised stretch is not linear).
fn colour_bar(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    unit: &str,
    sorted: &[f64],
    (top, height): (u32, u32),
) -> Result<(), ReportError> {
    let (x, w) = (8i32, 16i32);
    let (top, height) = (top as i32, height as i32);
    for i in 0..LEVELS {
        let f = i as f64 / (LEVELS - 1) as f64;
        let y_hi = top + height - ((i + 1) as i32 * height) / LEVELS as i32;
        let y_lo = top + height - (i as i32 * height) / LEVELS as i32;
        area.draw(&Rectangle::new([(x, y_hi), (x + w, y_lo)], colour(f, 1.0).filled())).map_err(plot_error)?;
    }
    area.draw(&Rectangle::new([(x, top), (x + w, top + height)], BLACK)).map_err(plot_error)?;
    area.draw(&Text::new(unit.to_string(), (x, top - 16), ("sans-serif", 12).into_font())).map_err(plot_error)?;
    if sorted.is_empty() {
        return Ok(());
    }
    for q in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let v = sorted[((sorted.len() - 1) as f64 * q).round() as usize];
        let y = top + height - (q * height as f64).round() as i32;
        area.draw(&PathElement::new(vec![(x + w, y), (x + w + 4, y)], BLACK)).map_err(plot_error)?;
        area.draw(&Text::new(format_value(v), (x + w + 6, y - 6), ("sans-serif", 11).into_font()))
            .map_err(plot_error)?;
    }
    Ok(())
}

/// Three significant figures, without an exponent in the usual range.
fn format_value(v: f64) -> String {
    let a = v.abs();
    if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect_colours(svg: &str) -> Vec<(u8, u8, u8)> {
        svg.split("<rect")
            .skip(1)
            .filter_map(|r| {
                let fill = r.split("fill=\"#").nth(1)?;
                let hex = &fill[..6];
                let byte = |i: usize| u8::from_str_radix(&hex[i..i + 2], 16).ok();
                Some((byte(0)?, byte(2)?, byte(4)?))
            })
            .collect()
    }

    #[test]
    fn a_map_colours_its_cells_by_value_and_leaves_nodata_out() {
        // A ramp north to south, its northern row nodata.
        let (columns, rows) = (40, 20);
        let mut values: Vec<f64> = (0..rows * columns).map(|i| (i / columns) as f64).collect();
        for v in &mut values[..columns] {
            *v = f64::NAN;
        }
        let raster = Raster { west_m: 500_000.0, north_m: 6_000_020.0, cell_m: 1.0, columns, rows, values: &values };
        let axes = MapAxes { title: "ramp", unit: "nT", x: "easting, m", y: "northing, m", convergence_deg: 0.0 };
        let svg = map(&axes, &raster, &Overlay::default()).unwrap();
        // The low end blue, the high end magenta, in the cells and the bar.
        let colours = rect_colours(&svg);
        let blue = colours.iter().filter(|c| c.2 > 150 && c.0 < 30 && c.1 < 30).count();
        let magenta = colours.iter().filter(|c| c.0 > 150 && c.2 > 150 && c.1 < 80).count();
        assert!(blue >= 2 && magenta >= 2, "{blue} blue, {magenta} magenta rectangles");
        // A row of one colour is one rectangle; the nodata row none: 19
        // rows, the bar's 64 steps and its frame, the scale bar, the
        // background.
        let drawn = svg.matches("<rect").count();
        assert!(drawn <= 19 + 64 + 4, "{drawn} rectangles");
        assert!(drawn >= 19 + 64, "{drawn} rectangles");
        let texts: Vec<&str> = svg
            .split("<text")
            .skip(1)
            .filter_map(|t| Some(t.split_once('>')?.1.split("</text>").next()?.trim()))
            .collect();
        for label in ["nT", "1.00", "19.0", "N"] {
            assert!(texts.contains(&label), "{label} not among {texts:?}");
        }
        // The scale bar: 5 m on a 40 m wide map.
        assert!(texts.contains(&"5 m"), "{texts:?}");
    }

    #[test]
    fn the_scale_bar_is_a_round_length_near_a_fifth_of_the_width() {
        assert_eq!(scale_bar_m(40.0), 5.0);
        assert_eq!(scale_bar_m(100.0), 20.0);
        assert_eq!(scale_bar_m(3.0), 0.5);
        assert_eq!(scale_bar_m(2600.0), 500.0);
    }

    #[test]
    fn a_large_raster_is_drawn_in_blocks() {
        let values = vec![1.0; 1000 * 10];
        let raster = Raster { west_m: 0.0, north_m: 10.0, cell_m: 0.01, columns: 1000, rows: 10, values: &values };
        let (k, columns, rows, v) = coarsen(&raster);
        assert_eq!((k, columns, rows), (5, 200, 2));
        assert!(v.iter().all(|&x| x == 1.0));
    }
}
