//! `tspose run LAUNCH.toml`: the services of a launch file, each in its own process, with a
//! status line a second, the closing latency table and the run summary.

use crate::launchfile::{LaunchFile, check_instance};
use crate::monitor::{Monitor, MonitorTopics};
use crate::pipeline::Pipeline;
use crate::status::StatusLine;
use crate::summary::summarize;
use crate::supervisor::Observer;
use crate::systemd;
use anyhow::{Context, Result, bail};
use std::path::PathBuf;
use std::time::Duration;
use tspose_ipc_types::{Pose, ServiceStats, topic};

#[derive(clap::Args)]
pub struct RunArgs {
    /// The launch file.
    pub file: PathBuf,
    /// Instance name (default: the launch file's): services are `tspose/<instance>/<topic>`.
    #[arg(long)]
    pub instance: Option<String>,
    /// Stop after this many seconds (counted from all services being ready).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write the run summary (JSON) here at exit.
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
    /// No status line on stdout.
    #[arg(long)]
    pub quiet: bool,
}

/// A positive, finite `--duration` as a [`Duration`].
pub fn run_duration(seconds: Option<f64>) -> Result<Option<Duration>> {
    match seconds {
        None => Ok(None),
        Some(s) if s > 0.0 && s.is_finite() => Ok(Some(Duration::from_secs_f64(s))),
        Some(_) => bail!("--duration must be a positive number of seconds"),
    }
}

pub fn run(args: &RunArgs) -> Result<()> {
    let lf = LaunchFile::load(&args.file)?;
    let instance = args.instance.clone().unwrap_or_else(|| lf.instance.clone());
    check_instance(&instance)?;
    let duration = run_duration(args.duration)?;
    let pipeline = Pipeline::prepare(&lf, &instance)?;
    let rt = pipeline.runtime()?;
    let topics = MonitorTopics::open(&rt, lf.scene.is_some())?;
    let status_poses = if args.quiet {
        None
    } else {
        Some(rt.subscriber::<Pose>(topic::POSE)?)
    };
    // Under systemd (`NOTIFY_SOCKET`): readiness, status, watchdog (subscriptions of its own).
    let notify_topics = if systemd::enabled() {
        Some((
            rt.subscriber::<Pose>(topic::POSE)?,
            rt.subscriber::<ServiceStats>(topic::STATS)?,
        ))
    } else {
        None
    };
    let mut monitor = Monitor::new(&topics);
    let mut status = status_poses.as_ref().map(StatusLine::new);
    let mut notifier = notify_topics
        .as_ref()
        .map(|(poses, stats)| systemd::Systemd::new(pipeline.plans(), poses, stats));
    let mut supervisor = pipeline.supervisor();
    let outcome = {
        let mut observers: Vec<&mut dyn Observer<'_>> = vec![&mut monitor];
        if let Some(s) = &mut status {
            observers.push(s);
        }
        if let Some(n) = &mut notifier {
            observers.push(n);
        }
        supervisor.run(&rt, &mut observers, duration)?
    };
    let observed = monitor.observed();
    let summary = summarize(
        &instance,
        outcome.elapsed_s,
        pipeline.plans(),
        observed,
        supervisor.restarts(),
    );
    if let Some(path) = &args.summary_json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if !args.quiet {
        println!(
            "stopped after {:.1} s: {} poses, position rms {:.3} mm, yaw rms {:.5}°",
            outcome.elapsed_s,
            summary.poses,
            summary.truth_error.position_rms_mm,
            summary.truth_error.yaw_rms_deg
        );
        let e = &summary.truth_error;
        if e.poses_time_off_50ms > 0 {
            println!(
                "{} of {} compared poses more than 50 ms from their frame's true instant (a timing failure)",
                e.poses_time_off_50ms, e.poses_compared
            );
        }
        print!("{}", observed.latencies.table());
    }
    match outcome.failure {
        Some(e) => Err(e.into()),
        None => Ok(()),
    }
}
