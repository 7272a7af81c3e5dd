//! `tspose run`: starts the services of a launch file, each in its own process, supervises
//! them (restart per policy), shows a status line a second, and stops everything cleanly.

use crate::launchfile::{LaunchFile, RestartPolicy, ServiceEntry, ServiceSpec, check_instance};
use crate::stats::{ErrorLog, Latencies, TruthError, is_clean};
use anyhow::{Context, Result, bail};
use crossbeam::channel::{Receiver, Sender, unbounded};
use serde_json::json;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tspose_ipc_types::{Pose, ServiceStats, SpotCentroid, Truth, pose_flags, spot_flags, topic};
use tspose_node::{EventHandler, Flow, READY_LINE, Runtime, Subscriber, monotonic_ns};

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
    /// Evaluation only: seconds after start-up whose poses are not counted.
    #[arg(skip)]
    pub warmup_s: f64,
}

const SUPERVISE_PERIOD: Duration = Duration::from_millis(20);
const READY_TIMEOUT: Duration = Duration::from_secs(20);
const STOP_TIMEOUT: Duration = Duration::from_secs(5);

enum ChildEvent {
    Ready { name: String, pid: u32 },
}

struct Managed {
    entry: ServiceEntry,
    ports: crate::registry::Ports,
    start_rank: u8,
    spec_path: PathBuf,
    child: Option<std::process::Child>,
    pid: u32,
    started: Instant,
    ready: bool,
    restarts: u32,
    backoff_ms: u64,
    restart_at: Option<Instant>,
    died_at: Option<Instant>,
    restart_ms: Vec<f64>,
    cpu_ns_done: u64,
    cpu_at_ready: u64,
    failed_for_good: bool,
}

impl Managed {
    fn publishes(&self, topic: &str) -> bool {
        self.ports.publishes.iter().any(|t| t == topic)
    }
    fn subscribes(&self, topic: &str) -> bool {
        self.ports.subscribes.iter().any(|t| t == topic)
    }
}

fn mark_ready(m: &mut Managed) {
    m.ready = true;
    m.cpu_at_ready = process_cpu_ns(m.pid).unwrap_or(0);
}

fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

/// utime + stime of a live process, from /proc.
fn process_cpu_ns(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((ticks as f64 / clock_ticks_per_s() * 1e9) as u64)
}

fn spawn(m: &mut Managed, events: &Sender<ChildEvent>) -> Result<()> {
    let exe = std::env::current_exe().context("cannot find the tspose binary")?;
    let mut cmd = Command::new(exe);
    cmd.arg("service")
        .arg("--spec")
        .arg(&m.spec_path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // Own process group: Ctrl-C reaches the launcher, which stops the services in order.
    cmd.process_group(0);
    // SAFETY: prctl is async-signal-safe; the child dies with the launcher.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start service {}", m.entry.name))?;
    let pid = child.id();
    let name = m.entry.name.clone();
    if let Some(out) = child.stdout.take() {
        let (events, name) = (events.clone(), name.clone());
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line == READY_LINE {
                    let _ = events.send(ChildEvent::Ready {
                        name: name.clone(),
                        pid,
                    });
                } else {
                    eprintln!("[{name}] {line}");
                }
            }
        });
    }
    if let Some(err) = child.stderr.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("[{name}] {line}");
            }
        });
    }
    m.child = Some(child);
    m.pid = pid;
    m.started = Instant::now();
    m.ready = false;
    tracing::debug!(service = %m.entry.name, pid, "started");
    Ok(())
}

/// An extra pose topic the launcher watches (`tspose evaluate`: one per fusion policy).
pub struct PoseStream<'a> {
    /// Poses of frames before this instant are not counted (clock mappings settling).
    pub count_from_ns: u64,
    pub sub: &'a Subscriber<Pose>,
    pub latencies: Latencies,
    pub errors: ErrorLog,
    pub count: u64,
    pub flagged: u64,
    pub flag_counts: [u64; 32],
}

/// What a stream gave over the run.
pub struct StreamReport {
    pub latency_us: serde_json::Value,
    pub errors_all: serde_json::Value,
    pub errors_clean: serde_json::Value,
    pub poses: u64,
    pub flagged: u64,
    /// Poses carrying each flag bit, by name.
    pub flag_counts: serde_json::Value,
}

struct Monitor<'a> {
    extra: Vec<PoseStream<'a>>,
    poses: &'a Subscriber<Pose>,
    truths: &'a Subscriber<Truth>,
    spots: &'a Subscriber<SpotCentroid>,
    stats: &'a Subscriber<ServiceStats>,
    latencies: Latencies,
    window: Latencies,
    truth_error: TruthError,
    pose_count: u64,
    clean_count: u64,
    window_poses: u64,
    last_pose: Option<Pose>,
    last_stats: BTreeMap<(String, u32), ServiceStats>,
}

impl Monitor<'_> {
    fn drain(&mut self, input: &str) {
        let r = match input {
            topic::POSE => self.poses.drain(|p| {
                self.pose_count += 1;
                self.window_poses += 1;
                self.latencies.record(p);
                self.window.record(p);
                if is_clean(p) {
                    self.clean_count += 1;
                    self.truth_error.push_pose(p);
                }
                self.last_pose = Some(*p);
            }),
            topic::TRUTH => self.truths.drain(|t| {
                self.truth_error.push_truth(*t);
                for x in &mut self.extra {
                    x.errors.truth_arrived(t);
                }
            }),
            topic::SPOT => self.spots.drain(|s| {
                if s.flags & spot_flags::VALID != 0 {
                    self.truth_error.push_spot(s);
                }
            }),
            topic::STATS => self.stats.drain(|s| {
                self.last_stats.insert((s.service_name().to_string(), s.pid), *s);
            }),
            name => match self.extra.iter_mut().find(|x| x.sub.topic() == name) {
                Some(x) => {
                    let truths = &self.truth_error;
                    x.sub.drain(|p| {
                        if p.time_ns < x.count_from_ns {
                            return;
                        }
                        x.count += 1;
                        if !is_clean(p) {
                            x.flagged += 1;
                        }
                        for (bit, c) in x.flag_counts.iter_mut().enumerate() {
                            *c += u64::from(p.flags >> bit & 1);
                        }
                        x.latencies.record(p);
                        x.errors.push(p, truths.truth_of(p.frame_sequence));
                    })
                }
                None => Ok(0),
            },
        };
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    }
    fn drain_all(&mut self) {
        for t in [topic::POSE, topic::TRUTH, topic::SPOT, topic::STATS] {
            self.drain(t);
        }
        let extra: Vec<String> = self.extra.iter().map(|x| x.sub.topic().to_string()).collect();
        for t in &extra {
            self.drain(t);
        }
    }
    /// Sums over the lives (pids) of a service.
    fn service_totals(&self, name: &str) -> ServiceStats {
        let mut t = ServiceStats::default();
        for ((n, _), s) in &self.last_stats {
            if n == name {
                t.processed += s.processed;
                t.published += s.published;
                t.lost_inputs += s.lost_inputs;
                t.errors += s.errors;
                t.sim_cpu_ns += s.sim_cpu_ns;
                t.process_cpu_ns += s.process_cpu_ns;
            }
        }
        t
    }
}

struct Supervisor<'a> {
    monitor: Monitor<'a>,
    services: Vec<Managed>,
    events: Sender<ChildEvent>,
    ready_rx: Receiver<ChildEvent>,
    backoff: crate::launchfile::RestartBackoff,
    end_at: Option<Instant>,
    next_supervise: Instant,
    next_status: Instant,
    started: Instant,
    quiet: bool,
    fatal: Option<String>,
}

impl Supervisor<'_> {
    fn supervise(&mut self) {
        while let Ok(ChildEvent::Ready { name, pid }) = self.ready_rx.try_recv() {
            if let Some(m) = self
                .services
                .iter_mut()
                .find(|m| m.entry.name == name && m.pid == pid)
            {
                mark_ready(m);
                if let Some(died) = m.died_at.take() {
                    let ms = died.elapsed().as_secs_f64() * 1e3;
                    m.restart_ms.push(ms);
                    tracing::info!(service = %name, pid, "restarted, ready {ms:.0} ms after the exit was seen");
                }
            }
        }
        let now = Instant::now();
        for m in &mut self.services {
            if let Some(child) = &mut m.child
                && let Ok(Some(status)) = child.try_wait()
            {
                m.child = None;
                m.ready = false;
                let lived = now.duration_since(m.started);
                tracing::warn!(service = %m.entry.name, pid = m.pid, "exited: {status} after {:.1} s", lived.as_secs_f64());
                if m.entry.restart == RestartPolicy::Never {
                    m.failed_for_good = true;
                    continue;
                }
                if lived.as_secs_f64() > self.backoff.reset_after_s {
                    m.backoff_ms = self.backoff.initial_ms;
                }
                m.died_at = Some(now);
                m.restart_at = Some(now + Duration::from_millis(m.backoff_ms));
                m.backoff_ms = (m.backoff_ms * 2).min(self.backoff.max_ms);
            }
            if let Some(at) = m.restart_at
                && now >= at
            {
                m.restart_at = None;
                m.restarts += 1;
                if let Err(e) = spawn(m, &self.events) {
                    tracing::error!("{e:#}");
                    m.restart_at = Some(now + Duration::from_millis(m.backoff_ms));
                }
            }
        }
        if let Some(m) = self.services.iter().find(|m| m.failed_for_good) {
            self.fatal = Some(format!(
                "service {} exited and its restart policy is `never`",
                m.entry.name
            ));
        }
    }

    fn status_line(&mut self) {
        let m = &mut self.monitor;
        let t = self.started.elapsed().as_secs_f64();
        let e2e = m.window.get("end_to_end");
        let (p50, p99) = e2e.map_or((f64::NAN, f64::NAN), |h| {
            (
                h.value_at_quantile(0.5) as f64 / 1e3,
                h.value_at_quantile(0.99) as f64 / 1e3,
            )
        });
        let last = m.last_pose.map_or_else(
            || "no pose yet".to_string(),
            |p| {
                if p.flags & pose_flags::VALID != 0 {
                    format!(
                        "x {:.4} y {:.4} z {:.4} m, roll {:.4} pitch {:.4} yaw {:.4}°{}",
                        p.position_m[0],
                        p.position_m[1],
                        p.position_m[2],
                        p.roll_rad.to_degrees(),
                        p.pitch_rad.to_degrees(),
                        p.yaw_rad.to_degrees(),
                        if is_clean(&p) { "" } else { " (flagged)" }
                    )
                } else {
                    format!("invalid pose, flags {:#x}", p.flags)
                }
            },
        );
        if !self.quiet {
            let down: Vec<&str> = self
                .services
                .iter()
                .filter(|s| !s.ready)
                .map(|s| s.entry.name.as_str())
                .collect();
            let mut out = std::io::stdout().lock();
            let _ = writeln!(
                out,
                "t {t:6.1} s | {:5.1} poses/s | {last} | e2e p50 {p50:.0} µs p99 {p99:.0} µs{}",
                m.window_poses as f64,
                if down.is_empty() {
                    String::new()
                } else {
                    format!(" | down: {}", down.join(","))
                }
            );
            let _ = out.flush();
        }
        m.window.reset();
        m.window_poses = 0;
    }
}

impl EventHandler for Supervisor<'_> {
    fn on_input(&mut self, input: &str) -> Flow {
        self.monitor.drain(input);
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        let now = Instant::now();
        let mut next = self.next_supervise.min(self.next_status);
        if let Some(end) = self.end_at {
            next = next.min(end);
        }
        Some(monotonic_ns() + next.saturating_duration_since(now).as_nanos() as u64)
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        let now = Instant::now();
        if now >= self.next_supervise {
            self.supervise();
            self.next_supervise = now + SUPERVISE_PERIOD;
        }
        if now >= self.next_status {
            self.status_line();
            self.next_status += Duration::from_secs(1);
        }
        if self.fatal.is_some() || self.end_at.is_some_and(|end| now >= end) {
            return Flow::Stop;
        }
        Flow::Continue
    }
}

fn wait_ready(m: &mut Managed, rx: &Receiver<ChildEvent>) -> Result<()> {
    let deadline = Instant::now() + READY_TIMEOUT;
    loop {
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(ChildEvent::Ready { name, pid }) if name == m.entry.name && pid == m.pid => {
                mark_ready(m);
                return Ok(());
            }
            Ok(_) => {}
            Err(_) => {
                if let Some(child) = &mut m.child
                    && let Ok(Some(status)) = child.try_wait()
                {
                    bail!("service {} exited during start-up: {status}", m.entry.name);
                }
                if Instant::now() > deadline {
                    bail!("service {} not ready after {:?}", m.entry.name, READY_TIMEOUT);
                }
            }
        }
    }
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill has no memory-safety preconditions.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

fn stop_all(services: &mut [Managed], monitor: &mut Monitor<'_>) {
    // Producers first, so that the last frames still become poses; consumers last.
    let mut order: Vec<usize> = (0..services.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(services[i].start_rank));
    for i in order {
        let m = &mut services[i];
        let Some(child) = &mut m.child else { continue };
        if let Some(cpu) = process_cpu_ns(m.pid) {
            m.cpu_ns_done += cpu.saturating_sub(m.cpu_at_ready);
        }
        signal(m.pid, libc::SIGTERM);
        let deadline = Instant::now() + STOP_TIMEOUT;
        loop {
            monitor.drain_all();
            match child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                _ => {
                    tracing::warn!(service = %m.entry.name, "did not stop, killing it");
                    signal(m.pid, libc::SIGKILL);
                    let _ = child.wait();
                    break;
                }
            }
        }
        m.child = None;
        // Give the consumers downstream a moment to finish what is in flight.
        let settle = Instant::now() + Duration::from_millis(50);
        while Instant::now() < settle {
            monitor.drain_all();
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    monitor.drain_all();
}

pub fn run(args: &RunArgs) -> Result<()> {
    let lf = LaunchFile::load(&args.file)?;
    run_launch(args, &lf, &[]).map(|_| ())
}

/// Runs a loaded launch file; `extra_topics` are further pose topics to evaluate.
pub fn run_launch(args: &RunArgs, lf: &LaunchFile, extra_topics: &[String]) -> Result<Vec<StreamReport>> {
    let lf = lf.clone();
    let instance = args.instance.clone().unwrap_or_else(|| lf.instance.clone());
    check_instance(&instance)?;
    if let Some(d) = args.duration
        && !(d > 0.0 && d.is_finite())
    {
        bail!("--duration must be a positive number of seconds");
    }
    let run_dir = std::env::temp_dir().join(format!("tspose-{instance}-{}", std::process::id()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let result = run_in(args, &lf, &instance, &run_dir, extra_topics);
    let _ = std::fs::remove_dir_all(&run_dir);
    result
}

/// Holds a PM QoS CPU wake-latency request while alive (the kernel drops it on close).
struct CpuLatencyRequest(#[allow(dead_code)] std::fs::File);

fn cpu_latency_request(us: i32) -> Option<CpuLatencyRequest> {
    let mut f = match std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
    {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!("cpu_dma_latency_us ignored: cannot open /dev/cpu_dma_latency: {e}");
            return None;
        }
    };
    match f.write_all(&us.to_ne_bytes()) {
        Ok(()) => {
            tracing::info!("holding a {us} µs CPU wake-latency request");
            Some(CpuLatencyRequest(f))
        }
        Err(e) => {
            tracing::warn!("cpu_dma_latency_us ignored: {e}");
            None
        }
    }
}

fn run_in(
    args: &RunArgs,
    lf: &LaunchFile,
    instance: &str,
    run_dir: &std::path::Path,
    extra_topics: &[String],
) -> Result<Vec<StreamReport>> {
    let base_dir = std::fs::canonicalize(&lf.base_dir).unwrap_or_else(|_| lf.base_dir.clone());
    let _latency = lf.realtime.cpu_dma_latency_us.and_then(cpu_latency_request);
    let scene_path = match &lf.scene {
        Some(scene) => {
            let path = run_dir.join("scene.toml");
            let text = toml::to_string(scene).context("scene")?;
            // Validate now: a bad scene is the launch file's error, not a crash loop.
            tspose_sim::Scene::from_toml_str(&text, "[scene]", &base_dir)?;
            std::fs::write(&path, text)?;
            Some(path)
        }
        None => None,
    };
    // Every service's config is checked before anything starts.
    let epoch_ns = monotonic_ns();
    let contexts = lf.contexts(instance, run_dir, epoch_ns, scene_path.clone());
    let ports = lf.check_services(&contexts)?;
    let rt = Runtime::new_tool(
        instance,
        &format!("launcher-{}", std::process::id()),
        lf.topics.clone(),
    )?;
    let poses = rt.subscriber::<Pose>(topic::POSE)?;
    let truths = rt.subscriber::<Truth>(topic::TRUTH)?;
    let spots = rt.subscriber::<SpotCentroid>(topic::SPOT)?;
    let stats = rt.subscriber::<ServiceStats>(topic::STATS)?;
    let extra_subs = extra_topics
        .iter()
        .map(|t| rt.subscriber::<Pose>(t))
        .collect::<Result<Vec<_>, _>>()?;
    let (events, ready_rx) = unbounded();
    let mut services: Vec<Managed> = Vec::new();
    for ((entry, ctx), ports) in lf.services.iter().zip(&contexts).zip(ports) {
        let spec = ServiceSpec {
            instance: instance.to_string(),
            name: entry.name.clone(),
            kind: entry.kind.clone(),
            epoch_ns,
            scene: scene_path.clone(),
            base_dir: base_dir.clone(),
            topics: lf.topics.clone(),
            config: ctx.config.clone(),
        };
        let spec_path = run_dir.join(format!("{}.spec.toml", entry.name));
        std::fs::write(&spec_path, toml::to_string(&spec).context("service spec")?)?;
        services.push(Managed {
            entry: entry.clone(),
            ports,
            start_rank: crate::registry::kind(&entry.kind)?.start_rank(),
            spec_path,
            child: None,
            pid: 0,
            started: Instant::now(),
            ready: false,
            restarts: 0,
            backoff_ms: lf.restart.initial_ms,
            restart_at: None,
            died_at: None,
            restart_ms: Vec::new(),
            cpu_ns_done: 0,
            cpu_at_ready: 0,
            failed_for_good: false,
        });
    }
    let mut monitor = Monitor {
        extra: extra_topics
            .iter()
            .zip(&extra_subs)
            .map(|(_, sub)| PoseStream {
                count_from_ns: 0,
                sub,
                latencies: Latencies::default(),
                errors: ErrorLog::default(),
                count: 0,
                flagged: 0,
                flag_counts: [0; 32],
            })
            .collect(),
        poses: &poses,
        truths: &truths,
        spots: &spots,
        stats: &stats,
        latencies: Latencies::default(),
        window: Latencies::default(),
        truth_error: TruthError::default(),
        pose_count: 0,
        clean_count: 0,
        window_poses: 0,
        last_pose: None,
        last_stats: BTreeMap::new(),
    };
    let mut order: Vec<usize> = (0..services.len()).collect();
    order.sort_by_key(|&i| services[i].start_rank);
    let mut start_error = None;
    for i in order {
        if let Err(e) =
            spawn(&mut services[i], &events).and_then(|()| wait_ready(&mut services[i], &ready_rx))
        {
            start_error = Some(e);
            break;
        }
    }
    if let Some(e) = start_error {
        stop_all(&mut services, &mut monitor);
        return Err(e);
    }
    let started = Instant::now();
    monitor.drain_all();
    monitor.latencies.reset();
    monitor.pose_count = 0;
    let warmup_ns = (args.warmup_s.max(0.0) * 1e9) as u64;
    for x in &mut monitor.extra {
        x.count_from_ns = monotonic_ns() + warmup_ns;
        x.latencies.reset();
        x.errors = ErrorLog::default();
        x.count = 0;
        x.flagged = 0;
        x.flag_counts = [0; 32];
    }
    let frames_at_start = monitor
        .service_totals_where(&services, |m| m.publishes(topic::FRAMES))
        .published;
    let stats_at_start = monitor.last_stats.clone();
    tracing::info!(instance, services = services.len(), "pipeline ready");
    let mut sup = Supervisor {
        monitor,
        services,
        events,
        ready_rx,
        backoff: lf.restart,
        end_at: args.duration.map(|d| started + Duration::from_secs_f64(d)),
        next_supervise: started,
        next_status: started + Duration::from_secs(1),
        started,
        quiet: args.quiet,
        fatal: None,
    };
    let mut listeners = vec![poses.input(), truths.input(), spots.input(), stats.input()];
    listeners.extend(extra_subs.iter().map(|s| s.input()));
    let run_result = rt.run(&listeners, &mut sup);
    let elapsed_s = started.elapsed().as_secs_f64();
    let Supervisor {
        mut monitor,
        mut services,
        fatal,
        ..
    } = sup;
    stop_all(&mut services, &mut monitor);
    let leftover = tspose_node::list_nodes(instance, true).unwrap_or_default();
    let alive: Vec<_> = leftover
        .iter()
        .filter(|(_, l)| *l == tspose_node::NodeLiveness::Alive)
        .collect();
    if alive.len() > 1 {
        tracing::warn!("nodes still alive after stop: {alive:?}");
    }
    let summary = summary_json(
        instance,
        elapsed_s,
        &monitor,
        &services,
        frames_at_start,
        &stats_at_start,
    );
    if let Some(path) = &args.summary_json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if !args.quiet {
        println!(
            "stopped after {elapsed_s:.1} s: {} poses, position rms {:.3} mm, yaw rms {:.5}°",
            monitor.pose_count,
            summary["truth_error"]["position_rms_mm"]
                .as_f64()
                .unwrap_or(f64::NAN),
            summary["truth_error"]["yaw_rms_deg"].as_f64().unwrap_or(f64::NAN)
        );
        print!("{}", monitor.latencies.table());
    }
    run_result?;
    if let Some(f) = fatal {
        bail!(f);
    }
    Ok(monitor
        .extra
        .iter()
        .map(|x| StreamReport {
            latency_us: x.latencies.to_json(),
            errors_all: x.errors.table(false),
            errors_clean: x.errors.table(true),
            poses: x.count,
            flagged: x.flagged,
            flag_counts: {
                let mut m = serde_json::Map::new();
                for (bit, name) in tspose_ipc_types::pose_flags::NAMES.iter().enumerate() {
                    if x.flag_counts[bit] > 0 {
                        m.insert(name.to_string(), json!(x.flag_counts[bit]));
                    }
                }
                serde_json::Value::Object(m)
            },
        })
        .collect())
}

impl Monitor<'_> {
    fn service_totals_where(&self, services: &[Managed], which: impl Fn(&Managed) -> bool) -> ServiceStats {
        let mut t = ServiceStats::default();
        for m in services.iter().filter(|m| which(m)) {
            let s = self.service_totals(&m.entry.name);
            t.processed += s.processed;
            t.published += s.published;
            t.lost_inputs += s.lost_inputs;
            t.errors += s.errors;
            t.sim_cpu_ns += s.sim_cpu_ns;
        }
        t
    }
}

fn summary_json(
    instance: &str,
    elapsed_s: f64,
    m: &Monitor<'_>,
    services: &[Managed],
    frames_at_start: u64,
    stats_at_start: &BTreeMap<(String, u32), ServiceStats>,
) -> serde_json::Value {
    // Publishing rate of the services of a kind, over each process's own stats timeline
    // (the last stats before the run against the last one received): samples published
    // before the run or while the pipeline stops are not counted.
    let rate_hz = |of: &str| -> f64 {
        let (mut published, mut span_ns) = (0u64, 0u64);
        for svc in services.iter().filter(|s| s.publishes(of)) {
            for ((name, pid), last) in &m.last_stats {
                if *name != svc.entry.name {
                    continue;
                }
                match stats_at_start.get(&(name.clone(), *pid)) {
                    Some(first) if last.time_ns > first.time_ns => {
                        published += last.published.saturating_sub(first.published);
                        span_ns = span_ns.max(last.time_ns - first.time_ns);
                    }
                    _ => published += last.published,
                }
            }
        }
        let span_s = if span_ns > 0 {
            span_ns as f64 * 1e-9
        } else {
            elapsed_s
        };
        published as f64 / span_s.max(1e-9)
    };
    let mut device_errors = serde_json::Map::new();
    for svc in services.iter().filter(|s| {
        [topic::FRAMES, topic::TILT, topic::STATION]
            .iter()
            .any(|t| s.publishes(t))
    }) {
        device_errors.insert(
            svc.entry.name.clone(),
            json!(m.service_totals(&svc.entry.name).errors),
        );
    }
    let frames = m
        .service_totals_where(services, |m| m.publishes(topic::FRAMES))
        .published
        .saturating_sub(frames_at_start);
    let elapsed_ns = elapsed_s * 1e9;
    let mut cpu = serde_json::Map::new();
    let mut pipeline_cpu = 0.0;
    let mut restarts = serde_json::Map::new();
    for s in services {
        let lifetime_ns = s.cpu_ns_done as f64;
        let percent = 100.0 * lifetime_ns / elapsed_ns.max(1.0);
        pipeline_cpu += percent;
        cpu.insert(s.entry.name.clone(), json!(percent));
        restarts.insert(
            s.entry.name.clone(),
            json!({"count": s.restarts, "ready_ms": s.restart_ms}),
        );
    }
    let render_ns = m
        .service_totals_where(services, |m| m.publishes(topic::FRAMES))
        .sim_cpu_ns as f64;
    let (spot_u, spot_v) = m.truth_error.spot.rms_px();
    let mut truth = serde_json::Map::new();
    for (k, v) in m.truth_error.rms() {
        truth.insert(k.to_string(), json!(v));
    }
    truth.insert("poses_compared".into(), json!(m.truth_error.n));
    truth.insert(
        "spot_rms_px".into(),
        json!({"u": spot_u, "v": spot_v, "n": m.truth_error.spot.n}),
    );
    // What `tspose montecarlo spot` predicts for the measured centroid noise (fig 7 set-up).
    let sigma_px = ((spot_u * spot_u + spot_v * spot_v) / 2.0).sqrt();
    if m.truth_error.spot.n > 0 && sigma_px.is_finite() {
        let mc = tspose_analysis::spot_yaw_sigma(&[sigma_px], 4000, 1);
        truth.insert(
            "montecarlo_yaw_sigma_deg".into(),
            json!(mc[0].summary.yaw_sigma_deg),
        );
    }
    json!({
        "instance": instance,
        "duration_s": elapsed_s,
        "frames": frames,
        "poses": m.pose_count,
        "clean_poses": m.clean_count,
        "pose_rate_hz": m.pose_count as f64 / elapsed_s.max(1e-9),
        "dropped": {
            "frames": m.service_totals_where(services, |m| m.subscribes(topic::FRAMES)).lost_inputs,
            "spots": m.service_totals_where(services, |m| m.subscribes(topic::SPOT)).lost_inputs,
            "poses": m.poses.lost(),
        },
        "truth_error": truth,
        "latency_us": m.latencies.to_json(),
        "cpu_percent": cpu,
        "render_cpu_percent": 100.0 * render_ns / elapsed_ns.max(1.0),
        "pipeline_cpu_percent_without_render": pipeline_cpu - 100.0 * render_ns / elapsed_ns.max(1.0),
        "restarts": restarts,
        "rates_hz": {
            "frames": rate_hz(topic::FRAMES),
            "tilt": rate_hz(topic::TILT),
            "station": rate_hz(topic::STATION),
        },
        "device_errors": device_errors,
    })
}
