//! `tspose evaluate LAUNCH.toml`: one run of the scenario feeding one fusion service per
//! alignment policy (the same inputs for all three), then the error against truth per DOF
//! (all valid poses, and those without quality flags) and the latency each policy costs.

use crate::launchfile::LaunchFile;
use crate::runner::{RunArgs, run_launch};
use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::path::PathBuf;
use tspose_fusion::Policy;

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
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

pub fn run(args: &EvaluateArgs) -> Result<()> {
    let mut lf = LaunchFile::load(&args.file)?;
    let Some(idx) = lf.services.iter().position(|s| s.kind == "fusion") else {
        bail!("{}: no fusion service to evaluate", args.file.display());
    };
    let template = lf.services.remove(idx);
    let mut topics = Vec::new();
    for policy in Policy::ALL {
        let mut entry = template.clone();
        entry.name = format!("fusion-{}", policy.name());
        let topic = format!("pose-{}", policy.name());
        entry
            .config
            .insert("policy".into(), toml::Value::String(policy.name().into()));
        entry
            .config
            .insert("output_topic".into(), toml::Value::String(topic.clone()));
        lf.services.push(entry);
        lf.topics.extra.insert(topic.clone(), lf.topics.pose);
        topics.push(topic);
    }
    // The summary's own `pose` topic stays unused; the policies publish on their topics.
    let run_args = RunArgs {
        file: args.file.clone(),
        instance: args
            .instance
            .clone()
            .or_else(|| Some(format!("eval-{}", std::process::id()))),
        duration: Some(args.duration + args.warmup),
        summary_json: None,
        quiet: true,
        warmup_s: args.warmup,
    };
    let reports = run_launch(&run_args, &lf, &topics).context("evaluation run")?;
    let mut out = serde_json::Map::new();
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
    for (policy, r) in Policy::ALL.iter().zip(&reports) {
        for (label, e) in [("unflagged", &r.errors_clean), ("all", &r.errors_all)] {
            println!(
                "{:<12} {:>7} {:>7} | {:>9.3} {:>9.3} {:>9.3} | {:>9.5} {:>9.5} {:>9.5} {:>9.5} | {:>9.0} {:>9.0}",
                format!("{}{}", policy.name(), if label == "all" { "*" } else { "" }),
                e["n"],
                r.flagged,
                num(&e["position_mm"]["rms"]),
                num(&e["position_mm"]["p95"]),
                num(&e["position_mm"]["max"]),
                num(&e["roll_deg"]["rms"]),
                num(&e["pitch_deg"]["rms"]),
                num(&e["yaw_deg"]["rms"]),
                num(&e["yaw_deg"]["max"]),
                num(&r.latency_us["end_to_end"]["p50"]),
                num(&r.latency_us["end_to_end"]["p99"]),
            );
        }
        let c = &r.errors_clean;
        out.insert(
            policy.name().into(),
            json!({
                "position_rms_mm": c["position_mm"]["rms"],
                "roll_rms_deg": c["roll_deg"]["rms"],
                "pitch_rms_deg": c["pitch_deg"]["rms"],
                "yaw_rms_deg": c["yaw_deg"]["rms"],
                "end_to_end_p50_us": r.latency_us["end_to_end"]["p50"],
                "end_to_end_p99_us": r.latency_us["end_to_end"]["p99"],
                "poses": r.poses,
                "flagged": r.flagged,
                "flag_counts": r.flag_counts,
                "unflagged": c,
                "all": r.errors_all,
                "latency_us": r.latency_us,
            }),
        );
    }
    println!("(* = all valid poses, flagged ones included; errors are against the simulator's truth)");
    for (policy, r) in Policy::ALL.iter().zip(&reports) {
        println!("{:<12} flags: {}", policy.name(), r.flag_counts);
    }
    let (lat, interp) = (
        &out["latest"]["position_rms_mm"],
        &out["interpolate"]["position_rms_mm"],
    );
    let ratio = num(lat) / num(interp);
    println!("position RMS ratio latest / interpolate: {ratio:.1}");
    out.insert("position_ratio_latest_over_interpolate".into(), json!(ratio));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&Value::Object(out))?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}
