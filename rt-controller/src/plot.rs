//! PNG line charts of a run (plotters, bitmap backend, embedded font so
//! the pictures look the same on every machine).

use std::path::Path;
use std::sync::Once;

use crate::output::OutputError;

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
        let pts = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite());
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
