//! `tspose bench [--quick] --json FILE`: the load and latency benchmarks on replayed streams,
//! plus the frame hop and spot detection micro-benchmarks; tables on stdout, JSON out.

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// How cost grows with the frame rate and the number of pose subscribers.
    Scaling(crate::bench_scaling::ScalingArgs),
    /// The GenICam camera service against Aravis's fake camera: copy against zero copy
    /// (cargo feature `genicam`).
    #[cfg(feature = "genicam")]
    Genicam(crate::bench_genicam::GenicamBenchArgs),
}

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: Option<BenchCommand>,
    /// A short run (under a minute) for CI smoke tests.
    #[arg(long)]
    quick: bool,
    /// Write the results here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// A recording to replay (default: record a 10 s, 100 fps demo first).
    #[arg(long)]
    recording: Option<PathBuf>,
    /// The directory of the launch files `demo.toml` and `replay.toml` (default: `launch/`
    /// or `.`, whichever of the current directory holds them).
    #[arg(long)]
    launch_dir: Option<PathBuf>,
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("cannot find the tspose binary")
}

/// The launch files ship with the sources, not inside the binary: from `--launch-dir`, or
/// found relative to the current directory.
pub(crate) fn find_launch_dir(given: Option<&Path>) -> Result<PathBuf> {
    let holds_them = |d: &Path| d.join("demo.toml").is_file() && d.join("replay.toml").is_file();
    if let Some(d) = given {
        if !holds_them(d) {
            bail!("--launch-dir {}: no demo.toml and replay.toml there", d.display());
        }
        return Ok(d.to_path_buf());
    }
    [Path::new("launch"), Path::new(".")]
        .into_iter()
        .find(|d| holds_them(d))
        .map(Path::to_path_buf)
        .context(
            "cannot find demo.toml and replay.toml in ./launch or .: run from the workspace root or pass --launch-dir DIR",
        )
}

fn spawn(args: &[&str]) -> Result<Child> {
    Command::new(exe()?)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("spawn tspose")
}

/// `tspose run FILE --instance I --quiet --summary-json F [--duration S]`, output dropped.
pub(crate) fn spawn_run(
    file: &Path,
    instance: &str,
    duration_s: Option<f64>,
    summary: &Path,
) -> Result<Child> {
    let (file, summary) = (file.to_string_lossy(), summary.to_string_lossy());
    let duration = duration_s.map(|s| s.to_string());
    let mut args = vec![
        "run",
        &*file,
        "--instance",
        instance,
        "--quiet",
        "--summary-json",
        &*summary,
    ];
    if let Some(d) = &duration {
        args.extend(["--duration", d.as_str()]);
    }
    spawn(&args)
}

fn run_ok(args: &[&str]) -> Result<()> {
    let out = Command::new(exe()?)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()?;
    if !out.status.success() {
        bail!(
            "tspose {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(())
}

/// Retries `tspose record …` until the instance's topics exist.
fn start_recorder(instance: &str, out: &Path, topics: &str, duration_s: f64) -> Result<Child> {
    let t0 = Instant::now();
    loop {
        let mut c = spawn(&[
            "record",
            "--instance",
            instance,
            "--topics",
            topics,
            "--duration",
            &duration_s.to_string(),
            "--output",
            &out.to_string_lossy(),
        ])?;
        std::thread::sleep(Duration::from_millis(300));
        if c.try_wait()?.is_none() {
            return Ok(c);
        }
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("recorder cannot attach to {instance}");
        }
    }
}

fn wait_for_topics(instance: &str) -> Result<()> {
    let rt = tspose_node::Runtime::new_tool(
        instance,
        &format!("bench-probe-{}", std::process::id()),
        Default::default(),
    )?;
    let t0 = Instant::now();
    while rt
        .attach_subscriber::<tspose_ipc_types::Pose>(tspose_ipc_types::topic::POSE)
        .is_err()
    {
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("pipeline {instance} did not come up");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

fn record_demo(launch_dir: &Path, dir: &Path, seconds: f64) -> Result<PathBuf> {
    let instance = format!("bench-rec-{}", std::process::id());
    let file = dir.join("demo.mcap");
    let demo = launch_dir.join("demo.toml");
    let mut run = spawn(&[
        "run",
        &demo.to_string_lossy(),
        "--instance",
        &instance,
        "--quiet",
        "--duration",
        &(seconds + 3.0).to_string(),
    ])?;
    let mut rec = start_recorder(&instance, &file, "frames,tilt,station", seconds)?;
    rec.wait()?;
    run.wait()?;
    eprintln!("bench: recorded {seconds} s of the demo to {}", file.display());
    Ok(file)
}

/// What runs beside the processing pipeline of a replay.
#[derive(Clone, Copy, Default)]
struct Extras {
    /// A `foxglove` service on this port.
    foxglove_port: Option<u16>,
    /// And a client subscribed to every channel it advertises.
    foxglove_client: bool,
    /// `zenoh` and `ros2` services, a receiving instance and probes.
    bridges: Option<crate::bench_bridges::BridgeSetup>,
    /// Spot and fusion with `wait = "predictive"`.
    predictive: bool,
    /// The replay on one core, spot and fusion together on another.
    cpus: Option<CpuSplit>,
}

/// Where a replay row's processes run: spot alone on one core, the replay (standing in for the
/// camera's reader) and fusion on another. A service that polls for its input wants a core of
/// its own: spot and fusion polling on one core pass it back and forth by yielding (measured
/// here: end-to-end p50 ≈ 120 µs together, ≈ 50 µs apart); the replay's frame copy is over
/// before fusion's window opens.
#[derive(Clone, Copy, Debug)]
struct CpuSplit {
    source: usize,
    spot: usize,
    fusion: usize,
}

impl CpuSplit {
    /// The first and the last CPU this process may use; `None` on a single CPU.
    fn of_this_machine() -> Option<Self> {
        let cpus = tspose_node::affinity::allowed_cpus().ok()?;
        match (cpus.first(), cpus.last()) {
            (Some(&first), Some(&last)) if first != last => Some(Self {
                source: first,
                spot: last,
                fusion: first,
            }),
            _ => None,
        }
    }

    fn of(&self, kind: &str) -> usize {
        if kind == "spot" { self.spot } else { self.fusion }
    }

    fn to_json(split: Option<Self>) -> Value {
        split.map_or(
            Value::Null,
            |c| json!({"replay": [c.source], "spot": [c.spot], "fusion": [c.fusion]}),
        )
    }
}

/// The processing pipeline (spot + fusion with `policy`) fed by a replay.
#[allow(clippy::too_many_arguments)]
fn replay_run(
    launch_dir: &Path,
    recording: &Path,
    dir: &Path,
    tag: &str,
    policy: &str,
    speed: f64,
    frames: Option<u64>,
    seconds: f64,
    extras: Extras,
) -> Result<(Value, Value)> {
    let instance = format!("bench-{tag}-{}", std::process::id());
    let template = std::fs::read_to_string(launch_dir.join("replay.toml"))?;
    // Beside the original, so that its relative paths (calibration) still resolve.
    let file = launch_dir.join(format!(".bench-{tag}-{}.toml", std::process::id()));
    let mut text = template.replace("policy = \"interpolate\"", &format!("policy = \"{policy}\""));
    for kind in ["spot", "fusion"] {
        let mut settings = String::new();
        if extras.predictive {
            settings.push_str("wait = \"predictive\"\n");
        }
        if let Some(c) = extras.cpus {
            settings.push_str(&format!("cpus = [{}]\n", c.of(kind)));
        }
        if settings.is_empty() {
            continue;
        }
        let entry = format!("kind = \"{kind}\"\n");
        if !text.contains(&entry) {
            bail!(
                "replay.toml has no `{}` service to set `{}` on",
                kind,
                settings.trim()
            );
        }
        text = text.replace(&entry, &format!("{entry}{settings}"));
    }
    if let Some(port) = extras.foxglove_port {
        text = text.replace(
            "frames = { max_subscribers = 3, buffer = 4 }",
            "frames = { max_subscribers = 4, buffer = 4 }",
        );
        text.push_str(&format!(
            "\n[[service]]\nname = \"foxglove\"\nkind = \"foxglove\"\nconfig = {{ port = {port} }}\n"
        ));
    }
    if let Some(b) = extras.bridges {
        text.push_str(&b.services_toml());
    }
    std::fs::write(&file, text)?;
    let summary = dir.join(format!("{tag}.summary.json"));
    let report = dir.join(format!("{tag}.replay.json"));
    let cpu_before = tspose_benches::CpuTimes::now();
    let mut run = spawn_run(&file, &instance, Some(seconds), &summary)?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut client = None;
    let mut probe = None;
    let result = (|| -> Result<()> {
        wait_for_topics(&instance)?;
        if let Some(b) = extras.bridges {
            probe = Some(crate::bench_bridges::Probe::start(&instance, b, dir)?);
        }
        if let (Some(port), true) = (extras.foxglove_port, extras.foxglove_client) {
            let stop = stop.clone();
            let (subscribed, ready) = std::sync::mpsc::channel();
            client = Some(std::thread::spawn(move || {
                foxglove_client(port, &stop, &subscribed)
            }));
            // Connected and subscribed before the replay starts.
            ready
                .recv_timeout(Duration::from_secs(15))
                .context("the foxglove client did not subscribe")?;
        }
        let mut args = vec![
            "replay".to_string(),
            recording.to_string_lossy().into_owned(),
            "--instance".into(),
            instance.clone(),
            "--lossless".into(),
            "--speed".into(),
            speed.to_string(),
            // Frames at the pace of their exposure clock, as a camera delivers them (the
            // simulated camera's render time and the recorder's lag left out).
            "--pace".into(),
            "exposure".into(),
            "--report-json".into(),
            report.to_string_lossy().into_owned(),
        ];
        if let Some(n) = frames {
            args.extend(["--loop".into(), "--frames".into(), n.to_string()]);
        }
        if let Some(c) = extras.cpus {
            args.extend(["--cpus".into(), c.source.to_string()]);
        }
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        run_ok(&a)
    })();
    // SIGINT to our child launcher: it stops its services and writes the summary.
    if let Some(pid) = i32::try_from(run.id())
        .ok()
        .and_then(rustix::process::Pid::from_raw)
    {
        let _ = rustix::process::kill_process(pid, rustix::process::Signal::INT);
    }
    run.wait()?;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let received = match client.map(|c| c.join()) {
        Some(Ok(Ok(n))) => Some(n),
        Some(Ok(Err(e))) => bail!("foxglove client: {e:#}"),
        Some(Err(_)) => bail!("foxglove client thread panicked"),
        None => None,
    };
    let _ = std::fs::remove_file(&file);
    result?;
    let mut s: Value = serde_json::from_str(&std::fs::read_to_string(&summary)?)?;
    if let (Some(a), Some(b), Value::Object(m)) = (cpu_before, tspose_benches::CpuTimes::now(), &mut s) {
        m.insert("stolen_cpu_percent".into(), json!(a.stolen_percent_until(&b)));
    }
    if let (Some(n), Value::Object(m)) = (received, &mut s) {
        m.insert("foxglove_messages_received".into(), json!(n));
    }
    if let Some(p) = probe {
        let row = p.finish(&s)?;
        if let Value::Object(m) = &mut s {
            m.insert("bridges".into(), row);
        }
    }
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report)?)?;
    if let Value::Object(m) = &mut s {
        m.insert("recorded_frame_gaps".into(), r["recorded_frame_gaps"].clone());
    }
    Ok((s, r))
}

/// What a replay lost in the pipeline: frames, spots and poses dropped, and frames without a
/// pose; the frame sequence numbers the recording itself lacks (the live camera's losses,
/// seen by spot as gaps) are not the replay's.
fn replay_losses(summary: &Value, report: &Value) -> u64 {
    let n = |v: &Value| v.as_u64().unwrap_or(0);
    let d = &summary["dropped"];
    n(&d["frames"]).saturating_sub(n(&report["recorded_frame_gaps"]))
        + n(&d["spots"])
        + n(&d["poses"])
        + n(&report["frames"]).saturating_sub(n(&summary["poses"]))
}

/// End-to-end latency at 100 fps (policy estimate) with a `foxglove` service, with and without
/// a client subscribed to all its channels: `rounds` pairs, alternating which goes first; the
/// medians over the rounds and their ratios.
fn foxglove_comparison(
    launch_dir: &Path,
    recording: &Path,
    dir: &Path,
    rounds: usize,
    seconds: f64,
) -> Result<Value> {
    let port = 18765 + (std::process::id() % 1000) as u16;
    let mut runs: [Vec<Value>; 2] = Default::default();
    let mut received = Vec::new();
    for round in 0..rounds {
        let order = if round % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        for client in order {
            let tag = format!("foxglove-{}-{round}", if client { "client" } else { "alone" });
            let (s, _) = replay_run(
                launch_dir,
                recording,
                dir,
                &tag,
                "estimate",
                1.0,
                None,
                seconds + 10.0,
                Extras {
                    foxglove_port: Some(port),
                    foxglove_client: client,
                    ..Extras::default()
                },
            )?;
            if client {
                received.push(s["foxglove_messages_received"].as_u64().unwrap_or(0));
            }
            runs[usize::from(client)].push(s);
        }
    }
    let [alone, with_client] = runs.map(|r| median_of_rounds(&r));
    let e2e = |m: &Value, q: &str| f(&m["latency_us"]["end_to_end"][q]);
    let (p50_alone, p99_alone) = (e2e(&alone, "p50"), e2e(&alone, "p99"));
    let (p50_client, p99_client) = (e2e(&with_client, "p50"), e2e(&with_client, "p99"));
    println!(
        "\nend-to-end with a foxglove service at 100 fps (policy estimate), median of {rounds} round(s) (µs)"
    );
    println!("{:<28} {:>9} {:>9}", "", "p50", "p99");
    println!("{:<28} {p50_alone:>9.1} {p99_alone:>9.1}", "no client");
    println!(
        "{:<28} {p50_client:>9.1} {p99_client:>9.1}",
        "client on every channel"
    );
    println!(
        "ratio with / without: p50 {:.3} (target ≤ 1.10), p99 {:.3} (target ≤ 1.25); client received {:?} messages",
        p50_client / p50_alone,
        p99_client / p99_alone,
        received
    );
    Ok(json!({
        "rounds": rounds,
        "without_client": {"p50_us": p50_alone, "p99_us": p99_alone, "runs": alone["rounds"]},
        "with_client": {"p50_us": p50_client, "p99_us": p99_client, "runs": with_client["rounds"]},
        "p50_ratio": p50_client / p50_alone,
        "p99_ratio": p99_client / p99_alone,
        "client_messages_received": received,
    }))
}

/// A Foxglove WebSocket client (subprotocol `foxglove.sdk.v1`) subscribed to every advertised
/// channel (said on `subscribed`), reading until `stop`; the number of messages it received.
fn foxglove_client(
    port: u16,
    stop: &std::sync::atomic::AtomicBool,
    subscribed: &std::sync::mpsc::Sender<()>,
) -> Result<u64> {
    use std::sync::atomic::Ordering;
    use tungstenite::client::IntoClientRequest;
    use tungstenite::{Error, Message};
    let t0 = std::time::Instant::now();
    let stream = loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(s) => break s,
            Err(e) if t0.elapsed().as_secs() < 10 => {
                tracing::debug!("foxglove client: {e}");
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            Err(e) => return Err(e).context("cannot reach the foxglove service"),
        }
    };
    let mut request = format!("ws://127.0.0.1:{port}").into_client_request()?;
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse()?);
    let (mut ws, _) = tungstenite::client(request, stream).map_err(|e| anyhow::anyhow!("handshake: {e}"))?;
    ws.get_ref()
        .set_read_timeout(Some(std::time::Duration::from_millis(100)))?;
    let (mut received, mut next_id) = (0u64, 1u32);
    while !stop.load(Ordering::Relaxed) {
        match ws.read() {
            Ok(Message::Text(t)) => {
                let msg: Value = serde_json::from_str(t.as_str())?;
                if msg["op"] == "advertise" {
                    let subscriptions: Vec<Value> = msg["channels"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .map(|c| {
                            next_id += 1;
                            json!({"id": next_id, "channelId": c["id"]})
                        })
                        .collect();
                    let sub = json!({"op": "subscribe", "subscriptions": subscriptions});
                    ws.send(Message::Text(sub.to_string().into()))?;
                    let _ = subscribed.send(());
                }
            }
            Ok(Message::Binary(_)) => received += 1,
            Ok(_) => {}
            Err(Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            // The service stops with the pipeline at the end of the run.
            Err(Error::ConnectionClosed | Error::AlreadyClosed) => break,
            Err(e) => return Err(e).context("foxglove client"),
        }
    }
    Ok(received)
}

/// A replay's end-to-end latency, losses and CPU per service.
fn realtime_row(s: &Value) -> Value {
    json!({
        "end_to_end_p50_us": s["latency_us"]["end_to_end"]["p50"],
        "end_to_end_p99_us": s["latency_us"]["end_to_end"]["p99"],
        "end_to_end_p999_us": s["latency_us"]["end_to_end"]["p999"],
        "end_to_end_max_us": s["latency_us"]["end_to_end"]["max"],
        "latency_us": s["latency_us"],
        "poses_per_s": s["pose_rate_hz"],
        "dropped": s["dropped"],
        "cpu_percent": s["cpu_percent"],
        "cpus": s["cpus"],
        "stolen_cpu_percent": s["stolen_cpu_percent"],
        "recorded_frame_gaps": s["recorded_frame_gaps"],
        "rounds": s["rounds"],
    })
}

/// A real-time row's table title.
fn realtime_title(policy: &str, predictive: bool, cpus: Option<CpuSplit>, round: &str) -> String {
    let wait = if predictive {
        ", spot and fusion wait = predictive"
    } else {
        ""
    };
    let pinned = cpus.map_or_else(String::new, |c| {
        format!(
            ", replay on CPU {}, spot on CPU {}, fusion on CPU {}",
            c.source, c.spot, c.fusion
        )
    });
    format!("pipeline, replay at recorded pace (100 fps), policy {policy}{wait}{pinned}, {round}")
}

/// The median of the numbers at `at` over the rounds' summaries (NaN for none).
fn median_at(rounds: &[Value], at: impl Fn(&Value) -> &Value) -> Value {
    let mut v: Vec<f64> = rounds.iter().filter_map(|s| at(s).as_f64()).collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => Value::Null,
        n if n % 2 == 1 => json!(v[n / 2]),
        n => json!(0.5 * (v[n / 2 - 1] + v[n / 2])),
    }
}

/// One summary of a real-time row's rounds: each latency quantile, CPU share and rate the
/// median over the rounds, drops summed, and each round's own figures under `rounds`.
fn median_of_rounds(rounds: &[Value]) -> Value {
    let Some(first) = rounds.first() else {
        return Value::Null;
    };
    let keys = |v: &Value| {
        v.as_object()
            .map(|m| m.keys().cloned().collect::<Vec<_>>())
            .unwrap_or_default()
    };
    let mut latency = serde_json::Map::new();
    for span in keys(&first["latency_us"]) {
        let mut q = serde_json::Map::new();
        for k in keys(&first["latency_us"][&span]) {
            q.insert(k.clone(), median_at(rounds, |s| &s["latency_us"][&span][&k]));
        }
        latency.insert(span, Value::Object(q));
    }
    let cpu: serde_json::Map<String, Value> = keys(&first["cpu_percent"])
        .into_iter()
        .map(|k| {
            let m = median_at(rounds, |s| &s["cpu_percent"][&k]);
            (k, m)
        })
        .collect();
    let dropped: serde_json::Map<String, Value> = keys(&first["dropped"])
        .into_iter()
        .map(|k| {
            let n: u64 = rounds.iter().filter_map(|s| s["dropped"][&k].as_u64()).sum();
            (k, json!(n))
        })
        .collect();
    json!({
        "latency_us": latency,
        "cpu_percent": cpu,
        "dropped": dropped,
        "poses": rounds.iter().filter_map(|s| s["poses"].as_u64()).sum::<u64>(),
        "pose_rate_hz": median_at(rounds, |s| &s["pose_rate_hz"]),
        "stolen_cpu_percent": median_at(rounds, |s| &s["stolen_cpu_percent"]),
        "recorded_frame_gaps": rounds.iter().filter_map(|s| s["recorded_frame_gaps"].as_u64()).sum::<u64>(),
        "cpus": first["cpus"],
        "rounds": rounds.iter().map(|s| json!({
            "end_to_end_p50_us": s["latency_us"]["end_to_end"]["p50"],
            "end_to_end_p99_us": s["latency_us"]["end_to_end"]["p99"],
            "cpu_percent": s["cpu_percent"],
            "stolen_cpu_percent": s["stolen_cpu_percent"],
        })).collect::<Vec<_>>(),
    })
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn latency_table(title: &str, s: &Value) {
    println!("\n{title}");
    println!(
        "{:<22} {:>9} {:>9} {:>9} {:>9}",
        "span (µs)", "p50", "p99", "p99.9", "max"
    );
    for span in ["camera_to_spot", "spot", "spot_to_fusion", "fusion", "end_to_end"] {
        let l = &s["latency_us"][span];
        println!(
            "{span:<22} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            f(&l["p50"]),
            f(&l["p99"]),
            f(&l["p999"]),
            f(&l["max"])
        );
    }
    let cpu = &s["cpu_percent"];
    println!(
        "poses {} ({:.1}/s), dropped {} (frames the recording lacks: {}), CPU % of a core: {}, CPU time stolen by the hypervisor: {:.2} %",
        s["poses"],
        f(&s["pose_rate_hz"]),
        s["dropped"],
        s["recorded_frame_gaps"],
        cpu,
        f(&s["stolen_cpu_percent"])
    );
}

pub fn run(args: &BenchArgs) -> Result<()> {
    match &args.command {
        Some(BenchCommand::Scaling(a)) => return crate::bench_scaling::run(a),
        #[cfg(feature = "genicam")]
        Some(BenchCommand::Genicam(a)) => return crate::bench_genicam::run(a),
        None => {}
    }
    let dir = std::env::temp_dir().join(format!("tspose-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let result = run_in(args, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_in(args: &BenchArgs, dir: &Path) -> Result<()> {
    let machine = tspose_benches::machine_description();
    println!(
        "tspose bench on {machine}{}",
        if args.quick { " (quick)" } else { "" }
    );
    let launch_dir = find_launch_dir(args.launch_dir.as_deref())?;
    let recording = match &args.recording {
        Some(r) => r.clone(),
        None => record_demo(&launch_dir, dir, if args.quick { 3.0 } else { 10.0 })?,
    };
    let rt_seconds = if args.quick { 4.0 } else { 12.0 };
    // The replay at its recorded pace: policy extrapolate and estimate, event and predictive wait,
    // every row with the same CPU split.
    let cpus = CpuSplit::of_this_machine();
    let realtime = |tag: &str, policy: &str, predictive: bool, round: &str| -> Result<Value> {
        let (mut s, _) = replay_run(
            &launch_dir,
            &recording,
            dir,
            tag,
            policy,
            1.0,
            None,
            rt_seconds + 10.0,
            Extras {
                predictive,
                cpus,
                ..Extras::default()
            },
        )?;
        latency_table(&realtime_title(policy, predictive, cpus, round), &s);
        if let Value::Object(m) = &mut s {
            m.insert("cpus".into(), CpuSplit::to_json(cpus));
        }
        Ok(s)
    };
    // The four rows take turns, round after round, each round in a rotated order, so that a
    // spell of machine noise (a VM's stolen time) does not fall on one row; each figure is the
    // median over the rounds.
    let rounds = if args.quick { 1 } else { 3 };
    const ROWS: [(&str, &str, bool); 4] = [
        ("realtime", "extrapolate", false),
        ("realtime-estimate", "estimate", false),
        ("realtime-predictive", "extrapolate", true),
        ("realtime-estimate-predictive", "estimate", true),
    ];
    let mut by_row: [Vec<Value>; 4] = Default::default();
    for round in 0..rounds {
        for k in 0..ROWS.len() {
            let i = (k + round) % ROWS.len();
            let (tag, policy, predictive) = ROWS[i];
            let label = format!("round {} of {rounds}", round + 1);
            by_row[i].push(realtime(&format!("{tag}-r{round}"), policy, predictive, &label)?);
        }
    }
    let [rt, rt_est, rt_pred, rt_est_pred] = by_row.map(|r| median_of_rounds(&r));
    if rounds > 1 {
        for ((_, policy, predictive), s) in ROWS.iter().zip([&rt, &rt_est, &rt_pred, &rt_est_pred]) {
            let label = format!("median of {rounds} rounds");
            latency_table(&realtime_title(policy, *predictive, cpus, &label), s);
        }
    }
    println!(
        "predictive against event wait (policy extrapolate): end-to-end p50 {:.1} / {:.1} µs, p99 {:.1} / {:.1} µs",
        f(&rt_pred["latency_us"]["end_to_end"]["p50"]),
        f(&rt["latency_us"]["end_to_end"]["p50"]),
        f(&rt_pred["latency_us"]["end_to_end"]["p99"]),
        f(&rt["latency_us"]["end_to_end"]["p99"]),
    );
    let foxglove = foxglove_comparison(
        &launch_dir,
        &recording,
        dir,
        if args.quick { 1 } else { 3 },
        rt_seconds,
    )?;
    let (bridged, _) = replay_run(
        &launch_dir,
        &recording,
        dir,
        "bridges",
        "estimate",
        1.0,
        None,
        rt_seconds + 15.0,
        Extras {
            bridges: Some(crate::bench_bridges::BridgeSetup {
                zenoh_port: 17447 + (std::process::id() % 1000) as u16,
                dds_domain: 150 + (std::process::id() % 80) as u16,
            }),
            ..Extras::default()
        },
    )?;
    let bridges = bridged["bridges"].clone();
    crate::bench_bridges::print(&bridges);
    let max_frames = if args.quick { 1000 } else { 5000 };
    let (mx, rep) = replay_run(
        &launch_dir,
        &recording,
        dir,
        "maxspeed",
        "extrapolate",
        0.0,
        Some(max_frames),
        120.0,
        Extras::default(),
    )?;
    let fps = f(&rep["frames_per_s"]);
    latency_table(
        "pipeline, replay as fast as possible, lossless, policy extrapolate",
        &mx,
    );
    let losses = replay_losses(&mx, &rep);
    println!(
        "max speed: {} frames in {:.2} s = {fps:.0} frames/s, poses {}, losses {losses}",
        rep["frames"],
        f(&rep["seconds"]),
        mx["poses"]
    );
    let mut est_row = realtime_row(&rt_est);
    est_row["fusion_cpu_percent"] = rt_est["cpu_percent"]["fusion"].clone();
    let mut out = json!({
        "machine": machine,
        "quick": args.quick,
        "realtime_100fps": realtime_row(&rt),
        "realtime_100fps_predictive": realtime_row(&rt_pred),
        "realtime_100fps_estimate_predictive": realtime_row(&rt_est_pred),
        "realtime_100fps_estimate": est_row,
        "foxglove": foxglove,
        "bridges": bridges,
        "replay_max_speed": {
            "frames_per_s": fps,
            "frames": rep["frames"],
            "poses": mx["poses"],
            "losses": losses,
            "latency_us": mx["latency_us"],
            "cpu_percent": mx["cpu_percent"],
        },
    });
    crate::bench_micro::run(args.quick, &mut out)?;
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("\nresults: {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round(p50: f64, p99: f64, cpu: f64, frames_dropped: u64) -> Value {
        json!({
            "latency_us": {"end_to_end": {"p50": p50, "p99": p99}, "spot": {"p50": p50 / 10.0}},
            "cpu_percent": {"spot": cpu, "fusion": 2.0 * cpu},
            "dropped": {"frames": frames_dropped, "poses": 0},
            "poses": 1000,
            "pose_rate_hz": 100.0,
            "stolen_cpu_percent": cpu / 10.0,
            "cpus": {"replay": [0], "spot": [1], "fusion": [0]},
        })
    }

    #[test]
    fn a_row_over_rounds_takes_each_figure_s_median_and_keeps_the_rounds() {
        let rounds = [
            round(30.0, 900.0, 1.0, 0),
            round(20.0, 150.0, 3.0, 2),
            round(25.0, 180.0, 2.0, 1),
        ];
        let m = median_of_rounds(&rounds);
        assert_eq!(m["latency_us"]["end_to_end"]["p50"], json!(25.0));
        // One round's stall does not make the row's p99.
        assert_eq!(m["latency_us"]["end_to_end"]["p99"], json!(180.0));
        assert_eq!(m["latency_us"]["spot"]["p50"], json!(2.5));
        assert_eq!(m["cpu_percent"]["fusion"], json!(4.0));
        assert_eq!(m["dropped"]["frames"], json!(3));
        assert_eq!(m["poses"], json!(3000));
        assert_eq!(m["stolen_cpu_percent"], json!(0.2));
        assert_eq!(m["rounds"].as_array().map(Vec::len), Some(3));
        assert_eq!(m["rounds"][0]["end_to_end_p99_us"], json!(900.0));
        let row = realtime_row(&m);
        assert_eq!(row["end_to_end_p99_us"], json!(180.0));
        assert_eq!(row["cpus"]["spot"], json!([1]));
    }

    #[test]
    fn frames_the_recording_lacks_are_no_loss_of_the_replay() {
        let summary = json!({"dropped": {"frames": 5, "spots": 0, "poses": 0}, "poses": 5000});
        let report = json!({"frames": 5000, "recorded_frame_gaps": 5});
        assert_eq!(replay_losses(&summary, &report), 0);
        let lossy = json!({"dropped": {"frames": 7, "spots": 1, "poses": 2}, "poses": 4990});
        assert_eq!(replay_losses(&lossy, &report), 2 + 1 + 2 + 10);
        // A report without the key (an older binary): every gap counts.
        assert_eq!(replay_losses(&summary, &json!({"frames": 5000})), 5);
    }

    #[test]
    fn an_even_number_of_rounds_averages_the_middle_two() {
        let m = median_of_rounds(&[round(10.0, 100.0, 1.0, 0), round(20.0, 300.0, 1.0, 0)]);
        assert_eq!(m["latency_us"]["end_to_end"]["p99"], json!(200.0));
        assert_eq!(median_of_rounds(&[]), Value::Null);
    }
}
