//! PNG charts drawn with plotters' bitmap backend and an embedded DejaVu Sans (through
//! `ab_glyph`), so no fontconfig/freetype is needed on the machine that draws them.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// Why a chart could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct PlotError {
    /// The image that was being written.
    pub path: PathBuf,
    /// What went wrong.
    pub reason: String,
}

/// One named line of points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// `(x, y)` points in x order; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

/// How the y axis is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YScale {
    /// Linear.
    Linear,
    /// Logarithmic (non-positive values are skipped).
    Log,
}

fn register_font() {
    REGISTER.call_once(|| {
        // the embedded file is a valid TrueType font; a failure would only lose the labels
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws `series` as lines in a `width × height` PNG at `path`.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    y_scale: YScale,
) -> Result<(), PlotError> {
    register_font();
    let err = |reason: String| PlotError {
        path: path.to_path_buf(),
        reason,
    };
    let keep = |&(x, y): &(f64, f64)| {
        x.is_finite() && y.is_finite() && (y_scale == YScale::Linear || y > 0.0)
    };
    let points: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied().filter(keep))
        .collect();
    if points.is_empty() {
        return Err(err("no finite points to draw".into()));
    }
    let (mut x0, mut x1, mut y0, mut y1) = points.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), &(x, y)| (a.min(x), b.max(x), c.min(y), d.max(y)),
    );
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        (y0, y1) = if y_scale == YScale::Log {
            (y0 / 2.0, y1 * 2.0)
        } else {
            (y0 - 1.0, y1 + 1.0)
        };
    } else if y_scale == YScale::Linear {
        let pad = (y1 - y0) * 0.05;
        (y0, y1) = (y0 - pad, y1 + pad);
    }
    x0 = x0.min(x1);
    let root = BitMapBackend::new(path, (960, 540)).into_drawing_area();
    let draw = |e: &dyn std::fmt::Display| err(e.to_string());
    root.fill(&WHITE).map_err(|e| draw(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70);
    let colors = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    macro_rules! draw_series {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(|e| draw(&e))?;
            for (i, s) in series.iter().enumerate() {
                let color = colors[i % colors.len()];
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied().filter(keep),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| draw(&e))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| draw(&e))?;
        }};
    }
    match y_scale {
        YScale::Linear => draw_series!(
            builder
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| draw(&e))?
        ),
        YScale::Log => draw_series!(
            builder
                .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                .map_err(|e| draw(&e))?
        ),
    }
    root.present().map_err(|e| draw(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_and_refuses_empty_data() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("loss.png");
        let s = Series {
            name: "loss".into(),
            points: (1..100).map(|i| (i as f64, 1.0 / i as f64)).collect(),
        };
        line_chart(
            &path,
            "loss",
            "step",
            "loss",
            std::slice::from_ref(&s),
            YScale::Log,
        )
        .expect("draws");
        let bytes = std::fs::read(&path).expect("written");
        assert!(bytes.starts_with(b"\x89PNG"), "a PNG file");
        let empty = Series {
            name: "nan".into(),
            points: vec![(1.0, f64::NAN)],
        };
        let e = line_chart(&path, "t", "x", "y", &[empty], YScale::Linear).unwrap_err();
        assert!(e.to_string().contains("no finite points"), "{e}");
    }
}
