//! `tspose pose`: offline poses from logged raw observations.

use crate::csv_io::{float, fmt_f64, integer, read_rows};
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use tspose_model::{Calibration, PixelPoint, RawObservation, StationMeasurement, TiltReading, solve_pose};

pub const INPUT_COLUMNS: [&str; 8] = [
    "t_ns",
    "hz_rad",
    "zenith_rad",
    "slope_distance_m",
    "eta_rad",
    "theta_rad",
    "u_px",
    "v_px",
];
pub const OUTPUT_HEADER: &str = "t_ns,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad,status";

#[derive(clap::Args)]
pub struct PoseArgs {
    /// Calibration TOML (see README).
    #[arg(long)]
    calibration: PathBuf,
    /// Observations CSV: t_ns,hz_rad,zenith_rad,slope_distance_m,eta_rad,theta_rad,u_px,v_px
    #[arg(long)]
    input: PathBuf,
    /// Output CSV (default: stdout).
    #[arg(long)]
    output: Option<PathBuf>,
}

pub fn run(args: &PoseArgs) -> Result<()> {
    let cal = Calibration::load(&args.calibration)?;
    let rows = read_rows(&args.input, &INPUT_COLUMNS)?;
    let mut observations = Vec::with_capacity(rows.len());
    for (line, f) in &rows {
        let t_ns = integer(*line, "t_ns", &f[0])?;
        let x = |i: usize| float(*line, INPUT_COLUMNS[i], &f[i]);
        let observation = RawObservation {
            station: StationMeasurement {
                hz_rad: x(1)?,
                zenith_rad: x(2)?,
                slope_distance_m: x(3)?,
            },
            tilt: TiltReading {
                eta_rad: x(4)?,
                theta_rad: x(5)?,
            },
            spot: PixelPoint {
                u_px: x(6)?,
                v_px: x(7)?,
            },
        };
        // A value no instrument reports says the file is not what it claims: stop, naming it.
        if let Err(e) = observation.check_domain() {
            let text = INPUT_COLUMNS
                .iter()
                .position(|c| *c == e.field)
                .map_or_else(|| e.value.to_string(), |c| f[c].clone());
            bail!(
                "line {line}, column {}: `{text}` lies outside {}",
                e.field,
                e.domain
            );
        }
        observations.push((t_ns, observation));
    }
    let out: Box<dyn Write> = match &args.output {
        Some(p) => {
            Box::new(std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?)
        }
        None => Box::new(std::io::stdout().lock()),
    };
    let mut out = std::io::BufWriter::new(out);
    writeln!(out, "{OUTPUT_HEADER}")?;
    let mut failed: BTreeMap<&'static str, usize> = BTreeMap::new();
    for (t_ns, obs) in &observations {
        match solve_pose(obs, &cal) {
            Ok(p) => {
                let values = [
                    p.position_m.x,
                    p.position_m.y,
                    p.position_m.z,
                    p.roll_rad,
                    p.pitch_rad,
                    p.yaw_rad,
                ];
                writeln!(out, "{t_ns},{},ok", values.map(fmt_f64).join(","))?
            }
            Err(e) => {
                *failed.entry(e.short_name()).or_default() += 1;
                tracing::debug!(t_ns, "no pose: {e}");
                writeln!(out, "{t_ns},NaN,NaN,NaN,NaN,NaN,NaN,{}", e.short_name())?
            }
        }
    }
    out.flush()?;
    let rows = observations.len();
    let n_failed: usize = failed.values().sum();
    let statuses = failed
        .iter()
        .map(|(status, n)| format!("{status}: {n}"))
        .collect::<Vec<_>>()
        .join(", ");
    if rows > 0 && n_failed == rows {
        // Nothing computed: a wrong calibration or wrong units, not a run to pass on.
        bail!("no row gave a pose ({statuses}); the poses CSV lists each row's status");
    }
    if n_failed > 0 {
        tracing::warn!("{n_failed} of {rows} rows have no pose ({statuses})");
    } else {
        tracing::info!(rows, "poses written");
    }
    Ok(())
}
