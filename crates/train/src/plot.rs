//! The loss curve (and validation MAE) of a run as a small SVG, redrawn from
//! `metrics.jsonl` at every validation and at the end.

use std::path::Path;

use crate::error::TrainError;

const W: f64 = 640.0;
const H: f64 = 360.0;
const PAD: f64 = 48.0;

fn polyline(points: &[(f64, f64)], (x0, x1): (f64, f64), (y0, y1): (f64, f64), colour: &str) -> String {
    let sx = |x: f64| PAD + (x - x0) / (x1 - x0).max(1e-12) * (W - 2.0 * PAD);
    let sy = |y: f64| H - PAD - (y - y0) / (y1 - y0).max(1e-12) * (H - 2.0 * PAD);
    let pts: Vec<String> = points.iter().map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y))).collect();
    format!("<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" points=\"{}\"/>\n", pts.join(" "))
}

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)))
}

fn header(title: &str) -> String {
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <rect x=\"{PAD}\" y=\"{PAD}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#888\"/>\n\
         <text x=\"{PAD}\" y=\"20\">{title}</text>\n",
        W - 2.0 * PAD,
        H - 2.0 * PAD
    )
}

/// Whole or not at all: the curve is rewritten while a run may be stopped.
fn write(out: &Path, svg: String) -> Result<(), TrainError> {
    Ok(ramdepth_data::error::write_bytes(out, svg.as_bytes())?)
}

/// One line of a chart: label, colour and (x, y) points.
pub type Series<'a> = (&'a str, &'a str, Vec<(f64, f64)>);

/// Several series on shared axes (e.g. error against number of views),
/// each `(label, colour, points)`, with the axis ranges printed.
pub fn line_chart(title: &str, x_label: &str, series: &[Series], out: &Path) -> Result<(), TrainError> {
    let xs = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.0)));
    let ys = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.1)));
    let (xs, ys) = if xs.0.is_finite() { (xs, ys) } else { ((0.0, 1.0), (0.0, 1.0)) };
    let mut svg = header(title);
    for (i, (label, colour, points)) in series.iter().enumerate() {
        svg += &polyline(points, xs, ys, colour);
        svg += &format!("<text x=\"{}\" y=\"{}\" fill=\"{colour}\">{label}</text>\n", PAD + 8.0, PAD + 16.0 * (i + 1) as f64);
    }
    svg += &format!("<text x=\"4\" y=\"{}\">{:.3}</text><text x=\"4\" y=\"{}\">{:.3}</text>\n", PAD + 4.0, ys.1, H - PAD, ys.0);
    svg += &format!(
        "<text x=\"{PAD}\" y=\"{}\">{:.0}</text><text x=\"{}\" y=\"{}\">{:.0}</text><text x=\"{}\" y=\"{}\">{x_label}</text>\n",
        H - PAD + 16.0,
        xs.0,
        W - PAD - 16.0,
        H - PAD + 16.0,
        xs.1,
        W / 2.0 - 30.0,
        H - PAD + 16.0
    );
    svg += "</svg>\n";
    write(out, svg)
}

/// Reads the JSONL log and writes the SVG: training loss (blue, left
/// scale) and validation MAE (orange, right scale) against the step.
pub fn plot_curves(log: &Path, out: &Path) -> Result<(), TrainError> {
    let text = std::fs::read_to_string(log).map_err(TrainError::io("reading", log))?;
    let (mut loss, mut mae, mut foreign) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let step = v["step"].as_f64().unwrap_or(0.0);
        if let Some(l) = v["loss"].as_f64() {
            loss.push((step, l));
        }
        if let Some(m) = v["val"]["mae"].as_f64() {
            mae.push((step, m));
        }
        if let Some(m) = v["val_foreign"]["mae"].as_f64() {
            foreign.push((step, m));
        }
    }
    let xs = range(loss.iter().chain(&mae).map(|p| p.0));
    let xs = if xs.0.is_finite() { xs } else { (0.0, 1.0) };
    let title = if foreign.is_empty() { "" } else { ", with foreign sources (green)" };
    let mut svg = header(&format!("training loss (blue) and validation MAE (orange{title}) by step {:.0}–{:.0}", xs.0, xs.1));
    // Validation with true and with foreign sources share one scale.
    let val_range = range(mae.iter().chain(&foreign).map(|p| p.1));
    for (series, colour, label_x) in [(&loss, "#1f77b4", 4.0), (&mae, "#ff7f0e", W - PAD + 4.0), (&foreign, "#2ca02c", W - PAD + 4.0)] {
        if series.is_empty() {
            continue;
        }
        let ys = if colour == "#1f77b4" { range(series.iter().map(|p| p.1)) } else { val_range };
        svg += &polyline(series, xs, ys, colour);
        svg += &format!("<text x=\"{label_x}\" y=\"{}\" fill=\"{colour}\">{:.3}</text>\n", PAD + 4.0, ys.1);
        svg += &format!("<text x=\"{label_x}\" y=\"{}\" fill=\"{colour}\">{:.3}</text>\n", H - PAD, ys.0);
    }
    svg += "</svg>\n";
    write(out, svg)
}
