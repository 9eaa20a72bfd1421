//! The report's figures, drawn by `plotters` into SVG text that the page
//! inlines (the browser renders the labels, so no font library is needed).

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::ReportError;

const SIZE: (u32, u32) = (560, 320);

/// Colours of sensors 1–4 and of a fifth series: all saturated, so that
/// data tell apart from the grey of axes and grid in a screenshot.
pub const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
];

fn plot_error(e: impl std::fmt::Display) -> ReportError {
    ReportError::Plot(e.to_string())
}

/// One named set of points: a line, or dots with optional ±σ bars in y.
pub struct Series {
    pub name: String,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
    pub sigma: Vec<f64>,
    pub dots: bool,
}

impl Series {
    pub fn line(name: impl Into<String>, color: RGBColor, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.into(), color, points: finite(points), sigma: Vec::new(), dots: false }
    }

    pub fn dots(name: impl Into<String>, color: RGBColor, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.into(), color, points: finite(points), sigma: Vec::new(), dots: true }
    }

    /// Dots with ±σ bars; points with a non-finite value or σ are left out.
    pub fn with_sigma(name: impl Into<String>, color: RGBColor, points: Vec<(f64, f64, f64)>) -> Self {
        let kept: Vec<_> =
            points.into_iter().filter(|(x, y, s)| x.is_finite() && y.is_finite() && s.is_finite()).collect();
        Self {
            name: name.into(),
            color,
            points: kept.iter().map(|&(x, y, _)| (x, y)).collect(),
            sigma: kept.iter().map(|&(_, _, s)| s).collect(),
            dots: true,
        }
    }
}

fn finite(points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    points.into_iter().filter(|(x, y)| x.is_finite() && y.is_finite()).collect()
}

/// Every `n`-th point so that at most `max` remain: a figure of 10⁵ points
/// shows no more than one of 2000 and weighs fifty times as much.
pub fn thin<T: Copy>(points: &[T], max: usize) -> Vec<T> {
    let step = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(step).copied().collect()
}

/// Axis ranges: explicit, or the data's with a margin.
pub enum Range {
    Data,
    Fixed(f64, f64),
}

fn span(values: impl Iterator<Item = f64>, range: &Range) -> (f64, f64) {
    if let Range::Fixed(a, b) = range {
        return (*a, *b);
    }
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { lo.abs().max(1.0) * 0.05 };
    (lo - pad, hi + pad)
}

/// Axis titles.
pub struct Axes<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
}

/// Lines and dots (with their σ bars) on one pair of axes.
pub fn xy(axes: &Axes, series: &[Series], x_range: Range, y_range: Range) -> Result<String, ReportError> {
    let (x0, x1) = span(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)), &x_range);
    let (y0, y1) = span(
        series.iter().flat_map(|s| {
            s.points.iter().enumerate().flat_map(|(i, p)| {
                let e = s.sigma.get(i).copied().unwrap_or(0.0);
                [p.1 - e, p.1 + e]
            })
        }),
        &y_range,
    );
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = chart(&root, axes.title, x0..x1, y0..y1)?;
        chart.configure_mesh().x_desc(axes.x).y_desc(axes.y).draw().map_err(plot_error)?;
        for s in series {
            let c = s.color;
            if s.dots {
                for (p, e) in s.points.iter().zip(&s.sigma) {
                    chart
                        .draw_series(std::iter::once(PathElement::new(vec![(p.0, p.1 - e), (p.0, p.1 + e)], c)))
                        .map_err(plot_error)?;
                }
                // Few points drawn larger, so a table of 13 stops reads at a glance.
                let r = if s.points.len() < 200 { 3 } else { 2 };
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, r, c.filled())))
                    .map_err(plot_error)?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| Circle::new((x + 10, y), 3, c.filled()));
            } else {
                let drawn = chart.draw_series(LineSeries::new(s.points.iter().copied(), c)).map_err(plot_error)?;
                // A series without a name (the second piece of one that
                // is drawn in pieces) has no legend entry of its own.
                if !s.name.is_empty() {
                    drawn.label(s.name.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
                }
            }
        }
        if series.len() > 1 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(plot_error)?;
        }
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

type Chart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn chart<'a, 'b>(
    root: &'a DrawingArea<SVGBackend<'b>, Shift>,
    title: &str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, 'b>, ReportError> {
    ChartBuilder::on(root)
        .caption(title, ("sans-serif", 15))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x, y)
        .map_err(plot_error)
}

/// A histogram of `values` between their 0.5 % and 99.5 % quantiles (the
/// count beyond them is given in the title).
pub fn histogram(axes: &Axes, values: &[f64], color: RGBColor) -> Result<String, ReportError> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let (lo, hi) = match v.len() {
        0 => (0.0, 1.0),
        n => (v[n / 200], v[(n - 1) - n / 200]),
    };
    let (lo, hi) = if hi > lo { (lo, hi) } else { (lo - 0.5, hi + 0.5) };
    const BINS: usize = 50;
    let width = (hi - lo) / BINS as f64;
    let mut counts = [0u64; BINS];
    let mut outside = 0;
    for x in &v {
        if *x < lo || *x > hi {
            outside += 1;
        } else {
            counts[(((x - lo) / width) as usize).min(BINS - 1)] += 1;
        }
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.05;
    let title =
        if outside > 0 { format!("{} ({outside} beyond the axis)", axes.title) } else { axes.title.to_string() };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = chart(&root, &title, lo..hi, 0.0..top)?;
        chart.configure_mesh().x_desc(axes.x).y_desc(axes.y).draw().map_err(plot_error)?;
        chart
            .draw_series(counts.iter().enumerate().map(|(i, &c)| {
                let a = lo + width * i as f64;
                Rectangle::new([(a, 0.0), (a + width, c as f64)], color.mix(0.7).filled())
            }))
            .map_err(plot_error)?;
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

/// Points with 1σ and 2σ ellipses (axis-aligned, from their σ in x and y)
/// and a label each.
pub fn ellipses(axes: &Axes, points: &[(f64, f64, f64, f64, String)]) -> Result<String, ReportError> {
    let kept: Vec<_> = points.iter().filter(|p| [p.0, p.1, p.2, p.3].iter().all(|v| v.is_finite())).collect();
    let (x0, x1) = span(kept.iter().flat_map(|p| [p.0 - 2.0 * p.2, p.0 + 2.0 * p.2]), &Range::Data);
    let (y0, y1) = span(kept.iter().flat_map(|p| [p.1 - 2.0 * p.3, p.1 + 2.0 * p.3]), &Range::Data);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = chart(&root, axes.title, x0..x1, y0..y1)?;
        chart.configure_mesh().x_desc(axes.x).y_desc(axes.y).draw().map_err(plot_error)?;
        for (i, p) in kept.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            for k in [1.0, 2.0] {
                let ring: Vec<(f64, f64)> = (0..=64)
                    .map(|j| {
                        let a = std::f64::consts::TAU * j as f64 / 64.0;
                        (p.0 + k * p.2 * a.cos(), p.1 + k * p.3 * a.sin())
                    })
                    .collect();
                chart.draw_series(std::iter::once(PathElement::new(ring, c))).map_err(plot_error)?;
            }
            chart.draw_series(std::iter::once(Cross::new((p.0, p.1), 4, c))).map_err(plot_error)?;
            chart
                .draw_series(std::iter::once(Text::new(p.4.clone(), (p.0, p.1), ("sans-serif", 12).into_font())))
                .map_err(plot_error)?;
        }
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_is_svg_with_its_title_and_every_point() {
        let s = Series::dots("a", PALETTE[0], vec![(0.0, 1.0), (1.0, 2.0), (2.0, f64::NAN)]);
        assert_eq!(s.points.len(), 2, "the NaN point is left out");
        let svg = xy(&Axes { title: "T & U", x: "t, s", y: "nT" }, &[s], Range::Data, Range::Data).expect("drawn");
        assert!(svg.starts_with("<svg") && svg.contains("T &amp; U"), "{}", &svg[..200.min(svg.len())]);
        assert_eq!(svg.matches("<circle").count(), 2);
    }

    #[test]
    fn a_histogram_counts_what_falls_beyond_its_axis() {
        let mut v: Vec<f64> = (0..1000).map(|i| i as f64 / 1000.0).collect();
        v.push(1e6);
        let svg = histogram(&Axes { title: "h", x: "x", y: "n" }, &v, PALETTE[1]).expect("drawn");
        // The lowest 5 and the highest 5 of 1001 (the outlier among them).
        assert!(svg.contains("(10 beyond the axis)"));
    }

    #[test]
    fn thinning_keeps_at_most_the_maximum() {
        let v: Vec<u32> = (0..10_001).collect();
        let t = thin(&v, 2000);
        assert!(t.len() <= 2000 && t.len() > 1600 && t[0] == 0, "{}", t.len());
    }
}
