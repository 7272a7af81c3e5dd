//! `tspose bench scaling`: how cost grows with the frame rate (100, 300 and 1000 fps, the last
//! with a 256×256 region of interest) and with the number of pose subscribers (1, 4, 16), on
//! the simulated demo scene: end-to-end latency at the fusion's output and at every
//! subscriber's receipt, CPU per service, losses; one SVG per sweep.

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tspose_ipc_types::client::PoseSubscriber;
use tspose_ipc_types::stage;
use tspose_node::ports::GapCounter;

#[derive(clap::Args)]
pub struct ScalingArgs {
    /// Short runs (CI smoke test).
    #[arg(long)]
    quick: bool,
    /// Write the results here (`{"fps": [...], "subscribers": [...]}`).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write `scaling-fps.svg` and `scaling-subscribers.svg` here (default: beside --json, or
    /// the current directory).
    #[arg(long)]
    plots: Option<PathBuf>,
    /// The directory holding `demo.toml` (default: `launch/` or `.`).
    #[arg(long)]
    launch_dir: Option<PathBuf>,
}

/// The region of interest of the 1000 fps case, centred on the demo's spot.
const ROI_PX: [u32; 4] = [512, 384, 256, 256];

#[derive(Debug, Clone, Copy)]
struct Case {
    fps: f64,
    roi: bool,
    subscribers: usize,
}

/// One case's figures, pooled over its rounds.
#[derive(Debug, Clone)]
struct Measured {
    case: Case,
    /// The launcher's run summary of each round.
    summaries: Vec<Value>,
    /// `acquired` → `pose published` from the trails of the poses the first subscriber
    /// received after each round's warm-up (µs): the pipeline's own end-to-end latency.
    pipeline_p50_us: f64,
    pipeline_p99_us: f64,
    /// Latency from `acquired` to each subscriber's receipt (µs), all subscribers pooled.
    at_subscribers_p50_us: f64,
    at_subscribers_p99_us: f64,
    /// Per subscriber: (p50, p99) µs.
    per_subscriber: Vec<(f64, f64)>,
    /// Poses counted (after the warm-up) at the first subscriber.
    poses_counted: usize,
    /// Poses a subscriber missed (sequence gaps), summed.
    subscriber_gaps: u64,
}

impl Measured {
    /// The mean over the rounds of a number in the run summary.
    fn summary_mean(&self, at: impl Fn(&Value) -> &Value) -> f64 {
        let v: Vec<f64> = self.summaries.iter().filter_map(|s| at(s).as_f64()).collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    }

    fn cpu(&self, service: &str) -> f64 {
        self.summary_mean(|s| &s["cpu_percent"][service])
    }

    fn losses(&self) -> u64 {
        self.summaries
            .iter()
            .flat_map(|s| ["frames", "spots", "poses"].map(|k| s["dropped"][k].as_u64().unwrap_or(0)))
            .sum()
    }

    fn to_json(&self) -> Value {
        let (w, h) = if self.case.roi {
            (ROI_PX[2], ROI_PX[3])
        } else {
            (1280, 1024)
        };
        let cpu: serde_json::Map<String, Value> = ["camera", "spot", "inclinometer", "station", "fusion"]
            .iter()
            .map(|k| (k.to_string(), json!(self.cpu(k))))
            .collect();
        json!({
            "fps": self.case.fps,
            "frame_px": [w, h],
            "subscribers": self.case.subscribers,
            "rounds": self.summaries.len(),
            "poses_counted": self.poses_counted,
            "end_to_end_p50_us": self.pipeline_p50_us,
            "end_to_end_p99_us": self.pipeline_p99_us,
            "at_subscribers_p50_us": self.at_subscribers_p50_us,
            "at_subscribers_p99_us": self.at_subscribers_p99_us,
            "per_subscriber_p50_p99_us": self.per_subscriber,
            "cpu_percent": cpu,
            "render_cpu_percent": self.summary_mean(|s| &s["render_cpu_percent"]),
            "losses": self.losses(),
            "subscriber_gaps": self.subscriber_gaps,
            "summaries": self.summaries,
        })
    }
}

/// The `q` quantile of sorted values (NaN for none).
pub(crate) fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The demo launch file turned into one case: its frame rate, region of interest, topic sizes
/// for the subscribers, and a yaw swing that keeps the spot inside the region.
fn launch_text(demo: &str, case: Case) -> Result<String> {
    let mut text = demo.to_string();
    for (from, to) in [
        ("fps = 100.0", format!("fps = {:.1}", case.fps)),
        ("amplitude_deg = 2.0", "amplitude_deg = 0.5".to_string()),
    ] {
        if !text.contains(from) {
            bail!("demo.toml has no `{from}` to change");
        }
        text = text.replacen(from, &to, 1);
    }
    if case.roi {
        let [x, y, w, h] = ROI_PX;
        text = text.replacen(
            "[scene.camera]\n",
            &format!("[scene.camera]\nroi_px = [{x}, {y}, {w}, {h}]\n"),
            1,
        );
    }
    // Buffers for a millisecond-scale hiccup at 1000 fps, and room for the subscribers.
    let frames_buffer = if case.roi { 16 } else { 2 };
    let topics = format!(
        "[topics]\nframes = {{ max_subscribers = 3, buffer = {frames_buffer} }}\nspot = {{ buffer = 64 }}\n\
         pose = {{ max_subscribers = {}, buffer = 256 }}\n\n",
        case.subscribers + 8
    );
    // Idle cores poll, as in the replayed real-time rows of `tspose bench`: what is measured
    // is the pipeline, not how long a VM's idle vCPU takes to be scheduled again.
    let topics = format!("[realtime]\ncpu_dma_latency_us = 0\n\n{topics}");
    let at = text.find("[[service]]").context("demo.toml has no [[service]]")?;
    text.insert_str(at, &topics);
    Ok(text)
}

/// Poses of the first second of each round are left out: the subscribers connect, the
/// clock mappings settle and the pages fault in while the pipeline starts.
const WARMUP_NS: u64 = 1_000_000_000;

/// One round's raw figures of one case.
struct Round {
    summary: Value,
    /// Per subscriber: latency at its receipt (µs), after the warm-up.
    at_subscriber_us: Vec<Vec<f64>>,
    /// The pipeline's `acquired` → `pose published` (µs) of the first subscriber's poses.
    pipeline_us: Vec<f64>,
    gaps: u64,
}

/// Runs one round of a case for `seconds` with its subscribers attached.
fn run_round(launch_dir: &Path, dir: &Path, case: Case, seconds: f64, round: usize) -> Result<Round> {
    let tag = format!(
        "scaling-{}fps-{}sub{}-r{round}",
        case.fps,
        case.subscribers,
        if case.roi { "-roi" } else { "" }
    );
    let instance = format!("bench-{}-{}", tag.replace('.', "_"), std::process::id());
    let demo = std::fs::read_to_string(launch_dir.join("demo.toml"))?;
    // Beside demo.toml, so that its relative paths resolve.
    let file = launch_dir.join(format!(".bench-{tag}-{}.toml", std::process::id()));
    std::fs::write(&file, launch_text(&demo, case)?)?;
    let summary = dir.join(format!("{tag}.summary.json"));
    let mut run = crate::cmd_bench::spawn_run(&file, &instance, Some(seconds + 4.0), &summary)?;
    let stop = Arc::new(AtomicBool::new(false));
    type Probe = (Vec<f64>, Vec<f64>, u64);
    let probes: Vec<_> = (0..case.subscribers)
        .map(|i| {
            let (instance, stop) = (instance.clone(), stop.clone());
            std::thread::Builder::new()
                .name(format!("pose-sub-{i}"))
                .spawn(move || -> Result<Probe> {
                    let poses = PoseSubscriber::connect_within(&instance, Duration::from_secs(30))?;
                    let (mut at_receipt, mut pipeline) = (Vec::new(), Vec::new());
                    let (gaps, mut first_ns) = (GapCounter::default(), None::<u64>);
                    while !stop.load(Ordering::Relaxed) {
                        while let Some(p) = poses.next_timeout(Duration::from_millis(100))? {
                            let now = tspose_node::monotonic_ns();
                            let stamps = &p.trail.stamps_ns;
                            let acquired = stamps[stage::ACQUIRED];
                            gaps.count(p.sequence);
                            let first = *first_ns.get_or_insert(acquired);
                            if acquired < first.saturating_add(WARMUP_NS) {
                                continue;
                            }
                            at_receipt.push(now.saturating_sub(acquired) as f64 * 1e-3);
                            // The pipeline's own latency is the same at every subscriber.
                            if i == 0 {
                                pipeline.push(
                                    stamps[stage::POSE_PUBLISHED].saturating_sub(acquired) as f64 * 1e-3,
                                );
                            }
                        }
                    }
                    Ok((at_receipt, pipeline, gaps.skipped()))
                })
        })
        .collect::<Result<_, _>>()?;
    let status = run.wait()?;
    stop.store(true, Ordering::Relaxed);
    let _ = std::fs::remove_file(&file);
    let (mut at_subscriber_us, mut pipeline_us, mut gaps) = (Vec::new(), Vec::new(), 0);
    for p in probes {
        let (at_receipt, pipeline, g) = p
            .join()
            .map_err(|_| anyhow::anyhow!("a subscriber thread panicked"))??;
        pipeline_us.extend(pipeline);
        at_subscriber_us.push(at_receipt);
        gaps += g;
    }
    if !status.success() {
        bail!("tspose run {} failed ({status})", file.display());
    }
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(&summary)?)?;
    Ok(Round {
        summary,
        at_subscriber_us,
        pipeline_us,
        gaps,
    })
}

/// One case's rounds pooled.
fn pool(case: Case, rounds: Vec<Round>) -> Measured {
    let sorted = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v
    };
    let mut per_subscriber_us = vec![Vec::new(); case.subscribers];
    let (mut pipeline, mut summaries, mut subscriber_gaps) = (Vec::new(), Vec::new(), 0);
    for r in rounds {
        for (all, one) in per_subscriber_us.iter_mut().zip(r.at_subscriber_us) {
            all.extend(one);
        }
        pipeline.extend(r.pipeline_us);
        summaries.push(r.summary);
        subscriber_gaps += r.gaps;
    }
    let per_subscriber_us: Vec<Vec<f64>> = per_subscriber_us.into_iter().map(sorted).collect();
    let pooled = sorted(per_subscriber_us.concat());
    let pipeline = sorted(pipeline);
    Measured {
        case,
        summaries,
        pipeline_p50_us: quantile(&pipeline, 0.5),
        pipeline_p99_us: quantile(&pipeline, 0.99),
        at_subscribers_p50_us: quantile(&pooled, 0.5),
        at_subscribers_p99_us: quantile(&pooled, 0.99),
        per_subscriber: per_subscriber_us
            .iter()
            .map(|l| (quantile(l, 0.5), quantile(l, 0.99)))
            .collect(),
        poses_counted: pipeline.len(),
        subscriber_gaps,
    }
}

fn table(title: &str, rows: &[Measured]) {
    println!("\n{title}");
    println!(
        "{:>6} {:>10} {:>5} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "fps",
        "frame",
        "subs",
        "e2e p50",
        "e2e p99",
        "@sub p50",
        "@sub p99",
        "camera%",
        "render%",
        "spot%",
        "fusion%",
        "losses"
    );
    for m in rows {
        let frame = if m.case.roi { "256×256" } else { "1280×1024" };
        println!(
            "{:>6.0} {:>10} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7}",
            m.case.fps,
            frame,
            m.case.subscribers,
            m.pipeline_p50_us,
            m.pipeline_p99_us,
            m.at_subscribers_p50_us,
            m.at_subscribers_p99_us,
            m.cpu("camera"),
            m.summary_mean(|s| &s["render_cpu_percent"]),
            m.cpu("spot"),
            m.cpu("fusion"),
            m.losses() + m.subscriber_gaps
        );
    }
}

/// p50 and p99 at the subscribers against the swept quantity (log x axis).
fn plot(
    path: &Path,
    title: &str,
    x_label: &str,
    rows: &[Measured],
    x: impl Fn(&Measured) -> f64,
) -> Result<()> {
    let e = |err: &dyn std::fmt::Display| anyhow::anyhow!("cannot draw {}: {err}", path.display());
    let xs: Vec<f64> = rows.iter().map(&x).collect();
    let (x0, x1) = (
        xs.iter().copied().fold(f64::INFINITY, f64::min) / 1.5,
        xs.iter().copied().fold(0.0, f64::max) * 1.5,
    );
    let y1 = rows
        .iter()
        .map(|m| m.at_subscribers_p99_us.max(m.pipeline_p99_us))
        .filter(|v| v.is_finite())
        .fold(1.0, f64::max)
        * 1.2;
    let root = SVGBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d((x0..x1).log_scale(), 0.0..y1)
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("latency from acquired (µs)")
        .draw()
        .map_err(|x| e(&x))?;
    type Series = (&'static str, RGBColor, fn(&Measured) -> f64);
    let series: [Series; 4] = [
        ("fusion output p50", BLUE, |m| m.pipeline_p50_us),
        ("fusion output p99", RGBColor(120, 120, 255), |m| {
            m.pipeline_p99_us
        }),
        ("at subscribers p50", RED, |m| m.at_subscribers_p50_us),
        ("at subscribers p99", RGBColor(255, 140, 140), |m| {
            m.at_subscribers_p99_us
        }),
    ];
    for (name, color, y) in series {
        let pts: Vec<(f64, f64)> = rows.iter().map(|m| (x(m), y(m))).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        chart
            .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, color.filled())))
            .map_err(|x| e(&x))?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

pub fn run(args: &ScalingArgs) -> Result<()> {
    let launch_dir = crate::cmd_bench::find_launch_dir(args.launch_dir.as_deref())?;
    let dir = std::env::temp_dir().join(format!("tspose-scaling-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let seconds = if args.quick { 3.0 } else { 8.0 };
    // The subscriber counts alternate round by round, so that a spell of machine noise (a
    // VM's stolen time) falls on all of them alike, and their rounds are pooled.
    let rounds = if args.quick { 1 } else { 3 };
    println!(
        "tspose bench scaling on {}: simulated demo scene (policy estimate), {seconds} s per case, \
         subscriber counts alternated over {rounds} rounds, the first second of each run left out",
        tspose_benches::machine_description()
    );
    let result = (|| -> Result<(Vec<Measured>, Vec<Measured>)> {
        let mut by_fps = Vec::new();
        for (fps, roi) in [(100.0, false), (300.0, false), (1000.0, true)] {
            let case = Case {
                fps,
                roi,
                subscribers: 1,
            };
            by_fps.push(pool(case, vec![run_round(&launch_dir, &dir, case, seconds, 0)?]));
        }
        let cases = [1, 4, 16].map(|subscribers| Case {
            fps: 100.0,
            roi: false,
            subscribers,
        });
        let mut by_round: Vec<Vec<Round>> = cases.iter().map(|_| Vec::new()).collect();
        for round in 0..rounds {
            for (case, all) in cases.iter().zip(&mut by_round) {
                all.push(run_round(&launch_dir, &dir, *case, seconds, round)?);
            }
        }
        let by_subscribers = cases.into_iter().zip(by_round).map(|(c, r)| pool(c, r)).collect();
        Ok((by_fps, by_subscribers))
    })();
    let _ = std::fs::remove_dir_all(&dir);
    let (by_fps, by_subscribers) = result?;
    table("frame rate (1 pose subscriber)", &by_fps);
    table(
        &format!("pose subscribers (100 fps, 1280×1024, {rounds} rounds pooled)"),
        &by_subscribers,
    );
    let (one, sixteen) = (&by_subscribers[0], &by_subscribers[2]);
    let pipeline_ratio = sixteen.pipeline_p99_us / one.pipeline_p99_us;
    let ratio = sixteen.at_subscribers_p99_us / one.at_subscribers_p99_us;
    let verdict = |ok: bool| if ok { "met" } else { "MISSED" };
    let roi_losses = by_fps[2].losses() + by_fps[2].subscriber_gaps;
    println!(
        "16 / 1 subscribers, the pipeline's end-to-end p99 (at the fusion's output): {pipeline_ratio:.3} (target ≤ 1.20): {}; \
         at the subscribers' receipt (with the fan-out to 16): {ratio:.3}: {}\n1000 fps with the ROI: {roi_losses} losses (target 0): {}",
        verdict(pipeline_ratio <= 1.2),
        verdict(ratio <= 1.2),
        verdict(roi_losses == 0),
    );
    let plots = args
        .plots
        .clone()
        .or_else(|| args.json.as_ref().and_then(|j| j.parent().map(Path::to_path_buf)))
        .unwrap_or_else(|| PathBuf::from("."));
    let plots = if plots.as_os_str().is_empty() {
        PathBuf::from(".")
    } else {
        plots
    };
    std::fs::create_dir_all(&plots)?;
    let fps_svg = plots.join("scaling-fps.svg");
    let subs_svg = plots.join("scaling-subscribers.svg");
    plot(
        &fps_svg,
        "end-to-end latency against the frame rate (1000 fps: 256×256 ROI)",
        "frames per second",
        &by_fps,
        |m| m.case.fps,
    )?;
    plot(
        &subs_svg,
        "end-to-end latency against pose subscribers (100 fps)",
        "pose subscribers",
        &by_subscribers,
        |m| m.case.subscribers as f64,
    )?;
    println!("plots: {}, {}", fps_svg.display(), subs_svg.display());
    let out = json!({
        "machine": tspose_benches::machine_description(),
        "quick": args.quick,
        "seconds_per_case": seconds,
        "subscriber_rounds": rounds,
        "warmup_s": WARMUP_NS as f64 * 1e-9,
        "fps": by_fps.iter().map(Measured::to_json).collect::<Vec<_>>(),
        "subscribers": by_subscribers.iter().map(Measured::to_json).collect::<Vec<_>>(),
        "subscribers_16_over_1_p99_ratio": ratio,
        "subscribers_16_over_1_pipeline_p99_ratio": pipeline_ratio,
        "roi_1000fps_losses": roi_losses,
        "plots": [fps_svg, subs_svg],
    });
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("results: {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cases_change_the_demo_as_said() {
        let demo = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("demo.toml")).unwrap();
        let text = launch_text(
            &demo,
            Case {
                fps: 1000.0,
                roi: true,
                subscribers: 16,
            },
        )
        .unwrap();
        let lf: crate::launchfile::LaunchFile = toml::from_str(&text).unwrap();
        let scene = lf.scene.unwrap();
        assert_eq!(scene["camera"]["fps"].as_float(), Some(1000.0));
        assert_eq!(scene["camera"]["roi_px"].as_array().map(|a| a.len()), Some(4));
        assert_eq!(lf.topics.pose.max_subscribers, 24);
        assert_eq!(lf.topics.frames.buffer, 16);
        assert_eq!(lf.realtime.cpu_dma_latency_us, Some(0));
    }
}
