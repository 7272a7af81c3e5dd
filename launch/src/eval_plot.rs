//! `tspose evaluate --plots DIR`: one SVG per policy, six panels (x, y, z in mm; roll, pitch,
//! yaw in degrees) of the error over time with the pose's ±3σ band.

use crate::stats::{DOFS, ErrorRow};
use plotters::prelude::*;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    pub path: String,
    pub message: String,
}

/// Errors of the valid poses (unflagged blue, flagged grey) and ±3σ (red) against time since
/// the first pose.
pub fn error_bands_svg(path: &Path, title: &str, rows: &[ErrorRow]) -> Result<(), PlotError> {
    let e = |err: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: err.to_string(),
    };
    let mut rows: Vec<&ErrorRow> = rows.iter().collect();
    rows.sort_by_key(|r| r.time_ns);
    let t0 = rows.first().map_or(0, |r| r.time_ns);
    let t_s = |r: &ErrorRow| r.time_ns.saturating_sub(t0) as f64 * 1e-9;
    let t_max = rows.last().map_or(1.0, |r| t_s(r)).max(1e-3);
    let root = SVGBackend::new(path, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let root = root
        .titled(&format!("{title}: error and ±3σ"), ("sans-serif", 22))
        .map_err(|x| e(&x))?;
    for (i, panel) in root.split_evenly((3, 2)).iter().enumerate() {
        // Column-major: x, y, z on the left, roll, pitch, yaw on the right.
        let dof = (i % 2) * 3 + i / 2;
        let (scale, unit) = if dof < 3 {
            (1e3, "mm")
        } else {
            (1f64.to_degrees(), "°")
        };
        let error = |r: &ErrorRow| r.error[dof] * scale;
        let band = |r: &ErrorRow| 3.0 * r.sigma(dof) * scale;
        let y_max = rows
            .iter()
            .flat_map(|r| [error(r).abs(), band(r)])
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max)
            .max(1e-9)
            * 1.1;
        let mut chart = ChartBuilder::on(panel)
            .caption(DOFS[dof], ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..t_max, -y_max..y_max)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(format!("error ({unit})"))
            .draw()
            .map_err(|x| e(&x))?;
        let finite_band: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| band(r).is_finite())
            .map(|r| (t_s(r), band(r)))
            .collect();
        for sign in [1.0, -1.0] {
            chart
                .draw_series(LineSeries::new(
                    finite_band.iter().map(|&(t, b)| (t, sign * b)),
                    RED.stroke_width(1),
                ))
                .map_err(|x| e(&x))?;
        }
        for (clean, colour) in [(false, RGBColor(170, 170, 170)), (true, BLUE)] {
            chart
                .draw_series(
                    rows.iter()
                        .filter(|r| r.clean == clean && error(r).is_finite())
                        .map(|r| Circle::new((t_s(r), error(r)), 1, colour.filled())),
                )
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_six_panels() {
        let rows: Vec<ErrorRow> = (0..50)
            .map(|k| {
                let mut covariance = [0.0; 36];
                for i in 0..6 {
                    covariance[6 * i + i] = 1e-8;
                }
                ErrorRow {
                    flags: 0,
                    clean: k % 5 != 0,
                    time_ns: k * 10_000_000,
                    error: [1e-4 * (k as f64).sin(); 6],
                    covariance,
                }
            })
            .collect();
        let path = std::env::temp_dir().join(format!("tspose-eval-plot-{}.svg", std::process::id()));
        error_bands_svg(&path, "test", &rows).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).ok();
        assert!(svg.contains("pitch") && svg.contains("error and"));
        error_bands_svg(&path, "empty", &[]).unwrap();
        std::fs::remove_file(&path).ok();
    }
}
