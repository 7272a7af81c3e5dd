//! The level-I residual plot: one arrow per table position over the image, from the model
//! spot towards the observed one, scaled up by a stated factor.

use crate::data::RotaryRow;
use crate::report::Report;
use plotters::prelude::*;
use tspose_model::CameraIntrinsics;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("the report has {residuals} residuals for {rows} rows")]
    Mismatch { residuals: usize, rows: usize },
    #[error("cannot draw the plot: {0}")]
    Draw(String),
}

fn draw_error<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

/// The largest 1-2-5 number not above `x` (> 0).
fn nice_floor(x: f64) -> f64 {
    let decade = 10f64.powf(x.log10().floor());
    let mantissa = x / decade;
    let nice = if mantissa >= 5.0 {
        5.0
    } else if mantissa >= 2.0 {
        2.0
    } else {
        1.0
    };
    nice * decade
}

/// A 1-2-5 scale that draws the RMS residual about `target_px` long.
pub fn auto_scale(rms_px: f64, target_px: f64) -> f64 {
    if !(rms_px > 0.0) {
        return 1.0;
    }
    nice_floor(target_px / rms_px)
}

/// SVG of the level-I residuals (observed − model) of `report` over `camera`'s image, arrows
/// multiplied by `scale` (default: [`auto_scale`] to 4 % of the image width); rejected rows red.
pub fn plot_residuals_svg(
    rows: &[RotaryRow],
    report: &Report,
    camera: &CameraIntrinsics,
    scale: Option<f64>,
) -> Result<String, PlotError> {
    if report.residuals.len() != rows.len() {
        return Err(PlotError::Mismatch {
            residuals: report.residuals.len(),
            rows: rows.len(),
        });
    }
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let rms = report.rms_px.unwrap_or(0.0);
    let scale = scale.unwrap_or_else(|| auto_scale(rms, 0.04 * w));
    let legend_px = if rms > 0.0 {
        nice_floor(rms)
    } else {
        0.04 * w / scale
    };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 780)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let title = format!(
            "Level I residuals (observed − model) × {scale}: RMS {rms:.3} px, {} used, {} rejected (red)",
            report.n_used, report.n_rejected
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-0.5..w - 0.5, h - 0.5..-0.5)
            .map_err(draw_error)?;
        chart
            .configure_mesh()
            .x_desc("u (px)")
            .y_desc("v (px)")
            .light_line_style(WHITE)
            .x_label_formatter(&|u| format!("{u:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(draw_error)?;
        let arrow = |base: (f64, f64), d: (f64, f64), colour: RGBColor| {
            let tip = (base.0 + d.0, base.1 + d.1);
            let length = d.0.hypot(d.1);
            let mut parts = vec![PathElement::new(vec![base, tip], colour.stroke_width(1))];
            if length > 0.0 {
                let head = (0.3 * length).min(0.012 * w);
                let (ux, uy) = (d.0 / length, d.1 / length);
                for side in [-1.0, 1.0] {
                    let (c, s) = (0.93f64, 0.36f64 * side);
                    let back = (-(ux * c - uy * s) * head, -(ux * s + uy * c) * head);
                    parts.push(PathElement::new(
                        vec![tip, (tip.0 + back.0, tip.1 + back.1)],
                        colour.stroke_width(1),
                    ));
                }
            }
            parts
        };
        let rejected: std::collections::HashSet<usize> = report.rejected.iter().copied().collect();
        let mut elements = Vec::new();
        let mut bases = Vec::new();
        for (i, (row, r)) in rows.iter().zip(&report.residuals).enumerate() {
            let (du, dv) = (r[0], r[1]);
            let base = (row.spot.u_px - du, row.spot.v_px - dv);
            let colour = if rejected.contains(&i) { RED } else { BLUE };
            elements.extend(arrow(base, (scale * du, scale * dv), colour));
            bases.push((base, colour));
        }
        chart.draw_series(elements).map_err(draw_error)?;
        chart
            .draw_series(
                bases
                    .iter()
                    .map(|(b, colour)| Circle::new(*b, 2, colour.filled())),
            )
            .map_err(draw_error)?;
        let legend_base = (0.04 * w, 0.96 * h);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(0.02 * w, 0.91 * h), (0.36 * w, 0.985 * h)],
                WHITE.mix(0.85).filled(),
            )))
            .map_err(draw_error)?;
        chart
            .draw_series(arrow(legend_base, (legend_px * scale, 0.0), BLACK))
            .map_err(draw_error)?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{legend_px} px residual (arrow scale × {scale})"),
                (legend_base.0, legend_base.1 - 0.025 * h),
                ("sans-serif", 13).into_font(),
            )))
            .map_err(draw_error)?;
        root.present().map_err(draw_error)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{CameraOptions, TableOrientation, calibrate_camera};
    use crate::sim::{RotaryNoise, RotaryTableTruth, simulate_rotary_table};
    use tspose_model::Calibration;

    #[test]
    fn scales_are_one_two_five() {
        assert_eq!(auto_scale(0.25, 51.2), 200.0);
        assert_eq!(auto_scale(0.01, 51.2), 5000.0);
        assert_eq!(auto_scale(3.0, 51.2), 10.0);
        assert_eq!(auto_scale(0.0, 51.2), 1.0);
    }

    #[test]
    fn draws_every_row_and_states_the_scale() {
        let rows = simulate_rotary_table(&RotaryTableTruth::default(), &RotaryNoise::default(), 2);
        let (cal, report) = calibrate_camera(
            &rows,
            &Calibration::ideal(),
            TableOrientation::upright(),
            &CameraOptions::default(),
        )
        .unwrap();
        let svg = plot_residuals_svg(&rows, &report, cal.camera(), None).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        let scale = auto_scale(report.rms_px.unwrap(), 0.04 * 1280.0);
        assert!((50.0..=500.0).contains(&scale), "{scale}");
        assert!(svg.contains(&format!("× {scale}:")), "scale stated");
        assert!(svg.matches("<circle").count() >= rows.len());
        let short = Report {
            residuals: vec![],
            ..report
        };
        assert!(plot_residuals_svg(&rows, &short, cal.camera(), None).is_err());
    }
}
