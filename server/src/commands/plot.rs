//! Reward-profile figure (like the paper's): each demo's profile over normalised time,
//! detected boundaries dashed, annotated stage endings as stars.
use std::path::Path;

use anyhow::anyhow;
use gordon_core::discovery::Discovery;
use plotters::prelude::*;
use plotters::style::register_font;

/// DejaVu Sans (Bitstream Vera licence), embedded so no system font is needed.
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

pub fn profiles(
    path: &Path,
    title: &str,
    profiles: &[Vec<f64>],
    discovery: &Discovery,
) -> anyhow::Result<()> {
    register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| anyhow!("embedded font"))?;
    let lo = profiles
        .iter()
        .flatten()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    let hi = profiles
        .iter()
        .flatten()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max);
    let pad = 0.05 * (hi - lo).max(1e-6);
    let root = BitMapBackend::new(path, (1100, 650)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 26))
        .margin(16)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0f64..1.0f64, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("normalised time")
        .y_desc("dense reward  −s·‖z − z_g‖")
        .label_style(("sans-serif", 16))
        .draw()?;
    for (k, (p, seg)) in profiles.iter().zip(&discovery.demos).enumerate() {
        let colour = Palette99::pick(k).to_rgba();
        let n = p.len().max(2) - 1;
        let at = |t: f32| p[((t as f64) * n as f64).round() as usize];
        chart.draw_series(LineSeries::new(
            p.iter().enumerate().map(|(i, v)| (i as f64 / n as f64, *v)),
            colour.stroke_width(2),
        ))?;
        for &b in &seg.boundaries {
            // Dashed vertical line.
            let steps = 40;
            for s in (0..steps).step_by(2) {
                let (y0, y1) = (
                    lo - pad + (hi - lo + 2.0 * pad) * s as f64 / steps as f64,
                    lo - pad + (hi - lo + 2.0 * pad) * (s + 1) as f64 / steps as f64,
                );
                chart.draw_series(LineSeries::new(
                    [(b as f64, y0), (b as f64, y1)],
                    colour.stroke_width(1),
                ))?;
            }
        }
        if let Some(a) = &seg.annotated {
            let star = star_points(9);
            chart.draw_series(a.iter().map(|&t| {
                EmptyElement::at((t as f64, at(t))) + Polygon::new(star.clone(), colour.filled())
            }))?;
        }
    }
    root.present()?;
    Ok(())
}

/// Vertices of a five-pointed star of radius `size` pixels around the origin.
fn star_points(size: i32) -> Vec<(i32, i32)> {
    (0..10)
        .map(|i| {
            let r = if i % 2 == 0 {
                size as f64
            } else {
                size as f64 * 0.45
            };
            let a = std::f64::consts::PI / 5.0 * i as f64 - std::f64::consts::FRAC_PI_2;
            ((r * a.cos()).round() as i32, (r * a.sin()).round() as i32)
        })
        .collect()
}
