//! `tspose evaluate LAUNCH.toml`: runs of the scenario (one per scene seed) feeding one fusion
//! service per policy (the same inputs for all), then, pooled over the runs, the error against
//! truth per DOF (all valid poses, and those without quality flags), the consistency of the
//! poses' covariance with those errors, and the latency each policy costs.
//! The evaluation is an [`Observer`] of a run: one pose stream per policy, and the truth.

use crate::cmd_run::run_duration;
use crate::launchfile::{LaunchFile, check_instance};
use crate::pipeline::Pipeline;
use crate::stats::{DofConsistency, ErrorLog, ErrorTable, Latencies, SpanLatency, TruthWindow, is_clean};
use crate::supervisor::Observer;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use tspose_fusion::Policy;
use tspose_ipc_types::{Pose, Truth, pose_flags, topic};
use tspose_node::{Input, NodeError, Runtime, Subscriber};

#[derive(clap::Args)]
pub struct EvaluateArgs {
    /// The launch file of the scenario (its fusion service is run once per policy).
    file: PathBuf,
    /// Seconds of poses evaluated (after the warm-up).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Seconds after start-up not counted: the device clock mappings settle (their minimum-
    /// delay filters need samples).
    #[arg(long, default_value_t = 2.0)]
    warmup: f64,
    #[arg(long)]
    instance: Option<String>,
    /// Write the per-policy results here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The fusion policies evaluated, comma-separated (default: all).
    #[arg(long, value_delimiter = ',', value_parser = parse_policy)]
    policies: Vec<Policy>,
    /// Runs of the scenario with scene seeds seed, seed+1, …; statistics pooled over all.
    #[arg(long, default_value_t = 1)]
    seeds: u32,
    /// Write SVGs of the error over time with the ±3σ band here (per policy, first run).
    #[arg(long)]
    plots: Option<PathBuf>,
    /// Write every valid pose's error, σ and NEES here, one CSV per policy (all runs; `run` is
    /// the run's index, `t_s` the pose time after the run's first evaluated pose; `nees` empty
    /// where the covariance is not positive definite).
    #[arg(long)]
    errors: Option<PathBuf>,
}

fn parse_policy(name: &str) -> Result<Policy, String> {
    Policy::ALL.into_iter().find(|p| p.name() == name).ok_or_else(|| {
        let names: Vec<&str> = Policy::ALL.iter().map(|p| p.name()).collect();
        format!("unknown policy `{name}` (one of {})", names.join(", "))
    })
}

/// The pose topic of a policy's fusion service.
pub(crate) fn pose_topic(policy: Policy) -> String {
    format!("pose-{}", policy.name())
}

/// The subscriptions of an evaluation: one pose topic per policy, and the truth.
pub struct EvaluationTopics {
    poses: Vec<(Policy, Subscriber<Pose>)>,
    truths: Subscriber<Truth>,
}

impl EvaluationTopics {
    pub fn open(rt: &Runtime, policies: &[Policy]) -> Result<Self, NodeError> {
        Ok(Self {
            poses: policies
                .iter()
                .map(|&p| Ok((p, rt.subscriber(&pose_topic(p))?)))
                .collect::<Result<_, NodeError>>()?,
            truths: rt.subscriber(topic::TRUTH)?,
        })
    }
}

/// What one policy's pose stream gave since the warm-up ended.
#[derive(Default)]
pub struct PolicyStream {
    latencies: Latencies,
    errors: ErrorLog,
    poses: u64,
    flagged: u64,
    flag_counts: [u64; 32],
}

impl PolicyStream {
    /// Every valid pose's error against the truth, in arrival order.
    pub(crate) fn error_rows(&self) -> &[crate::stats::ErrorRow] {
        &self.errors.rows
    }

    /// Another run's stream pooled into this one.
    fn absorb(&mut self, other: PolicyStream) {
        self.latencies.absorb(&other.latencies);
        self.errors.absorb(other.errors);
        self.poses += other.poses;
        self.flagged += other.flagged;
        for (c, o) in self.flag_counts.iter_mut().zip(other.flag_counts) {
            *c += o;
        }
    }
}

/// The per-policy pose streams of a run, compared with the truth.
pub struct Evaluation<'s> {
    topics: &'s EvaluationTopics,
    warmup_ns: u64,
    /// Poses of frames before this instant are not counted (clock mappings settling).
    count_from_ns: u64,
    truths: TruthWindow,
    streams: Vec<PolicyStream>,
}

impl<'s> Evaluation<'s> {
    pub fn new(topics: &'s EvaluationTopics, warmup_s: f64) -> Self {
        Self {
            topics,
            warmup_ns: (warmup_s.max(0.0) * 1e9) as u64,
            count_from_ns: u64::MAX,
            truths: TruthWindow::default(),
            streams: topics.poses.iter().map(|_| PolicyStream::default()).collect(),
        }
    }

    /// The report of each policy, in the order of the topics.
    pub fn reports(&self) -> Vec<(Policy, PolicyReport)> {
        self.topics
            .poses
            .iter()
            .zip(&self.streams)
            .map(|((policy, _), s)| (*policy, PolicyReport::of(s)))
            .collect()
    }

    /// Each policy's stream, in the order of the topics.
    pub fn into_streams(self) -> Vec<PolicyStream> {
        self.streams
    }
}

impl<'s> Observer<'s> for Evaluation<'s> {
    fn inputs(&self) -> Vec<Input<'s>> {
        let t = self.topics;
        let mut inputs: Vec<Input<'s>> = t.poses.iter().map(|(_, s)| s.input()).collect();
        inputs.push(t.truths.input());
        inputs
    }

    fn on_input(&mut self, input: &str) {
        let t = self.topics;
        let r = if input == topic::TRUTH {
            t.truths.drain(|truth| {
                for s in &mut self.streams {
                    s.errors.truth_arrived(truth);
                }
                self.truths.insert(*truth);
            })
        } else if let Some(i) = t.poses.iter().position(|(_, s)| s.topic() == input) {
            let (s, truths, from_ns) = (&mut self.streams[i], &self.truths, self.count_from_ns);
            t.poses[i].1.drain(|p| {
                if p.time_ns < from_ns {
                    return;
                }
                s.poses += 1;
                if !is_clean(p) {
                    s.flagged += 1;
                }
                for (bit, c) in s.flag_counts.iter_mut().enumerate() {
                    *c += u64::from(p.flags >> bit & 1);
                }
                s.latencies.record(p);
                s.errors.push(p, truths.get(p.frame_sequence));
            })
        } else {
            Ok(0)
        };
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    }

    fn on_ready(&mut self, now_ns: u64) {
        self.count_from_ns = now_ns.saturating_add(self.warmup_ns);
        for s in &mut self.streams {
            *s = PolicyStream::default();
        }
    }
}

/// One policy's results (the keys of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct PolicyReport {
    pub position_rms_mm: f64,
    pub roll_rms_deg: f64,
    pub pitch_rms_deg: f64,
    pub yaw_rms_deg: f64,
    pub end_to_end_p50_us: Option<f64>,
    pub end_to_end_p99_us: Option<f64>,
    pub poses: u64,
    pub flagged: u64,
    /// Poses carrying each flag bit, by name (bits never set left out).
    pub flag_counts: BTreeMap<String, u64>,
    /// Errors of the poses without quality flags.
    pub unflagged: ErrorTable,
    /// Errors of all valid poses.
    pub all: ErrorTable,
    pub latency_us: BTreeMap<String, SpanLatency>,
    /// Unflagged valid poses over all published poses.
    pub unflagged_share: f64,
    /// The covariance against the errors of the unflagged poses, per DOF (x, y, z, roll,
    /// pitch, yaw).
    pub consistency: BTreeMap<String, DofConsistency>,
    /// Fraction of unflagged poses whose 6-DOF NEES exceeds 19.8 (χ²₆ 99.7 %) or whose
    /// covariance is not positive definite.
    pub nees_outliers_unflagged: f64,
    pub nees_outliers_unflagged_count: usize,
    /// Unflagged poses with any DOF's |error| > 5σ.
    pub beyond_5sigma_unflagged: usize,
}

impl PolicyReport {
    pub(crate) fn of(s: &PolicyStream) -> Self {
        let unflagged = s.errors.table(true);
        let consistency = s.errors.consistency_clean();
        let latency_us = s.latencies.summary_us();
        let end_to_end = latency_us.get("end_to_end");
        Self {
            position_rms_mm: unflagged.position_mm.rms,
            roll_rms_deg: unflagged.roll_deg.rms,
            pitch_rms_deg: unflagged.pitch_deg.rms,
            yaw_rms_deg: unflagged.yaw_deg.rms,
            end_to_end_p50_us: end_to_end.map(|l| l.p50),
            end_to_end_p99_us: end_to_end.map(|l| l.p99),
            poses: s.poses,
            flagged: s.flagged,
            flag_counts: pose_flags::all()
                .into_iter()
                .map(|(name, bit)| (name, s.flag_counts[bit.trailing_zeros() as usize]))
                .filter(|(_, n)| *n > 0)
                .collect(),
            unflagged,
            unflagged_share: if s.poses == 0 {
                f64::NAN
            } else {
                unflagged.n as f64 / s.poses as f64
            },
            all: s.errors.table(false),
            latency_us,
            nees_outliers_unflagged: consistency.nees_outlier_fraction(),
            nees_outliers_unflagged_count: consistency.nees_outliers,
            beyond_5sigma_unflagged: consistency.beyond_5sigma,
            consistency: consistency.dofs,
        }
    }
}

/// The launch file with its fusion service replaced by one per policy, each publishing on
/// its own pose topic.
pub(crate) fn with_fusion_per_policy(
    mut lf: LaunchFile,
    file: &std::path::Path,
    policies: &[Policy],
) -> Result<LaunchFile> {
    let Some(idx) = lf.services.iter().position(|s| s.kind == "fusion") else {
        bail!("{}: no fusion service to evaluate", file.display());
    };
    let template = lf.services.remove(idx);
    for &policy in policies {
        let mut entry = template.clone();
        entry.name = format!("fusion-{}", policy.name());
        entry
            .config
            .insert("policy".into(), toml::Value::String(policy.name().into()));
        entry
            .config
            .insert("output_topic".into(), toml::Value::String(pose_topic(policy)));
        lf.services.push(entry);
        lf.topics.extra.insert(pose_topic(policy), lf.topics.pose);
    }
    Ok(lf)
}

fn print_table(reports: &[(Policy, PolicyReport)]) {
    println!(
        "{:<12} {:>7} {:>7} | {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9} {:>9} | {:>9} {:>9}",
        "policy",
        "poses",
        "flagged",
        "pos rms",
        "pos p95",
        "pos max",
        "roll rms",
        "pitch rms",
        "yaw rms",
        "yaw max",
        "e2e p50",
        "e2e p99"
    );
    println!(
        "{:<12} {:>7} {:>7} | {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9} {:>9} | {:>9} {:>9}",
        "", "", "", "mm", "mm", "mm", "deg", "deg", "deg", "deg", "µs", "µs"
    );
    for (policy, r) in reports {
        for (label, e) in [("", &r.unflagged), ("*", &r.all)] {
            println!(
                "{:<12} {:>7} {:>7} | {:>9.3} {:>9.3} {:>9.3} | {:>9.5} {:>9.5} {:>9.5} {:>9.5} | {:>9.0} {:>9.0}",
                format!("{}{label}", policy.name()),
                e.n,
                r.flagged,
                e.position_mm.rms,
                e.position_mm.p95,
                e.position_mm.max,
                e.roll_deg.rms,
                e.pitch_deg.rms,
                e.yaw_deg.rms,
                e.yaw_deg.max,
                r.end_to_end_p50_us.unwrap_or(f64::NAN),
                r.end_to_end_p99_us.unwrap_or(f64::NAN),
            );
        }
    }
    println!("(* = all valid poses, flagged ones included; errors are against the simulator's truth)");
    for (policy, r) in reports {
        let flags = serde_json::to_string(&r.flag_counts).unwrap_or_default();
        println!("{:<12} flags: {flags}", policy.name());
    }
    print_consistency(reports);
}

/// Per policy: 3σ coverage and RMS of error/σ per DOF over the unflagged poses, NEES outliers
/// and poses beyond 5σ.
fn print_consistency(reports: &[(Policy, PolicyReport)]) {
    println!(
        "{:<22} {:>7} {:>7} | {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>7} {:>6}",
        "consistency", "n", "share", "x", "y", "z", "roll", "pitch", "yaw", "NEES>", ">5σ"
    );
    for (policy, r) in reports {
        for (label, pick) in [
            (
                "cover 3σ",
                (|c: &DofConsistency| c.coverage_3sigma) as fn(&DofConsistency) -> f64,
            ),
            ("rms e/σ", |c: &DofConsistency| c.normalised_rms),
        ] {
            let cells: Vec<String> = crate::stats::DOFS
                .iter()
                .map(|d| format!("{:>7.3}", r.consistency.get(*d).map_or(f64::NAN, pick)))
                .collect();
            println!(
                "{:<22} {:>7} {:>6.1}% | {} | {:>6.2}% {:>6}",
                format!("{} {label}", policy.name()),
                r.unflagged.n,
                r.unflagged_share * 100.0,
                cells.join(" "),
                r.nees_outliers_unflagged * 100.0,
                r.beyond_5sigma_unflagged
            );
        }
    }
    println!("(over unflagged poses; share = unflagged / published; NEES> = 6-DOF NEES above 19.8)");
}

/// The launch file of run `i`: its scene's seed moved on by `i`.
fn with_seed(mut lf: LaunchFile, file: &std::path::Path, i: u32) -> Result<(LaunchFile, i64)> {
    let Some(scene) = lf.scene.as_mut() else {
        bail!("{}: no [scene] to evaluate against", file.display());
    };
    let base = match scene.get("seed") {
        None => 1,
        Some(toml::Value::Integer(s)) => *s,
        Some(other) => bail!("{}: [scene] seed must be an integer, not {other}", file.display()),
    };
    let seed = base
        .checked_add(i64::from(i))
        .with_context(|| format!("{}: seed {base} + {i} overflows", file.display()))?;
    scene.insert("seed".into(), toml::Value::Integer(seed));
    Ok((lf, seed))
}

/// One run of a scenario: each policy's stream since the warm-up, and the host time of the
/// scene's time 0.
pub(crate) fn run_once(
    lf: &LaunchFile,
    instance: &str,
    policies: &[Policy],
    duration_s: f64,
    warmup_s: f64,
) -> Result<(Vec<PolicyStream>, u64)> {
    let (streams, epoch_ns, ()) = run_once_with(lf, instance, policies, duration_s, warmup_s, &[], |_| ())?;
    Ok((streams, epoch_ns))
}

/// A service killed with SIGKILL at a scene time (s), as a crash would.
pub(crate) struct ScheduledKill {
    pub service: String,
    pub at_s: f64,
}

/// [`run_once`] with faults beside the scene's: services killed at scene times, and a
/// companion (made from the run's epoch, host ns of scene time 0) that the run loop feeds
/// like the evaluation and hands back at the end.
pub(crate) fn run_once_with<C: for<'s> Observer<'s>>(
    lf: &LaunchFile,
    instance: &str,
    policies: &[Policy],
    duration_s: f64,
    warmup_s: f64,
    kills: &[ScheduledKill],
    companion: impl FnOnce(u64) -> C,
) -> Result<(Vec<PolicyStream>, u64, C)> {
    check_instance(instance)?;
    let duration = run_duration(Some(duration_s + warmup_s.max(0.0)))?;
    let pipeline = Pipeline::prepare(lf, instance)?;
    let epoch_ns = pipeline.epoch_ns();
    let rt = pipeline.runtime()?;
    let topics = EvaluationTopics::open(&rt, policies)?;
    let mut evaluation = Evaluation::new(&topics, warmup_s);
    let mut supervisor = pipeline.supervisor();
    for k in kills {
        supervisor.kill_at(&k.service, epoch_ns + (k.at_s.max(0.0) * 1e9) as u64)?;
    }
    let mut companion = companion(epoch_ns);
    let outcome = supervisor
        .run(&rt, &mut [&mut evaluation, &mut companion], duration)
        .context("evaluation run")?;
    if let Some(e) = outcome.failure {
        return Err(anyhow::Error::from(e).context("evaluation run"));
    }
    Ok((evaluation.into_streams(), epoch_ns, companion))
}

pub fn run(args: &EvaluateArgs) -> Result<()> {
    let policies: Vec<Policy> = if args.policies.is_empty() {
        Policy::ALL.to_vec()
    } else {
        args.policies.clone()
    };
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let base_instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("eval-{}", std::process::id()));
    let mut pooled: Vec<PolicyStream> = policies.iter().map(|_| PolicyStream::default()).collect();
    for i in 0..args.seeds {
        let (lf, seed) = with_seed(LaunchFile::load(&args.file)?, &args.file, i)?;
        let lf = with_fusion_per_policy(lf, &args.file, &policies)?;
        let instance = if args.seeds == 1 {
            base_instance.clone()
        } else {
            format!("{base_instance}-{i}")
        };
        tracing::info!(
            "evaluation run {}/{} (scene seed {seed}, instance {instance})",
            i + 1,
            args.seeds
        );
        let (streams, _) = run_once(&lf, &instance, &policies, args.duration, args.warmup)?;
        if i == 0
            && let Some(dir) = &args.plots
        {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            for (policy, s) in policies.iter().zip(&streams) {
                let path = dir.join(format!("{}.svg", policy.name()));
                crate::eval_plot::error_bands_svg(&path, policy.name(), &s.errors.rows)?;
                tracing::info!("wrote {}", path.display());
            }
        }
        if let Some(dir) = &args.errors {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            for (policy, s) in policies.iter().zip(&streams) {
                let path = dir.join(format!("{}.csv", policy.name()));
                write_errors_csv(&path, i, &s.errors.rows, i > 0)?;
            }
        }
        for (p, s) in pooled.iter_mut().zip(streams) {
            p.absorb(s);
        }
    }
    let reports: Vec<(Policy, PolicyReport)> = policies
        .iter()
        .zip(&pooled)
        .map(|(p, s)| (*p, PolicyReport::of(s)))
        .collect();
    if args.seeds > 1 {
        println!(
            "pooled over {} runs (scene seeds from the launch file's on)",
            args.seeds
        );
    }
    print_table(&reports);
    let rms_of = |name: &str| {
        reports
            .iter()
            .find(|(p, _)| p.name() == name)
            .map_or(f64::NAN, |(_, r)| r.all.position_mm.rms)
    };
    // Over all valid poses: `latest`'s are flagged (rightly) while the prism moves.
    let ratio = rms_of("latest") / rms_of("interpolate");
    println!("position RMS ratio latest / interpolate (all valid poses): {ratio:.1}");
    if let Some(path) = &args.json {
        let out = EvaluationJson {
            policies: reports.iter().map(|(p, r)| (p.name().to_string(), r)).collect(),
            position_ratio_latest_over_interpolate: ratio,
        };
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// `--errors`: a CSV row per valid pose (pose − truth, σ, flags); `append` adds a run's rows.
pub(crate) fn write_errors_csv(
    path: &std::path::Path,
    run: u32,
    rows: &[crate::stats::ErrorRow],
    append: bool,
) -> Result<()> {
    use std::io::Write;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let mut out = std::io::BufWriter::new(file);
    if !append {
        writeln!(
            out,
            "run,t_s,clean,flags,ex_m,ey_m,ez_m,eroll_rad,epitch_rad,eyaw_rad,sx_m,sy_m,sz_m,sroll_rad,spitch_rad,syaw_rad,nees"
        )?;
    }
    let t0 = rows.iter().map(|r| r.time_ns).min().unwrap_or(0);
    for r in rows {
        write!(
            out,
            "{run},{:.4},{},{}",
            (r.time_ns - t0) as f64 * 1e-9,
            u8::from(r.clean),
            r.flags
        )?;
        for e in r.error {
            write!(out, ",{e:e}")?;
        }
        for k in 0..6 {
            write!(out, ",{:e}", r.sigma(k))?;
        }
        // Empty where the covariance is not positive definite (it counts as an outlier).
        match r.nees() {
            Some(nees) => writeln!(out, ",{nees:e}")?,
            None => writeln!(out, ",")?,
        }
    }
    out.flush()
        .with_context(|| format!("cannot write {}", path.display()))
}

/// `--json`: one object per policy by name, and the latest / interpolate position ratio.
#[derive(Serialize)]
struct EvaluationJson<'a> {
    #[serde(flatten)]
    policies: BTreeMap<String, &'a PolicyReport>,
    position_ratio_latest_over_interpolate: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::ErrorRow;

    #[test]
    fn the_errors_csv_holds_every_run_s_rows_under_one_header() {
        let dir = std::env::temp_dir().join(format!("tspose-errors-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("estimate.csv");
        let mut covariance = [0.0; 36];
        for k in 0..6 {
            covariance[7 * k] = 4e-6;
        }
        let row = |t: u64, ex: f64| ErrorRow {
            clean: t == 0,
            flags: 1,
            time_ns: 1_000_000_000 + t * 10_000_000,
            error: [ex, 0.0, 0.0, 0.0, 0.0, 0.0],
            covariance,
        };
        write_errors_csv(&path, 0, &[row(0, 1e-3), row(1, 2e-3)], false).unwrap();
        write_errors_csv(&path, 1, &[row(0, -1e-3)], true).unwrap();
        let header = [
            "run",
            "t_s",
            "clean",
            "flags",
            "ex_m",
            "ey_m",
            "ez_m",
            "eroll_rad",
            "epitch_rad",
            "eyaw_rad",
            "sx_m",
            "sy_m",
            "sz_m",
            "sroll_rad",
            "spitch_rad",
            "syaw_rad",
            "nees",
        ];
        let rows = crate::csv_io::read_rows(&path, &header).unwrap();
        let fields: Vec<(&str, f64, f64, f64, f64)> = rows
            .iter()
            .map(|(_, f)| {
                (
                    f[0].as_str(),
                    f[1].parse().unwrap(),
                    f[4].parse().unwrap(),
                    f[10].parse().unwrap(),
                    f[16].parse().unwrap(),
                )
            })
            .collect();
        assert_eq!(
            fields,
            vec![
                ("0", 0.0, 1e-3, 2e-3, 0.25),
                ("0", 0.01, 2e-3, 2e-3, 1.0),
                ("1", 0.0, -1e-3, 2e-3, 0.25)
            ]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
