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

/// How an axis is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scale {
    /// Linear.
    Linear,
    /// Logarithmic (non-positive values are skipped).
    Log,
}

/// Widens `[lo, hi]` a little (linear) or to a decade-friendly range (log) so nothing sits
/// on the frame, and makes an empty range non-empty.
fn padded(lo: f64, hi: f64, scale: Scale) -> (f64, f64) {
    match scale {
        Scale::Log if hi <= lo => (lo / 2.0, hi * 2.0),
        Scale::Log => (lo / 1.25, hi * 1.25),
        Scale::Linear if hi <= lo => (lo - 1.0, hi + 1.0),
        Scale::Linear => {
            let pad = (hi - lo) * 0.05;
            (lo - pad, hi + pad)
        }
    }
}

fn register_font() {
    REGISTER.call_once(|| {
        // the embedded file is a valid TrueType font; a failure would only lose the labels
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws `series` as lines in a 960×540 PNG at `path`, each axis linear or logarithmic.
pub fn line_chart(
    path: &Path,
    title: &str,
    (x_label, y_label): (&str, &str),
    series: &[Series],
    (x_scale, y_scale): (Scale, Scale),
) -> Result<(), PlotError> {
    register_font();
    let err = |reason: String| PlotError {
        path: path.to_path_buf(),
        reason,
    };
    let keep = |&(x, y): &(f64, f64)| {
        x.is_finite()
            && y.is_finite()
            && (x_scale == Scale::Linear || x > 0.0)
            && (y_scale == Scale::Linear || y > 0.0)
    };
    let points: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied().filter(keep))
        .collect();
    if points.is_empty() {
        return Err(err("no finite points to draw".into()));
    }
    let (x0, x1, y0, y1) = points.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), &(x, y)| (a.min(x), b.max(x), c.min(y), d.max(y)),
    );
    let (x0, x1) = if x_scale == Scale::Linear && x1 > x0 {
        (x0, x1)
    } else {
        padded(x0, x1, x_scale)
    };
    let (y0, y1) = padded(y0, y1, y_scale);
    let root = BitMapBackend::new(path, (960, 540)).into_drawing_area();
    let draw = |e: &dyn std::fmt::Display| err(e.to_string());
    root.fill(&WHITE).map_err(|e| draw(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70);
    macro_rules! draw_series {
        ($chart:expr) => {{
            let mut chart = $chart.map_err(|e| draw(&e))?;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(|e| draw(&e))?;
            for (i, s) in series.iter().enumerate() {
                let color = COLORS[i % COLORS.len()];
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
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| draw(&e))?;
        }};
    }
    match (x_scale, y_scale) {
        (Scale::Linear, Scale::Linear) => {
            draw_series!(builder.build_cartesian_2d(x0..x1, y0..y1))
        }
        (Scale::Linear, Scale::Log) => {
            draw_series!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale()))
        }
        (Scale::Log, Scale::Linear) => {
            draw_series!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1))
        }
        (Scale::Log, Scale::Log) => {
            draw_series!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale()))
        }
    }
    root.present().map_err(|e| draw(&e))?;
    Ok(())
}

/// One bar of a bar chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    /// Label under the bar.
    pub label: String,
    /// Height.
    pub value: f64,
    /// Half-length of an error bar drawn through the top (e.g. a standard deviation); 0: none.
    pub error: f64,
}

/// Draws one bar per `(label, value)` on a logarithmic value axis (values spanning decades,
/// e.g. latencies from µs to ms), each bar labelled with its value, in a 960×540 PNG.
pub fn bar_chart_log(
    path: &Path,
    title: &str,
    y_label: &str,
    bars: &[(String, f64)],
) -> Result<(), PlotError> {
    let bars: Vec<Bar> = bars
        .iter()
        .map(|(label, value)| Bar {
            label: label.clone(),
            value: *value,
            error: 0.0,
        })
        .collect();
    bar_chart(path, title, y_label, &bars, Scale::Log)
}

/// Draws `bars` from the axis (the bottom of a log axis, 0 on a linear one, so negative
/// values hang below it), each labelled with its value and with its error bar, in a 960×540
/// PNG. Bars a log axis cannot show (non-positive) and non-finite ones are left out.
pub fn bar_chart(
    path: &Path,
    title: &str,
    y_label: &str,
    bars: &[Bar],
    scale: Scale,
) -> Result<(), PlotError> {
    register_font();
    let err = |reason: String| PlotError {
        path: path.to_path_buf(),
        reason,
    };
    let bars: Vec<&Bar> = bars
        .iter()
        .filter(|b| b.value.is_finite() && (scale == Scale::Linear || b.value > 0.0))
        .collect();
    if bars.is_empty() {
        return Err(err(match scale {
            Scale::Log => "no positive values to draw".into(),
            Scale::Linear => "no finite values to draw".into(),
        }));
    }
    let error = |b: &Bar| {
        if b.error.is_finite() {
            b.error.abs()
        } else {
            0.0
        }
    };
    let lo = bars
        .iter()
        .map(|b| b.value - error(b))
        .fold(f64::INFINITY, f64::min);
    let hi = bars
        .iter()
        .map(|b| b.value + error(b))
        .fold(f64::NEG_INFINITY, f64::max);
    let (y0, y1) = match scale {
        Scale::Log => (
            bars.iter().map(|b| b.value).fold(f64::INFINITY, f64::min) / 3.0,
            hi * 3.0,
        ),
        Scale::Linear => {
            let (lo, hi) = padded(lo.min(0.0), hi.max(0.0), scale);
            (lo, hi + (hi - lo) * 0.05)
        }
    };
    let base = match scale {
        Scale::Log => y0,
        Scale::Linear => 0.0,
    };
    let root = BitMapBackend::new(path, (960, 540)).into_drawing_area();
    let draw = |e: &dyn std::fmt::Display| err(e.to_string());
    root.fill(&WHITE).map_err(|e| draw(&e))?;
    let n = bars.len();
    let builder = |root| {
        let mut b = ChartBuilder::on(root);
        b.caption(title, ("sans-serif", 24))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(70);
        b
    };
    let labels: Vec<String> = bars.iter().map(|b| b.label.clone()).collect();
    let label_at = |x: &f64| {
        let i = (x - 0.5).round();
        if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
            labels[i as usize].clone()
        } else {
            String::new()
        }
    };
    // one drawing routine for both coordinate systems (plotters types them apart)
    macro_rules! draw_bars {
        ($chart:expr, $text_y:expr) => {{
            let mut chart = $chart.map_err(|e| draw(&e))?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(n * 2 + 1)
                .x_label_formatter(&label_at)
                .y_desc(y_label)
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(|e| draw(&e))?;
            for (i, b) in bars.iter().enumerate() {
                let color = COLORS[i % COLORS.len()];
                let x = i as f64;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x + 0.15, base), (x + 0.85, b.value)],
                        color.filled(),
                    )))
                    .map_err(|e| draw(&e))?;
                let e = error(b);
                if e > 0.0 {
                    let (top, bottom) = (b.value + e, b.value - e);
                    let whisker = [
                        vec![(x + 0.5, bottom), (x + 0.5, top)],
                        vec![(x + 0.4, top), (x + 0.6, top)],
                        vec![(x + 0.4, bottom), (x + 0.6, bottom)],
                    ];
                    chart
                        .draw_series(
                            whisker
                                .into_iter()
                                .map(|l| PathElement::new(l, BLACK.stroke_width(2))),
                        )
                        .map_err(|e| draw(&e))?;
                }
                let text_y: f64 = $text_y(b.value + e);
                chart
                    .draw_series(std::iter::once(Text::new(
                        format_value(b.value),
                        (x + 0.3, text_y),
                        ("sans-serif", 14),
                    )))
                    .map_err(|e| draw(&e))?;
            }
        }};
    }
    match scale {
        Scale::Log => draw_bars!(
            builder(&root).build_cartesian_2d(0.0..n as f64, (y0..y1).log_scale()),
            |top: f64| top * 1.15
        ),
        Scale::Linear => draw_bars!(
            builder(&root).build_cartesian_2d(0.0..n as f64, y0..y1),
            |top: f64| top + (y1 - y0) * 0.04
        ),
    }
    root.present().map_err(|e| draw(&e))?;
    Ok(())
}

const COLORS: [RGBColor; 6] = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];

/// Three significant digits.
fn format_value(v: f64) -> String {
    if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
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
            ("step", "loss"),
            std::slice::from_ref(&s),
            (Scale::Linear, Scale::Log),
        )
        .expect("draws");
        let bytes = std::fs::read(&path).expect("written");
        assert!(bytes.starts_with(b"\x89PNG"), "a PNG file");
        let empty = Series {
            name: "nan".into(),
            points: vec![(1.0, f64::NAN)],
        };
        let lin = (Scale::Linear, Scale::Linear);
        let e = line_chart(&path, "t", ("x", "y"), &[empty], lin).unwrap_err();
        assert!(e.to_string().contains("no finite points"), "{e}");
    }

    #[test]
    fn draws_a_log_x_cdf_and_a_log_bar_chart() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cdf = Series {
            name: "latency".into(),
            points: (1..100)
                .map(|i| (i as f64 * 10.0, i as f64 / 100.0))
                .collect(),
        };
        let path = dir.path().join("cdf.png");
        line_chart(
            &path,
            "cdf",
            ("µs", "fraction"),
            &[cdf],
            (Scale::Log, Scale::Linear),
        )
        .expect("draws");
        assert!(
            std::fs::read(&path)
                .expect("written")
                .starts_with(b"\x89PNG")
        );
        let bars = vec![("srpo".to_string(), 3.0), ("idql".to_string(), 7000.0)];
        let path = dir.path().join("bars.png");
        bar_chart_log(&path, "p50", "µs", &bars).expect("draws");
        assert!(
            std::fs::read(&path)
                .expect("written")
                .starts_with(b"\x89PNG")
        );
        let e = bar_chart_log(&path, "p50", "µs", &[("x".into(), 0.0)]).unwrap_err();
        assert!(e.to_string().contains("no positive values"), "{e}");
        // linear, negative values and error bars (Pendulum's returns)
        let bars = [
            ("srpo", -150.0, 12.0),
            ("bc", -420.0, 80.0),
            ("awr", 0.0, 0.0),
        ]
        .map(|(label, value, error)| Bar {
            label: label.into(),
            value,
            error,
        });
        let path = dir.path().join("returns.png");
        bar_chart(&path, "return", "return", &bars, Scale::Linear).expect("draws");
        assert!(
            std::fs::read(&path)
                .expect("written")
                .starts_with(b"\x89PNG")
        );
        let nan = Bar {
            label: "x".into(),
            value: f64::NAN,
            error: 0.0,
        };
        let e = bar_chart(&path, "r", "r", &[nan], Scale::Linear).unwrap_err();
        assert!(e.to_string().contains("no finite values"), "{e}");
    }
}
