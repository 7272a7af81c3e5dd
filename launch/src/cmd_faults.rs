//! `tspose faults`: the fault matrix. Each row runs a moving scenario with one fault in its
//! `[scene.faults]` (scene time, injected by the simulated sources), the `estimate` and
//! `estimate_smoothed` policies side by side, and scores the poses against the truth: how
//! many were published and flagged, whether any unflagged one lies outside its covariance
//! (6-DOF NEES above the χ²₆ 99.7 % quantile, any DOF beyond 5σ), how long after the fault's
//! end the first clean pose came, and how many frames got no valid pose during the fault.

use crate::cmd_evaluate::{PolicyReport, run_once, with_fusion_per_policy};
use crate::launchfile::LaunchFile;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use tspose_fusion::Policy;

#[derive(clap::Args)]
pub struct FaultsArgs {
    /// The scenario the faults go into: a launch file with a moving `[scene]`.
    #[arg(long, default_value = "launch/dynamic.toml")]
    launch: PathBuf,
    /// Scene time at which each fault begins (s): after the start-up and the warm-up.
    #[arg(long, default_value_t = 5.0)]
    fault_at_s: f64,
    /// Seconds of poses scored per row, after the warm-up.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Seconds after start-up not scored (the clock mappings settle).
    #[arg(long, default_value_t = 2.0)]
    warmup: f64,
    /// A short matrix for CI: 6 s of poses per row.
    #[arg(long)]
    quick: bool,
    /// Only these rows (fault names, comma-separated).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    #[arg(long)]
    instance: Option<String>,
    /// Write the rows here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// One fault of the matrix: its name, how long it lasts, and its `[scene.faults]` (TOML, with
/// `{at}` and `{end}` for its start and end in scene time, `{d}` for its duration).
struct Fault {
    name: &'static str,
    duration_s: f64,
    scene_faults: &'static str,
}

const FAULTS: &[Fault] = &[
    Fault {
        name: "station_lock_loss_0.5s",
        duration_s: 0.5,
        scene_faults: "[[station.lock_loss]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "station_lock_loss_3s",
        duration_s: 3.0,
        scene_faults: "[[station.lock_loss]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "station_stall_2s",
        duration_s: 2.0,
        scene_faults: "[[station.stall]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "tilt_out_of_range",
        duration_s: 1.0,
        scene_faults: "[[inclinometer.out_of_range]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "tilt_dropout_1s",
        duration_s: 1.0,
        scene_faults: "[[inclinometer.stall]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "camera_frame_drop_burst",
        duration_s: 0.3,
        scene_faults: "[[camera.frame_drop]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        name: "spot_occluded_1s",
        duration_s: 1.0,
        scene_faults: "[[camera.occlusion]]\nat_s = {at}\nduration_s = {d}\n",
    },
    Fault {
        // A lens ghost 20 px from the spot, within its search window, as bright.
        name: "stray_light_second_spot",
        duration_s: 1.0,
        scene_faults: "[[camera.stray_light]]\nat_s = {at}\nduration_s = {d}\nu_px = 20.0\nv_px = 0.0\nsigma_px = 1.5\npeak_dn = 150.0\nfollows_spot = true\n",
    },
    Fault {
        name: "clock_step_forward",
        duration_s: 0.0,
        scene_faults: "[[station.clock_step]]\nat_s = {at}\nstep_s = 0.3\n[[inclinometer.clock_step]]\nat_s = {at}\nstep_s = 0.3\n",
    },
    Fault {
        name: "clock_step_back",
        duration_s: 0.0,
        scene_faults: "[[station.clock_step]]\nat_s = {at}\nstep_s = -0.3\n[[inclinometer.clock_step]]\nat_s = {at}\nstep_s = -0.3\n",
    },
    Fault {
        // Hole 1: a first sample 300 ms late must not lock the mapping late for good. It
        // happens at the start; its recovery counts from the first scored pose.
        name: "late_first_clock_sample",
        duration_s: 0.0,
        scene_faults: "[station]\nfirst_sample_late_ms = 300\n[inclinometer]\nfirst_sample_late_ms = 300\n",
    },
];

/// The matrix's rows that need more than the simulated sources (and are not run yet).
const NOT_RUN: &[(&str, &str)] = &[
    (
        "geocom_garbage_burst",
        "needs the GeoCOM emulator in the scenario",
    ),
    ("sigkill_camera", "needs the supervisor to kill a service mid-run"),
    ("sigkill_spot", "needs the supervisor to kill a service mid-run"),
    (
        "sigkill_inclinometer",
        "needs the supervisor to kill a service mid-run",
    ),
    (
        "sigkill_station",
        "needs the supervisor to kill a service mid-run",
    ),
    ("sigkill_fusion", "needs the supervisor to kill a service mid-run"),
    (
        "slow_subscriber",
        "needs a slow pose subscriber beside the evaluation",
    ),
    ("recorder_disk_full", "needs a recorder on a full file system"),
];

/// A policy's poses in one row of the matrix.
#[derive(Debug, Serialize)]
pub struct FaultRow {
    pub fault: String,
    pub policy: String,
    pub poses: u64,
    pub flagged: u64,
    pub unflagged: usize,
    pub nees_outliers_unflagged: usize,
    pub beyond_5sigma_unflagged: usize,
    /// From the fault's end (or the first scored pose, if later) to the first clean pose;
    /// `None`: none came.
    pub recovery_ms: Option<f64>,
    /// Frames within the fault without a valid pose.
    pub lost: u64,
}

#[derive(Serialize)]
struct FaultsJson<'a> {
    rows: &'a [FaultRow],
    not_run: Vec<&'static str>,
}

fn fault_table(f: &Fault, at_s: f64) -> Result<toml::Table> {
    let text = f
        .scene_faults
        .replace("{at}", &format!("{at_s:?}"))
        .replace("{d}", &format!("{:?}", f.duration_s));
    text.parse()
        .with_context(|| format!("fault {}: its scene faults", f.name))
}

/// The first clean pose at or after `from_ns`, relative to it (ms), and the frames in
/// [`start_ns`, `end_ns`) without a valid pose.
fn recovery_and_loss(
    rows: &[crate::stats::ErrorRow],
    start_ns: u64,
    end_ns: u64,
    frame_period_ns: u64,
) -> (Option<f64>, u64) {
    let first_scored = rows.iter().map(|r| r.time_ns).min().unwrap_or(end_ns);
    let from_ns = end_ns.max(first_scored);
    let recovery_ms = rows
        .iter()
        .filter(|r| r.clean && r.time_ns >= from_ns)
        .map(|r| r.time_ns)
        .min()
        .map(|t| (t - from_ns) as f64 * 1e-6);
    let valid_in = rows
        .iter()
        .filter(|r| r.time_ns >= start_ns && r.time_ns < end_ns)
        .count() as u64;
    let frames = (end_ns.saturating_sub(start_ns)).div_ceil(frame_period_ns.max(1));
    (recovery_ms, frames.saturating_sub(valid_in))
}

pub fn run(args: &FaultsArgs) -> Result<()> {
    let duration = if args.quick { 6.0 } else { args.duration };
    let policies = [Policy::Estimate, Policy::EstimateSmoothed];
    let faults: Vec<&Fault> = FAULTS
        .iter()
        .filter(|f| args.only.is_empty() || args.only.iter().any(|o| o == f.name))
        .collect();
    for o in &args.only {
        if !FAULTS.iter().any(|f| f.name == o) {
            bail!("no fault `{o}` in the matrix (it has {})", names().join(", "));
        }
    }
    let base_instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("faults-{}", std::process::id()));
    let mut rows = Vec::new();
    for (i, f) in faults.iter().enumerate() {
        let mut lf = LaunchFile::load(&args.launch)?;
        let Some(scene) = lf.scene.as_mut() else {
            bail!("{}: no [scene] to put faults into", args.launch.display());
        };
        let fps = scene
            .get("camera")
            .and_then(|c| c.get("fps"))
            .and_then(|v| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)))
            .filter(|fps| *fps > 0.0)
            .unwrap_or(100.0);
        scene.insert(
            "faults".into(),
            toml::Value::Table(fault_table(f, args.fault_at_s)?),
        );
        let lf = with_fusion_per_policy(lf, &args.launch, &policies)?;
        let instance = format!("{base_instance}-{i}");
        tracing::info!("fault {}/{}: {}", i + 1, faults.len(), f.name);
        let (streams, epoch_ns) = run_once(&lf, &instance, &policies, duration, args.warmup)
            .with_context(|| format!("fault {}", f.name))?;
        let start_ns = epoch_ns + (args.fault_at_s * 1e9) as u64;
        let end_ns = start_ns + (f.duration_s * 1e9) as u64;
        for (policy, s) in policies.iter().zip(&streams) {
            let r = PolicyReport::of(s);
            let (recovery_ms, lost) = recovery_and_loss(s.error_rows(), start_ns, end_ns, (1e9 / fps) as u64);
            rows.push(FaultRow {
                fault: f.name.into(),
                policy: policy.name().into(),
                poses: r.poses,
                flagged: r.flagged,
                unflagged: r.unflagged.n,
                nees_outliers_unflagged: r.nees_outliers_unflagged_count,
                beyond_5sigma_unflagged: r.beyond_5sigma_unflagged,
                recovery_ms,
                lost,
            });
        }
    }
    println!(
        "{:<26} {:<18} {:>6} {:>7} {:>9} {:>6} {:>5} {:>12} {:>5}",
        "fault", "policy", "poses", "flagged", "unflagged", "NEES>", ">5σ", "recovery ms", "lost"
    );
    for r in &rows {
        println!(
            "{:<26} {:<18} {:>6} {:>7} {:>9} {:>6} {:>5} {:>12} {:>5}",
            r.fault,
            r.policy,
            r.poses,
            r.flagged,
            r.unflagged,
            r.nees_outliers_unflagged,
            r.beyond_5sigma_unflagged,
            r.recovery_ms.map_or("never".into(), |v| format!("{v:.0}")),
            r.lost
        );
    }
    let not_run: Vec<&'static str> = NOT_RUN.iter().map(|(n, _)| *n).collect();
    for (name, why) in NOT_RUN {
        println!("not run: {name} ({why})");
    }
    if let Some(path) = &args.json {
        let out = FaultsJson { rows: &rows, not_run };
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn names() -> Vec<&'static str> {
    FAULTS.iter().map(|f| f.name).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::ErrorRow;

    #[test]
    fn every_fault_is_a_valid_scene_fault() {
        for f in FAULTS {
            let faults = fault_table(f, 5.0).unwrap();
            let text = format!(
                "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n{}",
                toml::to_string(&toml::Table::from_iter([(
                    "faults".to_string(),
                    toml::Value::Table(faults)
                )]))
                .unwrap()
            );
            tspose_sim::Scene::from_toml_str(&text, f.name, std::path::Path::new("."))
                .unwrap_or_else(|e| panic!("{}: {e}", f.name));
        }
        let mut all: Vec<&str> = names();
        all.extend(NOT_RUN.iter().map(|(n, _)| *n));
        assert_eq!(all.len(), 19, "the issue's 19 rows: {all:?}");
    }

    #[test]
    fn recovery_counts_from_the_fault_s_end_and_loss_within_it() {
        let row = |t_ms: u64, clean: bool| ErrorRow {
            clean,
            flags: 1,
            time_ns: t_ms * 1_000_000,
            error: [0.0; 6],
            covariance: [0.0; 36],
        };
        // Frames every 10 ms; the fault from 100 to 200 ms: 4 valid poses in it, flagged.
        let mut rows: Vec<ErrorRow> = (0..10).map(|k| row(k * 10, true)).collect();
        rows.extend([110, 130, 150, 170].map(|t| row(t, false)));
        rows.extend([200, 210, 220].map(|t| row(t, false)));
        rows.push(row(250, true));
        let (recovery, lost) = recovery_and_loss(&rows, 100_000_000, 200_000_000, 10_000_000);
        assert_eq!((recovery, lost), (Some(50.0), 6));
        // No clean pose after it: never recovered.
        let (recovery, _) = recovery_and_loss(&rows[..17], 100_000_000, 200_000_000, 10_000_000);
        assert_eq!(recovery, None);
    }
}
