//! PNG line charts of a run (plotters, bitmap backend, embedded font so
//! the pictures look the same on every machine).

use std::path::Path;
use std::sync::Once;

use crate::error::OutputError;

use plotters::prelude::*;
use plotters::style::FontStyle;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// One line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Colour.
    pub color: RGBColor,
    /// (x, y) points.
    pub points: Vec<(f64, f64)>,
}

/// A chart.
#[derive(Debug, Clone)]
pub struct Chart<'a> {
    /// Title above the plot.
    pub title: &'a str,
    /// x-axis label with unit.
    pub x_label: &'a str,
    /// y-axis label with unit.
    pub y_label: &'a str,
    /// Lines.
    pub series: Vec<Series>,
    /// Shaded allowed band (lo, hi) with its label.
    pub band: Option<(f64, f64, &'a str)>,
    /// Fixed y range; None = fit the data.
    pub y_range: Option<(f64, f64)>,
}

/// Colours used across the project's figures.
pub mod colors {
    use plotters::style::RGBColor;
    /// Measured / actual.
    pub const ACTUAL: RGBColor = RGBColor(0, 90, 181);
    /// Reference.
    pub const REFERENCE: RGBColor = RGBColor(220, 50, 32);
    /// Secondary (law demand, baseline).
    pub const SECONDARY: RGBColor = RGBColor(0, 150, 80);
    /// Band fill.
    pub const BAND: RGBColor = RGBColor(200, 200, 200);
}

/// Buckets across a chart's width (1200 px) for [`min_max_decimate`].
const PLOT_BUCKETS: usize = 2400;

/// At most `2 buckets` points of `points` (sorted by x) that draw the same
/// line at the chart's resolution: in each of `buckets` equal slices of the
/// points, the lowest and the highest, in their order. Spikes and the
/// envelope of noise stay visible; the cost of drawing 60 000 points does
/// not grow with the run's length.
pub fn min_max_decimate(points: &[(f64, f64)], buckets: usize) -> Vec<(f64, f64)> {
    if buckets == 0 || points.len() <= 2 * buckets {
        return points.to_vec();
    }
    let mut out = Vec::with_capacity(2 * buckets + 1);
    let n = points.len();
    for b in 0..buckets {
        let slice = &points[b * n / buckets..(b + 1) * n / buckets];
        let Some(first) = slice.first() else { continue };
        let (mut lo, mut hi) = (*first, *first);
        let (mut i_lo, mut i_hi) = (0, 0);
        for (i, p) in slice.iter().enumerate() {
            if p.1 < lo.1 {
                (lo, i_lo) = (*p, i);
            }
            if p.1 > hi.1 {
                (hi, i_hi) = (*p, i);
            }
        }
        if i_lo <= i_hi {
            out.extend([lo, hi]);
        } else {
            out.extend([hi, lo]);
        }
    }
    if let Some(last) = points.last() {
        out.push(*last);
    }
    out
}

fn fit(series: &[Series]) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for s in series {
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if !x0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05)
        .max(y1.abs().max(y0.abs()) * 1e-9)
        .max(1e-300);
    (x0, x1, y0 - pad, y1 + pad)
}

/// Render `chart` to a PNG at `path` (1200 x 500 px).
pub fn render(path: &Path, chart: &Chart<'_>) -> Result<(), OutputError> {
    REGISTER.call_once(|| {
        // The font is compiled in; failure would be a build defect, and the
        // chart then renders without text rather than not at all.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(OutputError::plot(path))?;
    let (x0, x1, mut y0, mut y1) = fit(&chart.series);
    if let Some((lo, hi, _)) = chart.band {
        y0 = y0.min(lo - 0.05 * (hi - lo));
        y1 = y1.max(hi + 0.05 * (hi - lo));
    }
    if let Some((lo, hi)) = chart.y_range {
        y0 = lo;
        y1 = hi;
    }
    let mut c = ChartBuilder::on(&root)
        .caption(chart.title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(95)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(OutputError::plot(path))?;
    c.configure_mesh()
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .label_style(("sans-serif", 15))
        .y_label_formatter(&|v| format!("{v:.3e}"))
        .draw()
        .map_err(OutputError::plot(path))?;
    if let Some((lo, hi, label)) = chart.band {
        c.draw_series(std::iter::once(Rectangle::new(
            [(x0, lo), (x1, hi)],
            colors::BAND.mix(0.25).filled(),
        )))
        .map_err(OutputError::plot(path))?
        .label(label)
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], colors::BAND.filled()));
    }
    for s in &chart.series {
        let color = s.color;
        let finite: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let pts = min_max_decimate(&finite, PLOT_BUCKETS);
        c.draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(OutputError::plot(path))?
            .label(s.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(OutputError::plot(path))?;
    root.present().map_err(OutputError::plot(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_extremes_in_order_and_short_series_whole() {
        let short: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64)).collect();
        assert_eq!(min_max_decimate(&short, 5), short);
        // A noisy line with one spike: the spike and both ends survive.
        let mut pts: Vec<(f64, f64)> = (0..60_000)
            .map(|i| (i as f64 * 1e-3, ((i * 7919) % 13) as f64 * 1e-3))
            .collect();
        pts[31_234].1 = 5.0;
        let d = min_max_decimate(&pts, 2400);
        assert!(d.len() <= 2 * 2400 + 1);
        assert!(d.contains(&pts[31_234]));
        assert_eq!(d.first(), pts.first());
        assert_eq!(d.last(), pts.last());
        assert!(d.windows(2).all(|w| w[0].0 <= w[1].0), "in x order");
        let ymin = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert!(d.iter().any(|p| p.1 == ymin));
    }
}
