//! SVG plots of the Monte Carlo results (fig 7 curve, fig 6 heat map).

use crate::montecarlo::{InclinometerCell, SpotPoint};
use plotters::prelude::*;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    pub path: String,
    pub message: String,
}

fn plot_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Fig 7: yaw σ against spot σ, with the small-angle model σ_yaw = σ_px / a_x.
pub fn spot_curve_svg(path: &Path, points: &[SpotPoint], ax_px: f64) -> Result<(), PlotError> {
    let e = plot_err(path);
    let root = SVGBackend::new(path, (800, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let x_max = points.iter().map(|p| p.sigma_px).fold(0.0, f64::max).max(1e-9) * 1.05;
    let y_max = points
        .iter()
        .map(|p| p.summary.yaw_sigma_deg)
        .filter(|v| v.is_finite())
        .fold((x_max / ax_px).to_degrees(), f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption("Yaw uncertainty from spot noise (fig 7)", ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(0.0..x_max, 0.0..y_max)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("spot noise σ per axis (px)")
        .y_desc("yaw σ (°)")
        .draw()
        .map_err(&e)?;
    chart
        .draw_series(LineSeries::new(
            [(0.0, 0.0), (x_max, (x_max / ax_px).to_degrees())],
            BLUE.stroke_width(1),
        ))
        .map_err(&e)?
        .label("model σ/a_x")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
    let measured: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.summary.yaw_sigma_deg.is_finite())
        .map(|p| (p.sigma_px, p.summary.yaw_sigma_deg))
        .collect();
    chart
        .draw_series(LineSeries::new(measured.clone(), RED.stroke_width(2)))
        .map_err(&e)?;
    chart
        .draw_series(
            measured
                .iter()
                .map(|&(x, y)| Circle::new((x, y), 4, RED.filled())),
        )
        .map_err(&e)?
        .label("Monte Carlo")
        .legend(|(x, y)| Circle::new((x + 10, y), 4, RED.filled()));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

/// Fig 6: heat map of yaw σ over roll × pitch.
pub fn inclinometer_heatmap_svg(path: &Path, cells: &[InclinometerCell]) -> Result<(), PlotError> {
    let e = plot_err(path);
    let mut rolls: Vec<f64> = cells.iter().map(|c| c.roll_deg).collect();
    let mut pitches: Vec<f64> = cells.iter().map(|c| c.pitch_deg).collect();
    for v in [&mut rolls, &mut pitches] {
        v.sort_by(f64::total_cmp);
        v.dedup();
    }
    let half = |v: &[f64]| {
        if v.len() > 1 {
            (v[1] - v[0]).abs() / 2.0
        } else {
            0.5
        }
    };
    let (hr, hp) = (half(&rolls), half(&pitches));
    let (r0, r1) = (rolls[0] - hr, rolls[rolls.len() - 1] + hr);
    let (p0, p1) = (pitches[0] - hp, pitches[pitches.len() - 1] + hp);
    let max = cells
        .iter()
        .map(|c| c.summary.yaw_sigma_deg)
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
        .max(1e-12);

    let root = SVGBackend::new(path, (900, 720)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let (main, bar) = root.split_horizontally(780);
    let mut chart = ChartBuilder::on(&main)
        .caption(
            "Yaw uncertainty from inclinometer noise (fig 6)",
            ("sans-serif", 22),
        )
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(56)
        .build_cartesian_2d(r0..r1, p0..p1)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("roll (°)")
        .y_desc("pitch (°)")
        .draw()
        .map_err(&e)?;
    chart
        .draw_series(cells.iter().map(|c| {
            let v = c.summary.yaw_sigma_deg;
            let color = if v.is_finite() {
                ViridisRGB::get_color(v / max)
            } else {
                RGBColor(200, 200, 200)
            };
            Rectangle::new(
                [
                    (c.roll_deg - hr, c.pitch_deg - hp),
                    (c.roll_deg + hr, c.pitch_deg + hp),
                ],
                color.filled(),
            )
        }))
        .map_err(&e)?;
    let mut scale = ChartBuilder::on(&bar)
        .margin_top(50)
        .margin_bottom(64)
        .y_label_area_size(70)
        .caption("yaw σ (°)", ("sans-serif", 14))
        .build_cartesian_2d(0.0..1.0, 0.0..max)
        .map_err(&e)?;
    scale
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_label_formatter(&|v| format!("{v:.5}"))
        .draw()
        .map_err(&e)?;
    let steps = 100;
    scale
        .draw_series((0..steps).map(|i| {
            let (a, b) = (max * i as f64 / steps as f64, max * (i + 1) as f64 / steps as f64);
            Rectangle::new(
                [(0.0, a), (1.0, b)],
                ViridisRGB::get_color((a + b) / 2.0 / max).filled(),
            )
        }))
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::montecarlo::McSummary;

    fn summary(s: f64) -> McSummary {
        McSummary {
            yaw_sigma_deg: s,
            yaw_mean_deg: 0.0,
            ok: 10,
            failed: 0,
        }
    }

    #[test]
    fn writes_svg_files() {
        let dir = std::env::temp_dir().join(format!("tspose-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pts: Vec<SpotPoint> = [0.1, 0.5, 1.0]
            .iter()
            .map(|&s| SpotPoint {
                sigma_px: s,
                summary: summary(s * 0.012),
            })
            .collect();
        let f7 = dir.join("fig7.svg");
        spot_curve_svg(&f7, &pts, 4716.98).unwrap();
        let cells: Vec<InclinometerCell> = (-2..=2)
            .flat_map(|r| (-2..=2).map(move |p| (r, p)))
            .map(|(r, p)| InclinometerCell {
                roll_deg: r as f64,
                pitch_deg: p as f64,
                summary: summary((p as f64).abs() * 1e-4),
            })
            .collect();
        let f6 = dir.join("fig6.svg");
        inclinometer_heatmap_svg(&f6, &cells).unwrap();
        for f in [f7, f6] {
            let text = std::fs::read_to_string(&f).unwrap();
            assert!(
                text.starts_with("<svg") && text.contains("yaw σ"),
                "{}",
                &text[..100.min(text.len())]
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
