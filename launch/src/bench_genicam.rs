//! `tspose bench genicam` (cargo feature `genicam`): the camera service against Aravis's fake
//! GigE Vision camera on loopback (`arv-fake-gv-camera-0.8`, Debian `aravis-tools`), copying
//! each frame out of Aravis's buffers against Aravis writing into shared memory (zero copy),
//! in alternating rounds of one run: completion (the buffer popped, `acquired`) → published
//! latency at the frame topic, and the camera service's CPU per frame.

use crate::bench_scaling::quantile;
use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tspose_ipc_types::stage;

#[derive(clap::Args)]
pub struct GenicamBenchArgs {
    /// Short rounds (CI smoke test).
    #[arg(long)]
    quick: bool,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Frame size (px) and rate asked of the fake camera.
    #[arg(long, default_value_t = 1280)]
    width_px: u32,
    #[arg(long, default_value_t = 1024)]
    height_px: u32,
    #[arg(long, default_value_t = 50.0)]
    fps: f64,
}

const FAKE: &str = "arv-fake-gv-camera-0.8";

/// The fake camera (killed on drop).
struct FakeCamera(Child);

impl Drop for FakeCamera {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

struct Round {
    zero_copy: bool,
    latencies_us: Vec<f64>,
    copies: usize,
    cpu_percent: f64,
    frames_per_s: f64,
}

fn round(args: &GenicamBenchArgs, serial: &str, zero_copy: bool, seconds: f64, n: usize) -> Result<Round> {
    let instance = format!("bench-genicam-{}-{n}", std::process::id());
    let dir = std::env::temp_dir().join(format!("tspose-bench-genicam-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let file = dir.join(format!("round{n}.toml"));
    std::fs::write(
        &file,
        format!(
            "instance = \"{instance}\"\n\n[[service]]\nname = \"camera\"\nkind = \"camera\"\n\n\
             [service.config]\nsource = \"genicam\"\nclock = {{ device_clock = true, min_delay_ms = 3.0 }}\n\n\
             [service.config.genicam]\ndevice_id = \"Aravis-Fake-{serial}\"\nwidth_px = {}\nheight_px = {}\n\
             fps = {}\nbuffers = 8\nzero_copy = {zero_copy}\n\n\
             # As the replay pipeline runs: idle cores poll, so a wake-up is not a vCPU's exit.\n\
             [realtime]\ncpu_dma_latency_us = 0\n",
            args.width_px, args.height_px, args.fps
        ),
    )?;
    let summary = dir.join(format!("round{n}.summary.json"));
    let mut run = crate::cmd_bench::spawn_run(&file, &instance, Some(seconds + 3.0), &summary)?;
    let rt = tspose_node::Runtime::new_tool(
        &instance,
        &format!("bench-genicam-{}", std::process::id()),
        Default::default(),
    )?;
    let t0 = Instant::now();
    let frames = loop {
        match rt.attach_frame_subscriber() {
            Ok(f) => break f,
            Err(_) if t0.elapsed() < Duration::from_secs(20) => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => return Err(e).context("the camera's frame topic did not appear"),
        }
    };
    let (mut latencies_us, mut copies) = (Vec::new(), 0);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds {
        // Woken by the frame topic's event (the stamps are the camera's, not this wait's).
        frames
            .listener()
            .timed_wait(|_| {}, Duration::from_millis(100))
            .map_err(|e| anyhow::anyhow!("frame listener: {e:?}"))?;
        frames.drain(|h, _| {
            let t = &h.trail.stamps_ns;
            latencies_us.push(t[stage::SOURCE_PUBLISHED].saturating_sub(t[stage::ACQUIRED]) as f64 * 1e-3);
            copies += usize::from(t[stage::COPY_STARTED] != 0);
        })?;
    }
    drop(frames);
    let status = run.wait()?;
    if !status.success() {
        bail!("tspose run {} failed ({status})", file.display());
    }
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary)?)?;
    let _ = std::fs::remove_dir_all(&dir);
    latencies_us.sort_by(f64::total_cmp);
    Ok(Round {
        zero_copy,
        latencies_us,
        copies,
        cpu_percent: s["cpu_percent"]["camera"].as_f64().unwrap_or(f64::NAN),
        frames_per_s: s["rates_hz"]["frames"].as_f64().unwrap_or(f64::NAN),
    })
}

pub fn run(args: &GenicamBenchArgs) -> Result<()> {
    let serial = format!("B{}", std::process::id() % 100_000);
    let fake = Command::new(FAKE)
        .args(["-i", "127.0.0.1", "-s", &serial])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {FAKE} (Debian aravis-tools)"))?;
    let _fake = FakeCamera(fake);
    std::thread::sleep(Duration::from_millis(500));
    let (rounds, seconds) = if args.quick { (1, 3.0) } else { (3, 8.0) };
    println!(
        "tspose bench genicam on {}: {FAKE} on loopback, {}×{} Mono8 at {} fps, {rounds} round(s) of {seconds} s per path",
        tspose_benches::machine_description(),
        args.width_px,
        args.height_px,
        args.fps
    );
    let mut results = Vec::new();
    for r in 0..rounds {
        let order = if r % 2 == 0 { [false, true] } else { [true, false] };
        for zero_copy in order {
            results.push(round(args, &serial, zero_copy, seconds, results.len())?);
        }
    }
    let path = |zero_copy: bool| {
        let rs: Vec<&Round> = results.iter().filter(|r| r.zero_copy == zero_copy).collect();
        let mut all: Vec<f64> = rs.iter().flat_map(|r| r.latencies_us.iter().copied()).collect();
        all.sort_by(f64::total_cmp);
        let frames = all.len();
        let copies: usize = rs.iter().map(|r| r.copies).sum();
        let cpu = rs.iter().map(|r| r.cpu_percent).sum::<f64>() / rs.len().max(1) as f64;
        let fps = rs.iter().map(|r| r.frames_per_s).sum::<f64>() / rs.len().max(1) as f64;
        json!({
            "frames": frames,
            "frames_copied": copies,
            "completion_to_published_p50_us": quantile(&all, 0.5),
            "completion_to_published_p99_us": quantile(&all, 0.99),
            "camera_cpu_percent": cpu,
            "frames_per_s": fps,
            "cpu_us_per_frame": cpu / 100.0 * 1e6 / fps,
        })
    };
    let (copy, zero) = (path(false), path(true));
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "{:<12} {:>8} {:>8} {:>12} {:>12} {:>10} {:>12}",
        "path", "frames", "copied", "p50 µs", "p99 µs", "camera %", "CPU µs/frame"
    );
    for (name, v) in [("copy", &copy), ("zero copy", &zero)] {
        println!(
            "{name:<12} {:>8} {:>8} {:>12.1} {:>12.1} {:>10.2} {:>12.1}",
            v["frames"].as_u64().unwrap_or(0),
            v["frames_copied"].as_u64().unwrap_or(0),
            f(v, "completion_to_published_p50_us"),
            f(v, "completion_to_published_p99_us"),
            f(v, "camera_cpu_percent"),
            f(v, "cpu_us_per_frame")
        );
    }
    let ratio = f(&copy, "completion_to_published_p50_us") / f(&zero, "completion_to_published_p50_us");
    println!(
        "completion → published p50, copy / zero copy: {ratio:.1}× (target ≥ 3): {}; zero-copy frames copied: {} (target 0)",
        if ratio >= 3.0 { "met" } else { "MISSED" },
        zero["frames_copied"]
    );
    let out = json!({
        "machine": tspose_benches::machine_description(),
        "camera": FAKE,
        "width_px": args.width_px,
        "height_px": args.height_px,
        "fps": args.fps,
        "rounds": rounds,
        "copy": copy,
        "zero_copy": zero,
        "p50_ratio_copy_over_zero_copy": ratio,
    });
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
        println!("results: {}", p.display());
    }
    Ok(())
}
