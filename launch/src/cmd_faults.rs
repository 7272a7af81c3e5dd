//! `tspose faults`: the fault matrix. Each row runs a moving scenario with one fault in its
//! `[scene.faults]` (scene time, injected by the simulated sources), the `estimate` and
//! `estimate_smoothed` policies side by side, and scores the poses against the truth: how
//! many were published and flagged, whether any unflagged one lies outside its covariance
//! (6-DOF NEES above the χ²₆ 99.7 % quantile, any DOF beyond 5σ), how long after the fault's
//! end the first clean pose came, and how many frames got no valid pose during the fault.

use crate::cmd_evaluate::{
    PolicyReport, ScheduledKill, pose_topic, run_once_with, with_fusion_per_policy, write_errors_csv,
};
use crate::launchfile::LaunchFile;
use crate::supervisor::Observer;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use tspose_fusion::Policy;
use tspose_ipc_types::Pose;
use tspose_node::{Runtime, TopicsConfig, monotonic_ns};

#[derive(clap::Args)]
pub struct FaultsArgs {
    /// The scenario the faults go into: a launch file with a moving `[scene]` (default
    /// launch/dynamic.toml; for `--soak`, launch/emulated.toml).
    #[arg(long)]
    launch: Option<PathBuf>,
    /// Instead of the matrix: a soak of this many minutes on the emulated devices with faults
    /// injected throughout (memory, descriptors, /dev/shm and pose losses at its start and end).
    #[arg(long)]
    soak: Option<f64>,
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
    /// Write every valid pose's error, σ and NEES here, one CSV per row and policy
    /// (`<fault>.<policy>.csv`, the columns of `tspose evaluate --errors`).
    #[arg(long)]
    errors: Option<PathBuf>,
}

/// One fault of the matrix: its name, how long it lasts, and how it is injected.
struct Fault {
    name: &'static str,
    duration_s: f64,
    injection: Injection,
}

/// How a fault enters the run.
#[derive(Clone, Copy)]
enum Injection {
    /// `[scene.faults]` (TOML, with `{at}` for its start in scene time and `{d}` for its
    /// duration), injected by the simulated sources.
    Scene(&'static str),
    /// `[scene.faults]` as [`Injection::Scene`], with the station's simulated source replaced
    /// by the GeoCOM driver and an emulated instrument on a pseudo-terminal (which injects
    /// them).
    EmulatedStation(&'static str),
    /// SIGKILL of every service of this kind at the fault's start; the launcher restarts it.
    Kill(&'static str),
    /// A subscriber of the frames and the poses that takes what arrived only every
    /// [`SLOW_SUBSCRIBER_PERIOD`], for the fault's duration.
    SlowSubscriber,
    /// `tspose record` from the fault's start on, its file not allowed to grow past
    /// [`RECORDER_FILE_LIMIT_BYTES`] (RLIMIT_FSIZE: its writes fail as on a full disk).
    RecorderDiskFull,
}

/// How often the slow subscriber looks at what arrived.
const SLOW_SUBSCRIBER_PERIOD: std::time::Duration = std::time::Duration::from_millis(250);
/// The size the recorder's file may reach in `recorder_disk_full`.
const RECORDER_FILE_LIMIT_BYTES: u64 = 16_000_000;

const FAULTS: &[Fault] = &[
    Fault {
        name: "station_lock_loss_0.5s",
        duration_s: 0.5,
        injection: Injection::Scene("[[station.lock_loss]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "station_lock_loss_3s",
        duration_s: 3.0,
        injection: Injection::Scene("[[station.lock_loss]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "station_stall_2s",
        duration_s: 2.0,
        injection: Injection::Scene("[[station.stall]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        // Line noise on the GeoCOM link for 1 s: junk lines, replies with characters replaced.
        name: "geocom_garbage_burst",
        duration_s: 1.0,
        injection: Injection::EmulatedStation("[[station.garbage_burst]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "tilt_out_of_range",
        duration_s: 1.0,
        injection: Injection::Scene("[[inclinometer.out_of_range]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "tilt_dropout_1s",
        duration_s: 1.0,
        injection: Injection::Scene("[[inclinometer.stall]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "camera_frame_drop_burst",
        duration_s: 0.3,
        injection: Injection::Scene("[[camera.frame_drop]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        name: "spot_occluded_1s",
        duration_s: 1.0,
        injection: Injection::Scene("[[camera.occlusion]]\nat_s = {at}\nduration_s = {d}\n"),
    },
    Fault {
        // A lens ghost 20 px from the spot, within its search window, as bright.
        name: "stray_light_second_spot",
        duration_s: 1.0,
        injection: Injection::Scene(
            "[[camera.stray_light]]\nat_s = {at}\nduration_s = {d}\nu_px = 20.0\nv_px = 0.0\nsigma_px = 1.5\npeak_dn = 150.0\nfollows_spot = true\n",
        ),
    },
    Fault {
        name: "clock_step_forward",
        duration_s: 0.0,
        injection: Injection::Scene(
            "[[station.clock_step]]\nat_s = {at}\nstep_s = 0.3\n[[inclinometer.clock_step]]\nat_s = {at}\nstep_s = 0.3\n",
        ),
    },
    Fault {
        name: "clock_step_back",
        duration_s: 0.0,
        injection: Injection::Scene(
            "[[station.clock_step]]\nat_s = {at}\nstep_s = -0.3\n[[inclinometer.clock_step]]\nat_s = {at}\nstep_s = -0.3\n",
        ),
    },
    Fault {
        // Hole 1: a first sample 300 ms late must not lock the mapping late for good. It
        // happens at the start; its recovery counts from the first scored pose.
        name: "late_first_clock_sample",
        duration_s: 0.0,
        injection: Injection::Scene(
            "[station]\nfirst_sample_late_ms = 300\n[inclinometer]\nfirst_sample_late_ms = 300\n",
        ),
    },
    Fault {
        name: "sigkill_camera",
        duration_s: 0.0,
        injection: Injection::Kill("camera"),
    },
    Fault {
        name: "sigkill_spot",
        duration_s: 0.0,
        injection: Injection::Kill("spot"),
    },
    Fault {
        name: "sigkill_inclinometer",
        duration_s: 0.0,
        injection: Injection::Kill("inclinometer"),
    },
    Fault {
        name: "sigkill_station",
        duration_s: 0.0,
        injection: Injection::Kill("station"),
    },
    Fault {
        name: "sigkill_fusion",
        duration_s: 0.0,
        injection: Injection::Kill("fusion"),
    },
    Fault {
        name: "slow_subscriber",
        duration_s: 3.0,
        injection: Injection::SlowSubscriber,
    },
    Fault {
        name: "recorder_disk_full",
        duration_s: 3.0,
        injection: Injection::RecorderDiskFull,
    },
];

/// The matrix's rows not run yet (with why).
const NOT_RUN: &[(&str, &str)] = &[];

/// The station service's config in [`Injection::EmulatedStation`]: as in
/// `launch/emulated.toml`, DistTime mapped with 2 ms of processing and 10 ms of reply (115
/// bytes at 115200 baud) as the least delay.
const EMULATED_STATION_CONFIG: &str = r#"source = "geocom"
clock = { device_clock = true, min_delay_ms = 12.0 }
[geocom]
port = "${run_dir}/station.tty"
baud = 115200
crc = true
timeout_ms = 500
relock_interval_ms = 100
"#;

/// How far the polled GeoCOM link's mapped times stray (ms): on the emulator, 0.15 to 1.7 ms
/// off within a run's first 10 s (the paced polls rarely see the least delay), against
/// 0.06–0.15 ms for the simulated source the default is for.
const EMULATED_STATION_TIME_SIGMA_MS: f64 = 1.0;

/// The launch file with its station service on the GeoCOM driver, talking to an emulated
/// instrument of the scene.
fn with_emulated_station(mut lf: LaunchFile, file: &std::path::Path) -> Result<LaunchFile> {
    let Some(station) = lf.services.iter_mut().find(|s| s.kind == "station") else {
        bail!("{}: no station service to emulate", file.display());
    };
    station.config = EMULATED_STATION_CONFIG
        .parse()
        .context("the emulated station's config")?;
    let mut emulator = station.clone();
    emulator.name = format!("{}-emulator", station.name);
    emulator.kind = "emulator".into();
    emulator.cpus = None;
    emulator.config = r#"device = "geocom"
link = "${run_dir}/station.tty"
baud = 115200
"#
    .parse()
    .context("the station emulator's config")?;
    lf.services.push(emulator);
    for fusion in lf.services.iter_mut().filter(|s| s.kind == "fusion") {
        let estimator = fusion
            .config
            .entry("estimator")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(t) = estimator.as_table_mut() {
            t.entry("station_time_sigma_ms")
                .or_insert(toml::Value::Float(EMULATED_STATION_TIME_SIGMA_MS));
        }
    }
    Ok(lf)
}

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
    /// What the process beside the pipeline saw (slow subscriber, recorder).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beside: Option<String>,
}

#[derive(Serialize)]
struct FaultsJson<'a> {
    rows: &'a [FaultRow],
    not_run: Vec<&'static str>,
}

/// The fault's `[scene.faults]` (empty for a fault outside the scene).
fn fault_table(f: &Fault, at_s: f64) -> Result<toml::Table> {
    let (Injection::Scene(scene_faults) | Injection::EmulatedStation(scene_faults)) = f.injection else {
        return Ok(toml::Table::new());
    };
    let text = scene_faults
        .replace("{at}", &format!("{at_s:?}"))
        .replace("{d}", &format!("{:?}", f.duration_s));
    text.parse()
        .with_context(|| format!("fault {}: its scene faults", f.name))
}

/// The `[scene]`'s camera rate (fps; the simulator's 100 when unsaid).
pub(crate) fn camera_fps(scene: &toml::Table) -> f64 {
    scene
        .get("camera")
        .and_then(|c| c.get("fps"))
        .and_then(|v| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)))
        .filter(|fps| *fps > 0.0)
        .unwrap_or(100.0)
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

/// How long after a SIGKILL the poses are looked at for the outage it caused (the recovery
/// the issue allows).
const KILL_WINDOW_NS: u64 = 3_000_000_000;

/// After a SIGKILL at `kill_ns`: from the kill to the first clean pose after the last frame
/// within [`KILL_WINDOW_NS`] that had no clean pose (flagged, or no valid pose at all), in ms
/// (0 if there was none; `None` if no clean pose came after it), and the frames of that window
/// without a valid pose.
fn outage_after_kill(
    rows: &[crate::stats::ErrorRow],
    kill_ns: u64,
    frame_period_ns: u64,
) -> (Option<f64>, u64) {
    let period = frame_period_ns.max(1);
    let window_end = kill_ns + KILL_WINDOW_NS;
    let mut sorted: Vec<&crate::stats::ErrorRow> = rows.iter().collect();
    sorted.sort_by_key(|r| r.time_ns);
    let mut last_bad: Option<u64> = None;
    let mut prev: Option<u64> = None;
    for r in sorted
        .iter()
        .filter(|r| r.time_ns + period >= kill_ns && r.time_ns < window_end)
    {
        if let Some(p) = prev
            && r.time_ns.saturating_sub(p) > period + period / 2
        {
            last_bad = Some(r.time_ns - period);
        }
        if !r.clean {
            last_bad = Some(r.time_ns);
        }
        prev = Some(r.time_ns);
    }
    let recovery_ms = match last_bad {
        _ if prev.is_none_or(|p| p < kill_ns) => None,
        None => Some(0.0),
        Some(bad) => sorted
            .iter()
            .find(|r| r.clean && r.time_ns > bad)
            .map(|r| r.time_ns.saturating_sub(kill_ns) as f64 * 1e-6),
    };
    let valid_in = sorted
        .iter()
        .filter(|r| r.time_ns >= kill_ns && r.time_ns < window_end)
        .count() as u64;
    (recovery_ms, (KILL_WINDOW_NS / period).saturating_sub(valid_in))
}

pub fn run(args: &FaultsArgs) -> Result<()> {
    let base_instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("faults-{}", std::process::id()));
    if let Some(minutes) = args.soak {
        let launch = args
            .launch
            .clone()
            .unwrap_or_else(|| PathBuf::from("launch/emulated.toml"));
        return crate::soak::run(&launch, minutes, &base_instance, args.json.as_ref());
    }
    let launch = args
        .launch
        .clone()
        .unwrap_or_else(|| PathBuf::from("launch/dynamic.toml"));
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
    let mut rows = Vec::new();
    for (i, f) in faults.iter().enumerate() {
        let mut lf = LaunchFile::load(&launch)?;
        let Some(scene) = lf.scene.as_mut() else {
            bail!("{}: no [scene] to put faults into", launch.display());
        };
        let fps = camera_fps(scene);
        scene.insert(
            "faults".into(),
            toml::Value::Table(fault_table(f, args.fault_at_s)?),
        );
        let lf = match f.injection {
            Injection::EmulatedStation(_) => with_emulated_station(lf, &launch)?,
            _ => lf,
        };
        let lf = with_fusion_per_policy(lf, &launch, &policies)?;
        let instance = format!("{base_instance}-{i}");
        tracing::info!("fault {}/{}: {}", i + 1, faults.len(), f.name);
        let kills: Vec<ScheduledKill> = match f.injection {
            Injection::Kill(kind) => lf
                .services
                .iter()
                .filter(|s| s.kind == kind)
                .map(|s| ScheduledKill {
                    service: s.name.clone(),
                    at_s: args.fault_at_s,
                })
                .collect(),
            _ => Vec::new(),
        };
        if let Injection::Kill(kind) = f.injection
            && kills.is_empty()
        {
            bail!("fault {}: {} has no {kind} service", f.name, launch.display());
        }
        let topics = lf.topics.clone();
        let pose_topics: Vec<String> = policies.iter().map(|&p| pose_topic(p)).collect();
        let (streams, epoch_ns, beside) = run_once_with(
            &lf,
            &instance,
            &policies,
            duration,
            args.warmup,
            &kills,
            |epoch_ns| {
                let start_ns = epoch_ns + (args.fault_at_s * 1e9) as u64;
                Beside::new(
                    f.injection,
                    &instance,
                    topics,
                    pose_topics,
                    start_ns,
                    start_ns + (f.duration_s * 1e9) as u64,
                )
            },
        )
        .with_context(|| format!("fault {}", f.name))?;
        let beside = beside.finish().with_context(|| format!("fault {}", f.name))?;
        if let Some(b) = &beside {
            tracing::info!("fault {}: {b}", f.name);
        }
        let start_ns = epoch_ns + (args.fault_at_s * 1e9) as u64;
        let end_ns = start_ns + (f.duration_s * 1e9) as u64;
        if let Some(dir) = &args.errors {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            for (policy, s) in policies.iter().zip(&streams) {
                let path = dir.join(format!("{}.{}.csv", f.name, policy.name()));
                write_errors_csv(&path, 0, s.error_rows(), false)?;
            }
        }
        for (policy, s) in policies.iter().zip(&streams) {
            let r = PolicyReport::of(s);
            let period_ns = (1e9 / fps) as u64;
            let (recovery_ms, lost) = match f.injection {
                Injection::Kill(_) => outage_after_kill(s.error_rows(), start_ns, period_ns),
                _ => recovery_and_loss(s.error_rows(), start_ns, end_ns, period_ns),
            };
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
                beside: beside.clone(),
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

/// A process (or thread) beside the pipeline during a fault: a slow subscriber, a recorder on
/// a full disk. The run loop feeds it as an [`Observer`] without inputs: it starts at the
/// fault's start, the slow subscriber stops at its end, the recorder when the run ends.
struct Beside {
    injection: Injection,
    instance: String,
    topics: TopicsConfig,
    pose_topics: Vec<String>,
    start_ns: u64,
    end_ns: u64,
    state: BesideState,
}

enum BesideState {
    Waiting,
    Slow {
        stop: crossbeam::channel::Sender<()>,
        thread: std::thread::JoinHandle<Result<(u64, u64)>>,
    },
    Recording {
        child: std::process::Child,
        dir: PathBuf,
    },
    /// Not started (nothing to do, or the run ended before the fault).
    Idle,
    Ended(Result<String>),
}

impl Beside {
    fn new(
        injection: Injection,
        instance: &str,
        topics: TopicsConfig,
        pose_topics: Vec<String>,
        start_ns: u64,
        end_ns: u64,
    ) -> Self {
        let state = match injection {
            Injection::SlowSubscriber | Injection::RecorderDiskFull => BesideState::Waiting,
            _ => BesideState::Idle,
        };
        Self {
            injection,
            instance: instance.to_string(),
            topics,
            pose_topics,
            start_ns,
            end_ns,
            state,
        }
    }

    fn start(&mut self) -> Result<BesideState> {
        match self.injection {
            Injection::SlowSubscriber => {
                let (stop, stopped) = crossbeam::channel::bounded(1);
                let (instance, topics, pose_topics) = (
                    self.instance.clone(),
                    self.topics.clone(),
                    self.pose_topics.clone(),
                );
                let thread = std::thread::Builder::new()
                    .name("slow-subscriber".into())
                    .spawn(move || slow_subscriber(&instance, topics, &pose_topics, &stopped))
                    .context("cannot start the slow subscriber")?;
                Ok(BesideState::Slow { stop, thread })
            }
            Injection::RecorderDiskFull => {
                let dir = private_dir(&format!("tspose-faults-{}", self.instance))?;
                let child = spawn_limited_recorder(&self.instance, &dir)?;
                Ok(BesideState::Recording { child, dir })
            }
            _ => Ok(BesideState::Idle),
        }
    }

    fn end(&mut self) {
        let state = std::mem::replace(&mut self.state, BesideState::Idle);
        self.state = match state {
            BesideState::Slow { stop, thread } => {
                let _ = stop.send(());
                BesideState::Ended(match thread.join() {
                    Ok(Ok((taken, lost))) => Ok(format!(
                        "the slow subscriber took {taken} messages, {lost} were overwritten before it looked"
                    )),
                    Ok(Err(e)) => Err(e.context("the slow subscriber")),
                    Err(_) => Err(anyhow::anyhow!("the slow subscriber panicked")),
                })
            }
            BesideState::Recording { child, dir } => BesideState::Ended(end_recorder(child, &dir)),
            other => other,
        };
    }

    /// What it saw; an error if it could not do its part.
    fn finish(mut self) -> Result<Option<String>> {
        self.end();
        match self.state {
            BesideState::Ended(r) => r.map(Some),
            _ => Ok(None),
        }
    }
}

impl Observer<'_> for Beside {
    fn on_supervise(&mut self, _now: std::time::Instant, _down: &[&str]) {
        let now_ns = monotonic_ns();
        match self.state {
            BesideState::Waiting if now_ns >= self.start_ns => {
                self.state = match self.start() {
                    Ok(state) => state,
                    Err(e) => BesideState::Ended(Err(e)),
                };
            }
            BesideState::Slow { .. } if now_ns >= self.end_ns => self.end(),
            _ => {}
        }
    }
    fn on_stopping(&mut self) {
        self.end();
    }
}

/// Subscribes to the frames and the poses and looks at them only every
/// [`SLOW_SUBSCRIBER_PERIOD`] until told to stop (or its sender is gone): (messages taken,
/// messages lost to overflow).
fn slow_subscriber(
    instance: &str,
    topics: TopicsConfig,
    pose_topics: &[String],
    stop: &crossbeam::channel::Receiver<()>,
) -> Result<(u64, u64)> {
    let rt = Runtime::new_tool(
        instance,
        &format!("slow-subscriber-{}", std::process::id()),
        topics,
    )?;
    let frames = rt.frame_subscriber()?;
    let poses = pose_topics
        .iter()
        .map(|t| rt.subscriber::<Pose>(t))
        .collect::<Result<Vec<_>, _>>()?;
    let mut taken = 0u64;
    while let Err(crossbeam::channel::RecvTimeoutError::Timeout) = stop.recv_timeout(SLOW_SUBSCRIBER_PERIOD) {
        frames.drain(|_, _| taken += 1)?;
        for p in &poses {
            p.drain(|_| taken += 1)?;
        }
    }
    let lost = frames.lost() + poses.iter().map(|p| p.lost()).sum::<u64>();
    Ok((taken, lost))
}

/// A fresh directory only this user can enter.
fn private_dir(name: &str) -> Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// `tspose record` of the acquisition topics into `dir`, its files limited to
/// [`RECORDER_FILE_LIMIT_BYTES`] as a full disk would limit them.
fn spawn_limited_recorder(instance: &str, dir: &std::path::Path) -> Result<std::process::Child> {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().context("cannot find the tspose binary")?;
    let log = std::fs::File::create(dir.join("recorder.log")).context("cannot create the recorder's log")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args([
        "record",
        "--instance",
        instance,
        "--topics",
        "frames,spot,tilt,station,truth",
    ])
    .arg("--output")
    .arg(dir.join("recording.mcap"))
    .stdin(std::process::Stdio::null())
    .stdout(std::process::Stdio::null())
    .stderr(log);
    // SAFETY: setrlimit(2) and signal(2) only (async-signal-safe, no allocation): the file
    // may not grow past the limit, and a write past it fails with EFBIG instead of raising
    // SIGXFSZ, as a write to a full disk fails with ENOSPC.
    unsafe {
        cmd.pre_exec(|| {
            let limit = libc::rlimit {
                rlim_cur: RECORDER_FILE_LIMIT_BYTES as libc::rlim_t,
                rlim_max: RECORDER_FILE_LIMIT_BYTES as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &limit) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    cmd.spawn().context("cannot start the recorder")
}

/// Stops the recorder if it still runs and reads back what it wrote: the recording so far
/// must stay readable, and the recorder must have said why it stopped.
fn end_recorder(mut child: std::process::Child, dir: &std::path::Path) -> Result<String> {
    if child.try_wait()?.is_none()
        && let Some(pid) = i32::try_from(child.id())
            .ok()
            .and_then(rustix::process::Pid::from_raw)
    {
        let _ = rustix::process::kill_process(pid, rustix::process::Signal::INT);
    }
    let status = child.wait().context("the recorder")?;
    let log = std::fs::read_to_string(dir.join("recorder.log")).unwrap_or_default();
    let path = dir.join("recording.mcap");
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let readable = crate::record::read_acquisition(&bytes)
        .with_context(|| format!("{} is not readable", path.display()))?
        .len();
    let said = log
        .lines()
        .rev()
        .find(|l| l.contains("error"))
        .unwrap_or("nothing")
        .trim()
        .to_string();
    let _ = std::fs::remove_dir_all(dir);
    anyhow::ensure!(
        status.code() == Some(1),
        "the recorder on a full disk ended with {status}, not with an error (it said: {said})"
    );
    anyhow::ensure!(readable > 0, "nothing of the recording is readable");
    Ok(format!(
        "the recorder stopped ({status}: {said}); {readable} messages of {} bytes readable",
        bytes.len()
    ))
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
    fn a_kill_s_recovery_ends_after_its_outage_s_last_gap_or_flag() {
        let row = ErrorRow::at_ms;
        // Killed at 100 ms; frames every 10 ms; no poses from 100 to 150, flagged at 160 and
        // 170, clean from 180 on.
        let mut rows: Vec<ErrorRow> = (0..10).map(|k| row(k * 10, true)).collect();
        rows.extend([160, 170].map(|t| row(t, false)));
        rows.extend((18..400).map(|k| row(k * 10, true)));
        let (recovery, lost) = outage_after_kill(&rows, 100_000_000, 10_000_000);
        assert_eq!((recovery, lost), (Some(80.0), 6));
        // Nothing lost, nothing flagged: recovered at once.
        let clean: Vec<ErrorRow> = (0..400).map(|k| row(k * 10, true)).collect();
        assert_eq!(outage_after_kill(&clean, 100_000_000, 10_000_000), (Some(0.0), 0));
        // Poses never resume.
        assert_eq!(outage_after_kill(&rows[..10], 100_000_000, 10_000_000).0, None);
    }

    #[test]
    fn recovery_counts_from_the_fault_s_end_and_loss_within_it() {
        let row = ErrorRow::at_ms;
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
