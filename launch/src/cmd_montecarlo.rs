//! `tspose montecarlo spot|inclinometer`: the section 5.1 simulations.

use crate::csv_io::fmt_f64;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::PathBuf;
use tspose_analysis::{inclinometer_yaw_sigma, parse_list, plot, spot_yaw_sigma};
use tspose_model::Calibration;

#[derive(clap::Subcommand)]
pub enum MontecarloCommand {
    /// Yaw σ against spot noise (fig 7): CSV sigma_px,yaw_sigma_deg.
    Spot {
        /// Spot noise σ per image axis, px: `a,b,c` or `start:stop:step`.
        #[arg(long, allow_hyphen_values = true)]
        sigma_px: String,
        #[arg(long, default_value_t = 1000)]
        trials: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the curve as SVG.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Yaw σ over roll × pitch from inclinometer noise (fig 6): CSV roll_deg,pitch_deg,yaw_sigma_deg.
    Inclinometer {
        #[arg(long, allow_hyphen_values = true)]
        pitch_deg: String,
        #[arg(long, allow_hyphen_values = true)]
        roll_deg: String,
        /// Noise σ on each inclinometer axis, degrees.
        #[arg(long, default_value_t = 0.005)]
        sigma_deg: f64,
        #[arg(long, default_value_t = 1000)]
        trials: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the heat map as SVG.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
}

fn list(name: &str, text: &str) -> Result<Vec<f64>> {
    parse_list(text).with_context(|| format!("--{name}"))
}

pub fn run(cmd: &MontecarloCommand) -> Result<()> {
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    match cmd {
        MontecarloCommand::Spot {
            sigma_px,
            trials,
            seed,
            plot: svg,
        } => {
            let sigmas = list("sigma-px", sigma_px)?;
            anyhow::ensure!(*trials >= 2, "--trials must be at least 2");
            let points = spot_yaw_sigma(&sigmas, *trials, *seed);
            writeln!(out, "sigma_px,yaw_sigma_deg")?;
            for p in &points {
                writeln!(
                    out,
                    "{},{}",
                    fmt_f64(p.sigma_px),
                    fmt_f64(p.summary.yaw_sigma_deg)
                )?;
            }
            let failed: usize = points.iter().map(|p| p.summary.failed).sum();
            eprintln!(
                "montecarlo spot: {} trials, {failed} failed",
                points.len() * trials
            );
            if let Some(path) = svg {
                plot::spot_curve_svg(path, &points, Calibration::ideal().camera().ax_px)?;
                eprintln!("plot written to {}", path.display());
            }
        }
        MontecarloCommand::Inclinometer {
            pitch_deg,
            roll_deg,
            sigma_deg,
            trials,
            seed,
            plot: svg,
        } => {
            let pitches = list("pitch-deg", pitch_deg)?;
            let rolls = list("roll-deg", roll_deg)?;
            anyhow::ensure!(*trials >= 2, "--trials must be at least 2");
            anyhow::ensure!(
                sigma_deg.is_finite() && *sigma_deg >= 0.0,
                "--sigma-deg must be a non-negative number"
            );
            let bar = ProgressBar::new((pitches.len() * rolls.len()) as u64).with_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} cells, {eta} left")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let cells = inclinometer_yaw_sigma(&rolls, &pitches, *sigma_deg, *trials, *seed, &|| bar.inc(1));
            bar.finish_and_clear();
            writeln!(out, "roll_deg,pitch_deg,yaw_sigma_deg")?;
            for c in &cells {
                writeln!(
                    out,
                    "{},{},{}",
                    fmt_f64(c.roll_deg),
                    fmt_f64(c.pitch_deg),
                    fmt_f64(c.summary.yaw_sigma_deg)
                )?;
            }
            let failed: usize = cells.iter().map(|c| c.summary.failed).sum();
            eprintln!(
                "montecarlo inclinometer: {} trials, {failed} failed",
                cells.len() * trials
            );
            if let Some(path) = svg {
                plot::inclinometer_heatmap_svg(path, &cells)?;
                eprintln!("plot written to {}", path.display());
            }
        }
    }
    out.flush()?;
    Ok(())
}
