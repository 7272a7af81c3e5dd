//! The `tspose calibrate camera|mount|verify` and `tspose sim rotary-table|rigid-body`
//! commands: argument structs (clap derive) and one `run_*` function each that does the whole
//! command. Logs go through `tracing`; the fit's run time is printed on stderr; stdout carries
//! only the CSV of `verify`.

use crate::camera::{CameraOptions, RotaryTableSetup, TableOrientation, calibrate_camera};
use crate::data::{read_rigid_file, read_rotary_file, write_rigid, write_rotary};
use crate::mount::{InstrumentNoise, MountOptions, Weighting, calibrate_mount};
use crate::plot::plot_residuals_svg;
use crate::report::Report;
use crate::sim::{
    CALIBRATION_STREAM, RigidBodyScene, RotaryNoise, RotaryTableTruth, VERIFICATION_STREAM,
    default_reference_point, default_rigid_truth, simulate_rigid_body, simulate_rotary_table,
};
use crate::verify::{verify, write_verification};
use anyhow::{Context, Result, bail};
use nalgebra::Vector3;
use std::io::Write;
use std::path::{Path, PathBuf};
use tspose_model::Calibration;

/// Three comma-separated numbers, e.g. `0,0,-90`.
fn parse_triple(text: &str) -> Result<[f64; 3], String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{text}`: {e}"))?;
    match values.as_slice() {
        [a, b, c] if values.iter().all(|v| v.is_finite()) => Ok([*a, *b, *c]),
        _ => Err(format!("`{text}`: expected three finite numbers a,b,c")),
    }
}

/// The instrument noise: what level II starts from (or, `--fixed-noise`, weights by) and
/// what the rigid-body simulator adds.
#[derive(Debug, Clone, clap::Args)]
pub struct NoiseArgs {
    /// Station angle σ, each of Hz and V (″).
    #[arg(long, default_value_t = 1.0)]
    pub station_angle_arcsec: f64,
    /// Station distance σ, constant part (mm).
    #[arg(long, default_value_t = 1.0)]
    pub distance_mm: f64,
    /// Station distance σ, proportional part (ppm).
    #[arg(long, default_value_t = 1.5)]
    pub distance_ppm: f64,
    /// Inclinometer σ per axis (°).
    #[arg(long, default_value_t = 0.005)]
    pub tilt_sigma_deg: f64,
    /// Spot σ per image axis (px).
    #[arg(long, default_value_t = 0.17)]
    pub spot_sigma_px: f64,
}

impl NoiseArgs {
    pub fn noise(&self) -> InstrumentNoise {
        InstrumentNoise {
            station_angle_arcsec: self.station_angle_arcsec,
            distance_mm: self.distance_mm,
            distance_ppm: self.distance_ppm,
            tilt_deg: self.tilt_sigma_deg,
            spot_px: self.spot_sigma_px,
        }
    }
}

/// Level I: camera intrinsics from a rotary-table scan (section 4.1).
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    /// ROTARY.csv: psi_deg,phi_deg,u_px,v_px (ψ about X_R, φ about Y_R, eq 12).
    #[arg(long)]
    pub input: PathBuf,
    /// The calibration written: the fitted [camera] and the other sections of --initial.
    #[arg(long)]
    pub output: PathBuf,
    /// Start camera and the sections to keep (default: the ideal camera and mount).
    #[arg(long)]
    pub initial: Option<PathBuf>,
    /// Start R_CR as θx,θy,θz in degrees, eq 5 order (default 0,0,-90: camera upright).
    #[arg(long, value_parser = parse_triple, allow_hyphen_values = true, value_name = "θx,θy,θz")]
    pub initial_table_deg: Option<[f64; 3]>,
    /// Write the fit report (JSON).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write the residual plot (SVG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Keep every row (no iterative 3σ rejection).
    #[arg(long)]
    pub no_reject: bool,
}

/// Level II: camera-to-inclinometer rotation and reference point from a rigid bar (4.2).
#[derive(Debug, Clone, clap::Args)]
pub struct MountArgs {
    /// RIGID.csv: hz_rad,zenith_rad,slope_distance_m,ref_hz_rad,ref_zenith_rad,
    /// ref_slope_distance_m,eta_rad,theta_rad,u_px,v_px.
    #[arg(long)]
    pub input: PathBuf,
    /// The calibration whose [camera] (level I) is used.
    #[arg(long)]
    pub calibration: PathBuf,
    /// The calibration written: fitted [camera_to_sensor] and [reference_point], the rest kept.
    #[arg(long)]
    pub output: PathBuf,
    /// Write the fit report (JSON).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Keep every pose (no iterative 3σ rejection).
    #[arg(long)]
    pub no_reject: bool,
    /// Plain eq 25 without the per-pose noise weighting (its σ are not honest).
    #[arg(long, conflicts_with = "fixed_noise")]
    pub unweighted: bool,
    /// Weight by the noise given (flags below) as it is, without estimating its variance
    /// components from the residuals (the default estimates them, starting from it).
    #[arg(long)]
    pub fixed_noise: bool,
    #[command(flatten)]
    pub noise: NoiseArgs,
}

/// Section 5.4: reference-point deviations of a calibration on independent poses.
#[derive(Debug, Clone, clap::Args)]
pub struct VerifyArgs {
    /// VERIFY.csv (the columns of RIGID.csv).
    #[arg(long)]
    pub input: PathBuf,
    /// The calibration to verify; must hold [reference_point].
    #[arg(long)]
    pub calibration: PathBuf,
    /// Also the means with the ideal mount, and with the ideal camera and mount.
    #[arg(long)]
    pub ablation: bool,
}

/// Simulated level-I data: the 15 × 13 scan of section 5.2.
#[derive(Debug, Clone, clap::Args)]
pub struct RotaryTableArgs {
    #[arg(long)]
    pub output: PathBuf,
    /// The true camera (default: table 2 means).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the truth used (a calibration file; the table set-up in its comments).
    #[arg(long)]
    pub truth_output: Option<PathBuf>,
    /// Spot noise σ per image axis (px).
    #[arg(long, default_value_t = 0.17)]
    pub noise_px: f64,
    /// Table positioning σ per axis (″).
    #[arg(long, default_value_t = 3.0)]
    pub table_noise_arcsec: f64,
    /// True R_CR as θx,θy,θz in degrees (default 0.35,-0.25,-90.3).
    #[arg(long, value_parser = parse_triple, allow_hyphen_values = true, value_name = "θx,θy,θz")]
    pub table_deg: Option<[f64; 3]>,
    /// True ᴿv0 (normalised; default 0.0037,0.0078,1).
    #[arg(long, value_parser = parse_triple, allow_hyphen_values = true, value_name = "x,y,z")]
    pub beam: Option<[f64; 3]>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Simulated level-II data: a 1.6 m bar, 8–40 m away, roll ±8°, pitch ±4°.
#[derive(Debug, Clone, clap::Args)]
pub struct RigidBodyArgs {
    /// Calibration poses.
    #[arg(long)]
    pub poses: usize,
    #[arg(long)]
    pub output: PathBuf,
    /// Independent verification poses, written to --verify-output.
    #[arg(long, requires = "verify_output")]
    pub verify: Option<usize>,
    #[arg(long, requires = "verify")]
    pub verify_output: Option<PathBuf>,
    /// The true calibration (default: tables 2 and 3 means, ˢp_r = (0.021, −1.598, 0.043) m).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the truth used.
    #[arg(long)]
    pub truth_output: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub noise: NoiseArgs,
}

fn load(path: &Path) -> Result<Calibration> {
    Calibration::load(path).with_context(|| format!("loading {}", path.display()))
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn create(path: &Path) -> Result<std::io::BufWriter<std::fs::File>> {
    Ok(std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    ))
}

fn log_report(level: &str, report: &Report) {
    for (name, e) in &report.parameters {
        tracing::info!("{level}: {name} = {} ± {}", e.value, e.sigma);
    }
    if !report.rejected.is_empty() {
        tracing::warn!("{level}: rejected rows (0-based) {:?}", report.rejected);
    }
    if !report.converged {
        tracing::warn!("{level}: Levenberg–Marquardt did not report convergence");
    }
    if let Some(px) = report.pixel_sigma_px {
        eprintln!("{level}: estimated pixel σ {px:.4} px per image axis");
    }
    if let Some(noise) = &report.noise {
        let what = if noise.estimated {
            format!(
                "estimated ({} iterations{})",
                noise.iterations,
                if noise.converged { "" } else { ", not converged" }
            )
        } else {
            "assumed (fixed)".into()
        };
        eprintln!(
            "{level}: instrument noise {what}; distance at the median {:.2} m",
            noise.median_distance_m
        );
        for g in &noise.groups {
            let sigma = match g.sigma_uncertainty {
                Some(u) => format!("{:.4} ± {:.4}", g.sigma, u),
                None => format!("{:.4} (assumed)", g.sigma),
            };
            eprintln!(
                "  {:<17} σ {sigma} {} (assumed {:.4}, redundancy {:.1})",
                g.group, g.unit, g.assumed_sigma, g.redundancy
            );
            if let Some(m) = &g.message {
                let hint = if g.group == "spot" {
                    " (level I's pixel_sigma_px is the data's estimate of it: --spot-sigma-px)"
                } else {
                    ""
                };
                tracing::warn!("{level}: noise group {}: {m}; kept its assumed σ{hint}", g.group);
            }
        }
    }
    let rms = match (report.rms_px, report.rms_mm) {
        (Some(px), _) => format!("RMS {px:.4} px"),
        (_, Some(mm)) => format!("RMS {mm:.4} mm"),
        _ => String::new(),
    };
    eprintln!(
        "{level}: fit in {:.1} ms, {} iterations, {rms}, s = {:.4}, {} used, {} rejected",
        report.fit_time_s * 1e3,
        report.iterations,
        report.sigma0,
        report.n_used,
        report.n_rejected
    );
}

pub fn run_camera(args: &CameraArgs) -> Result<()> {
    let rows = read_rotary_file(&args.input)?;
    let initial = match &args.initial {
        Some(path) => load(path)?,
        None => Calibration::ideal(),
    };
    let table = args
        .initial_table_deg
        .map_or_else(TableOrientation::upright, |[x, y, z]| TableOrientation {
            theta_x_deg: x,
            theta_y_deg: y,
            theta_z_deg: z,
        });
    let options = CameraOptions {
        reject_outliers: !args.no_reject,
        ..CameraOptions::default()
    };
    let (calibration, report) = calibrate_camera(&rows, &initial, table, &options)
        .with_context(|| format!("level I on {}", args.input.display()))?;
    log_report("level I", &report);
    write_file(&args.output, &calibration.to_toml_string())?;
    if let Some(path) = &args.report {
        write_file(path, &report.to_json_pretty())?;
    }
    if let Some(path) = &args.plot {
        write_file(
            path,
            &plot_residuals_svg(&rows, &report, calibration.camera(), None)?,
        )?;
    }
    Ok(())
}

pub fn run_mount(args: &MountArgs) -> Result<()> {
    let rows = read_rigid_file(&args.input)?;
    let calibration = load(&args.calibration)?;
    let options = MountOptions {
        reject_outliers: !args.no_reject,
        weighting: if args.unweighted {
            Weighting::Unit
        } else if args.fixed_noise {
            Weighting::InstrumentNoise(args.noise.noise())
        } else {
            Weighting::Estimated(args.noise.noise())
        },
    };
    let (out, report) = calibrate_mount(&rows, &calibration, &options)
        .with_context(|| format!("level II on {}", args.input.display()))?;
    log_report("level II", &report);
    write_file(&args.output, &out.to_toml_string())?;
    if let Some(path) = &args.report {
        write_file(path, &report.to_json_pretty())?;
    }
    Ok(())
}

/// `verify` writing its CSV to `out`.
pub fn run_verify_to(args: &VerifyArgs, out: impl Write) -> Result<()> {
    let rows = read_rigid_file(&args.input)?;
    let calibration = load(&args.calibration)?;
    let v = verify(&rows, &calibration, args.ablation)
        .with_context(|| format!("verifying on {}", args.input.display()))?;
    write_verification(&v, out).context("writing the verification")?;
    Ok(())
}

pub fn run_verify(args: &VerifyArgs) -> Result<()> {
    let stdout = std::io::stdout();
    run_verify_to(args, stdout.lock())
}

fn table_comment(setup: &RotaryTableSetup) -> String {
    let t = &setup.table;
    let b = &setup.beam_r;
    format!(
        "# rotary-table set-up of this simulation (not part of the calibration):\n\
         # R_CR (θx, θy, θz, eq 5 order) = ({}, {}, {}) deg\n\
         # beam ᴿv0 = ({}, {}, {})\n",
        t.theta_x_deg, t.theta_y_deg, t.theta_z_deg, b.x, b.y, b.z
    )
}

pub fn run_rotary_table(args: &RotaryTableArgs) -> Result<()> {
    let calibration = match &args.truth {
        Some(path) => load(path)?,
        None => default_rigid_truth(),
    };
    let mut setup = RotaryTableTruth::default_setup();
    if let Some([x, y, z]) = args.table_deg {
        setup.table = TableOrientation {
            theta_x_deg: x,
            theta_y_deg: y,
            theta_z_deg: z,
        };
    }
    if let Some([x, y, z]) = args.beam {
        let beam = Vector3::new(x, y, z);
        if !(beam.norm() > 0.0) {
            bail!("--beam must not be the zero vector");
        }
        setup.beam_r = beam.normalize();
    }
    for (name, value) in [
        ("--noise-px", args.noise_px),
        ("--table-noise-arcsec", args.table_noise_arcsec),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            bail!("{name} must be a finite non-negative number");
        }
    }
    let truth = RotaryTableTruth {
        camera: *calibration.camera(),
        setup,
    };
    let noise = RotaryNoise {
        spot_px: args.noise_px,
        table_arcsec: args.table_noise_arcsec,
    };
    let rows = simulate_rotary_table(&truth, &noise, args.seed);
    let grid = crate::sim::SCAN_PSI_DEG.count() * crate::sim::SCAN_PHI_DEG.count();
    if rows.len() < grid {
        tracing::warn!(
            "{} of {grid} table positions put the spot outside the image and were left out",
            grid - rows.len()
        );
    }
    let mut out = create(&args.output)?;
    write_rotary(&rows, &mut out)
        .and_then(|()| out.flush())
        .with_context(|| format!("writing {}", args.output.display()))?;
    if let Some(path) = &args.truth_output {
        write_file(
            path,
            &format!("{}{}", table_comment(&setup), calibration.to_toml_string()),
        )?;
    }
    tracing::info!(
        "wrote {} table positions to {}",
        rows.len(),
        args.output.display()
    );
    Ok(())
}

pub fn run_rigid_body(args: &RigidBodyArgs) -> Result<()> {
    let mut truth = match &args.truth {
        Some(path) => load(path)?,
        None => default_rigid_truth(),
    };
    if truth.reference_point().is_none() {
        tracing::info!("the truth has no [reference_point]: using the default 1.6 m bar");
        truth = truth.with_reference_point(Some(default_reference_point()))?;
    }
    let noise = args.noise.noise();
    let scene = RigidBodyScene::default();
    let rows = simulate_rigid_body(&truth, &scene, &noise, args.poses, args.seed, CALIBRATION_STREAM)?;
    let mut out = create(&args.output)?;
    write_rigid(&rows, &mut out)
        .and_then(|()| out.flush())
        .with_context(|| format!("writing {}", args.output.display()))?;
    if let (Some(m), Some(path)) = (args.verify, &args.verify_output) {
        let rows = simulate_rigid_body(&truth, &scene, &noise, m, args.seed, VERIFICATION_STREAM)?;
        let mut out = create(path)?;
        write_rigid(&rows, &mut out)
            .and_then(|()| out.flush())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.truth_output {
        write_file(path, &truth.to_toml_string())?;
    }
    tracing::info!("wrote {} poses to {}", rows.len(), args.output.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    enum Cmd {
        Camera(CameraArgs),
        Mount(MountArgs),
        Verify(VerifyArgs),
        RotaryTable(RotaryTableArgs),
        RigidBody(RigidBodyArgs),
    }

    fn parse(args: &[&str]) -> Cmd {
        Cmd::try_parse_from(std::iter::once("t").chain(args.iter().copied()))
            .unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn triples_parse() {
        assert_eq!(parse_triple("0,0,-90"), Ok([0.0, 0.0, -90.0]));
        assert!(parse_triple("1,2").is_err() && parse_triple("1,x,3").is_err());
        assert!(parse_triple("1,2,inf").is_err());
        let Cmd::Camera(a) = parse(&[
            "camera",
            "--input",
            "r.csv",
            "--output",
            "c.toml",
            "--initial-table-deg",
            "-0.5,0.2,-90",
        ]) else {
            panic!()
        };
        assert_eq!(a.initial_table_deg, Some([-0.5, 0.2, -90.0]));
        assert!(!a.no_reject);
    }

    #[test]
    fn verify_output_needs_verify() {
        let base = ["t", "rigid-body", "--poses", "5", "--output", "r.csv"];
        let with = |extra: &[&str]| Cmd::try_parse_from(base.iter().chain(extra.iter()).copied()).is_ok();
        assert!(with(&[]));
        assert!(!with(&["--verify", "3"]));
        assert!(with(&["--verify", "3", "--verify-output", "v.csv"]));
    }

    #[test]
    fn the_whole_chain_through_files() {
        let dir = std::env::temp_dir().join(format!("tspose-calibrate-cli-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = |name: &str| dir.join(name).display().to_string();
        let Cmd::RotaryTable(a) = parse(&[
            "rotary-table",
            "--output",
            &p("ROTARY.csv"),
            "--truth-output",
            &p("TRUTH.toml"),
            "--seed",
            "4",
        ]) else {
            panic!()
        };
        run_rotary_table(&a).unwrap();
        let truth = load(Path::new(&p("TRUTH.toml"))).unwrap();
        assert_eq!(truth, default_rigid_truth());
        let Cmd::Camera(a) = parse(&[
            "camera",
            "--input",
            &p("ROTARY.csv"),
            "--output",
            &p("CAL.toml"),
            "--report",
            &p("L1.json"),
            "--plot",
            &p("L1.svg"),
        ]) else {
            panic!()
        };
        run_camera(&a).unwrap();
        let l1: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p("L1.json")).unwrap()).unwrap();
        assert!(l1["parameters"]["ax_px"]["sigma"].as_f64().unwrap() < 1.0);
        assert!(std::fs::read_to_string(p("L1.svg")).unwrap().contains("<svg"));
        let cal = load(Path::new(&p("CAL.toml"))).unwrap();
        assert_eq!(cal.mount(), Calibration::ideal().mount());
        let Cmd::RigidBody(a) = parse(&[
            "rigid-body",
            "--poses",
            "125",
            "--output",
            &p("RIGID.csv"),
            "--verify",
            "10",
            "--verify-output",
            &p("VERIFY.csv"),
            "--seed",
            "4",
        ]) else {
            panic!()
        };
        run_rigid_body(&a).unwrap();
        let Cmd::Mount(a) = parse(&[
            "mount",
            "--input",
            &p("RIGID.csv"),
            "--calibration",
            &p("CAL.toml"),
            "--output",
            &p("CAL.toml"),
            "--report",
            &p("L2.json"),
        ]) else {
            panic!()
        };
        run_mount(&a).unwrap();
        let cal2 = load(Path::new(&p("CAL.toml"))).unwrap();
        assert_eq!(cal2.camera(), cal.camera());
        assert!(cal2.reference_point().is_some());
        let l2: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p("L2.json")).unwrap()).unwrap();
        assert_eq!(l2["parameters"].as_object().unwrap().len(), 6);
        assert!(l2["noise"]["estimated"].as_bool().unwrap(), "{l2}");
        assert_eq!(l2["noise"]["groups"].as_array().unwrap().len(), 4);
        // The file carries what the data found: the estimated groups' σ under the fusion's
        // keys (the spot is not estimable from level II: left out), the parameters' σ.
        let noise = cal2.noise().expect("[noise] written");
        let used = &l2["noise"]["instrument"];
        assert_eq!(noise.station_angle_arcsec, used["station_angle_arcsec"].as_f64());
        assert_eq!(noise.distance_mm, used["distance_mm"].as_f64());
        assert_eq!(noise.spot_sigma_px, None);
        let u = cal2.uncertainty().expect("[uncertainty] written");
        assert_eq!(u.theta_x_deg, l2["parameters"]["theta_x_deg"]["sigma"].as_f64());
        assert_eq!(u.reference_z_m, l2["parameters"]["ref_z_m"]["sigma"].as_f64());
        assert!(l1["pixel_sigma_px"].as_f64().unwrap() > 0.1);
        let Cmd::Verify(a) = parse(&[
            "verify",
            "--input",
            &p("VERIFY.csv"),
            "--calibration",
            &p("CAL.toml"),
            "--ablation",
        ]) else {
            panic!()
        };
        let mut out = Vec::new();
        run_verify_to(&a, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "index,deviation_mm");
        assert_eq!(lines.len(), 1 + 10 + 3);
        assert!(lines[11].starts_with("mean_mm,") && lines[13].starts_with("mean_mm_ideal_all,"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
