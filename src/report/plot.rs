//! PNG figures drawn with plotters' bitmap backend and an embedded font, so that no system font
//! library is needed.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER_FONT: Once = Once::new();

pub(crate) fn ensure_font() {
    REGISTER_FONT.call_once(|| {
        // The font is compiled in and known to parse; failure here is a build defect.
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("embedded DejaVuSans.ttf did not parse"));
    });
}

/// One labelled ground-plane path.
#[derive(Debug, Clone)]
pub struct PathSeries {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Drawn black and thicker (the healthy reference in Fig. 1).
    pub emphasised: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("nothing to plot")]
    Empty,
    #[error("drawing {path} failed: {message}")]
    Draw { path: String, message: String },
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(228, 26, 28),
    RGBColor(55, 126, 184),
    RGBColor(77, 175, 74),
    RGBColor(152, 78, 163),
    RGBColor(255, 127, 0),
    RGBColor(166, 86, 40),
    RGBColor(247, 129, 191),
    RGBColor(0, 160, 160),
    RGBColor(120, 120, 120),
    RGBColor(200, 180, 0),
];

/// Draws paths in the x-y ground plane with equal axis scales and a legend, into one PNG.
pub fn plot_ground_paths(path: &Path, title: &str, series: &[PathSeries]) -> Result<(), PlotError> {
    plot_ground_panels(path, &[(title.to_string(), series.to_vec())], (1000, 800))
}

/// Several ground-path panels side by side in one PNG of `size` pixels.
pub fn plot_ground_panels(
    path: &Path,
    panels: &[(String, Vec<PathSeries>)],
    size: (u32, u32),
) -> Result<(), PlotError> {
    ensure_font();
    if panels
        .iter()
        .all(|(_, s)| s.iter().all(|s| s.points.is_empty()))
    {
        return Err(PlotError::Empty);
    }
    let draw_error = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_error(&e))?;
    let areas = root.split_evenly((1, panels.len()));
    for (area, (title, series)) in areas.iter().zip(panels) {
        draw_ground_paths(area, title, series).map_err(|e| draw_error(&e))?;
    }
    root.present().map_err(|e| draw_error(&e))?;
    Ok(())
}

fn draw_ground_paths<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    series: &[PathSeries],
) -> Result<(), String> {
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .chain(std::iter::once((0.0, 0.0)))
        .collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    // Equal scales: pad the narrower axis so that 1 m looks the same both ways.
    let (width_px, height_px) = area.dim_in_pixel();
    let span = ((x1 - x0) / width_px as f64)
        .max((y1 - y0) / height_px as f64)
        .max(1e-3)
        * 1.15;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (hx, hy) = (span * width_px as f64 / 2.0, span * height_px as f64 / 2.0);
    let e = |e: &dyn std::fmt::Display| e.to_string();
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d((cx - hx)..(cx + hx), (cy - hy)..(cy + hy))
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|x| e(&x))?;
    let mut colour = 0;
    for s in series {
        let style = if s.emphasised {
            BLACK.stroke_width(4)
        } else {
            colour += 1;
            PALETTE[(colour - 1) % PALETTE.len()].stroke_width(2)
        };
        chart
            .draw_series(LineSeries::new(s.points.iter().copied(), style))
            .map_err(|x| e(&x))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        if let Some(&end) = s.points.last() {
            chart
                .draw_series(std::iter::once(Circle::new(end, 5, style.filled())))
                .map_err(|x| e(&x))?;
        }
    }
    chart
        .draw_series(std::iter::once(Circle::new((0.0, 0.0), 6, BLACK.filled())))
        .map_err(|x| e(&x))?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|x| e(&x))?;
    Ok(())
}

/// One curve with a band: mean and standard deviation at each x.
#[derive(Debug, Clone)]
pub struct CurveSeries {
    pub label: String,
    pub x: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// Mean curves with a shaded +-1 std band (the paper's Fig. 3 and 4), into one PNG.
pub fn plot_curves(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[CurveSeries],
) -> Result<(), PlotError> {
    ensure_font();
    let points = series
        .iter()
        .flat_map(|s| s.x.iter().zip(s.mean.iter().zip(&s.std)));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let mut any = false;
    for (&x, (&m, &sd)) in points {
        any = true;
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(m - sd);
        y1 = y1.max(m + sd);
    }
    if !any {
        return Err(PlotError::Empty);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.08).max(1e-3);
    let draw_error = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let root = BitMapBackend::new(path, (1000, 650)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_error(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| draw_error(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| draw_error(&e))?;
    for (i, s) in series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let mut band: Vec<(f64, f64)> =
            s.x.iter()
                .zip(s.mean.iter().zip(&s.std))
                .map(|(&x, (&m, &sd))| (x, m + sd))
                .collect();
        band.extend(
            s.x.iter()
                .zip(s.mean.iter().zip(&s.std))
                .rev()
                .map(|(&x, (&m, &sd))| (x, m - sd)),
        );
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                colour.mix(0.18).filled(),
            )))
            .map_err(|e| draw_error(&e))?;
        let style = colour.stroke_width(3);
        chart
            .draw_series(LineSeries::new(
                s.x.iter().copied().zip(s.mean.iter().copied()),
                style,
            ))
            .map_err(|e| draw_error(&e))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| draw_error(&e))?;
    root.present().map_err(|e| draw_error(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_and_rejects_empty_input() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("paths.png");
        let series = vec![
            PathSeries {
                label: "healthy".into(),
                points: vec![(0.0, 0.0), (1.0, 0.1), (2.0, 0.0)],
                emphasised: true,
            },
            PathSeries {
                label: "motor 3 dead".into(),
                points: vec![(0.0, 0.0), (0.5, 0.5)],
                emphasised: false,
            },
        ];
        plot_ground_paths(&out, "test", &series).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(matches!(
            plot_ground_paths(&out, "empty", &[]),
            Err(PlotError::Empty)
        ));
    }
}
