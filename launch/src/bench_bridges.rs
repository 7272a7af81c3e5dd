//! The bridges' row of `tspose bench`: poses of a replayed pipeline through its `zenoh`
//! bridge over loopback TCP into a second instance's iceoryx2 topic, and through its `ros2`
//! service to a DDS reader; latency from the pose's `pose_published` stamp to each receipt.

use anyhow::{Context, Result};
use serde_json::{Value, json};
use std::path::Path;
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;
use tspose_ipc_types::client::PoseSubscriber;
use tspose_ipc_types::stage;
use tspose_time::{WallClock, monotonic_ns};

/// Where the bridges of a bench run talk.
#[derive(Debug, Clone, Copy)]
pub struct BridgeSetup {
    pub zenoh_port: u16,
    pub dds_domain: u16,
}

impl BridgeSetup {
    /// The services appended to the replay's launch file.
    pub fn services_toml(&self) -> String {
        format!(
            "\n[[service]]\nname = \"zenoh\"\nkind = \"zenoh\"\nconfig = {{ direction = \"publish\", listen = [\"tcp/127.0.0.1:{}\"] }}\n\
             \n[[service]]\nname = \"ros2\"\nkind = \"ros2\"\nconfig = {{ domain_id = {} }}\n",
            self.zenoh_port, self.dds_domain
        )
    }
}

/// The receiving instance, the probe threads and their results.
pub struct Probe {
    receiver: Child,
    receiver_summary: std::path::PathBuf,
    stop: Arc<AtomicBool>,
    zenoh: JoinHandle<Result<Vec<f64>>>,
    source: JoinHandle<Result<Vec<(u64, u64)>>>,
    dds: JoinHandle<Result<Vec<(u64, u64)>>>,
}

fn connect(instance: &str) -> Result<PoseSubscriber> {
    Ok(PoseSubscriber::connect_within(instance, Duration::from_secs(30))?)
}

/// A thread that says `ready` once it is subscribed, then runs `body` until `stop`.
fn probe_thread<T: Send + 'static>(
    name: &str,
    ready: std::sync::mpsc::Sender<()>,
    body: impl FnOnce(&dyn Fn()) -> Result<T> + Send + 'static,
) -> Result<JoinHandle<Result<T>>> {
    Ok(std::thread::Builder::new().name(name.into()).spawn(move || {
        body(&|| {
            let _ = ready.send(());
        })
    })?)
}

impl Probe {
    /// Starts the receiving instance (a `zenoh` subscribe bridge from `instance`) and the
    /// probes; returns once all three are subscribed.
    pub fn start(instance: &str, setup: BridgeSetup, dir: &Path) -> Result<Self> {
        let rx = format!("{instance}-rx");
        let file = dir.join("bridge-rx.toml");
        std::fs::write(
            &file,
            format!(
                "instance = \"{rx}\"\n\n[[service]]\nname = \"zenoh\"\nkind = \"zenoh\"\n\
                 config = {{ direction = \"subscribe\", remote_instance = \"{instance}\", connect = [\"tcp/127.0.0.1:{}\"] }}\n",
                setup.zenoh_port
            ),
        )?;
        let receiver_summary = dir.join("bridge-rx.summary.json");
        let receiver = crate::cmd_bench::spawn_run(&file, &rx, None, &receiver_summary)
            .context("spawn the receiving instance")?;
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready) = std::sync::mpsc::channel();
        let s = stop.clone();
        let zenoh = probe_thread("probe-zenoh", ready_tx.clone(), move |ready| {
            let sub = connect(&rx)?;
            ready();
            let mut us = Vec::new();
            while !s.load(Ordering::Relaxed) {
                if let Some(p) = sub.next_timeout(Duration::from_millis(100))? {
                    let now = monotonic_ns();
                    let published = p.trail.stamps_ns[stage::POSE_PUBLISHED];
                    if published != 0 && now >= published {
                        us.push((now - published) as f64 * 1e-3);
                    }
                }
            }
            Ok(us)
        })?;
        let (s, source_instance) = (stop.clone(), instance.to_string());
        let source = probe_thread("probe-source", ready_tx.clone(), move |ready| {
            let sub = connect(&source_instance)?;
            let mut clock = WallClock::new();
            ready();
            let mut published = Vec::new();
            while !s.load(Ordering::Relaxed) {
                if let Some(p) = sub.next_timeout(Duration::from_millis(100))? {
                    clock.refresh();
                    published.push((clock.wall_ns(p.time_ns), p.trail.stamps_ns[stage::POSE_PUBLISHED]));
                }
            }
            Ok(published)
        })?;
        let (s, topic) = (
            stop.clone(),
            format!("/tspose/{}/pose", instance.replace('-', "_")),
        );
        let domain = setup.dds_domain;
        let dds = probe_thread("probe-dds", ready_tx, move |ready| {
            let mut reader = tspose_ros2::PoseReader::new(domain, &topic)?;
            ready();
            let mut received = Vec::new();
            while !s.load(Ordering::Relaxed) {
                if let Some(m) = reader.next_timeout(Duration::from_millis(100))? {
                    received.push((m.header.stamp.wall_ns(), monotonic_ns()));
                }
            }
            Ok(received)
        })?;
        for _ in 0..3 {
            ready
                .recv_timeout(Duration::from_secs(30))
                .context("a bridge probe did not subscribe")?;
        }
        // DDS discovery between the reader and the service's writer.
        std::thread::sleep(Duration::from_secs(2));
        Ok(Self {
            receiver,
            receiver_summary,
            stop,
            zenoh,
            source,
            dds,
        })
    }

    /// Stops the probes and the receiving instance; the row's figures.
    pub fn finish(mut self, source_summary: &Value) -> Result<Value> {
        self.stop.store(true, Ordering::Relaxed);
        let mut zenoh_us = join(self.zenoh, "zenoh")?;
        let published = join(self.source, "source")?;
        let dds = join(self.dds, "dds")?;
        if let Some(pid) = i32::try_from(self.receiver.id())
            .ok()
            .and_then(rustix::process::Pid::from_raw)
        {
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::INT);
        }
        self.receiver.wait()?;
        let rx: Value = serde_json::from_str(
            &std::fs::read_to_string(&self.receiver_summary).context("the receiving instance's summary")?,
        )?;
        // Each DDS sample against the pose of the same time (the wall clocks of two processes
        // agree to ≈ 0.2 µs; poses are 10 ms apart).
        let mut by_time = published;
        by_time.sort_unstable();
        let mut dds_us = Vec::new();
        for (stamp, received) in &dds {
            let i = by_time.partition_point(|(t, _)| t < stamp);
            let near = [i.checked_sub(1), Some(i)]
                .into_iter()
                .flatten()
                .filter_map(|j| by_time.get(j))
                .min_by_key(|(t, _)| t.abs_diff(*stamp));
            if let Some((t, pub_ns)) = near
                && t.abs_diff(*stamp) < 5_000
                && *pub_ns != 0
                && received >= pub_ns
            {
                dds_us.push((received - pub_ns) as f64 * 1e-3);
            }
        }
        let cpu = |s: &Value, k: &str| s["cpu_percent"][k].clone();
        Ok(json!({
            "zenoh": stats(&mut zenoh_us),
            "dds": stats(&mut dds_us),
            "dds_samples": dds.len(),
            "source_poses": by_time.len(),
            "cpu_percent": {
                "zenoh_publish": cpu(source_summary, "zenoh"),
                "zenoh_subscribe": cpu(&rx, "zenoh"),
                "ros2": cpu(source_summary, "ros2"),
            },
        }))
    }
}

fn join<T>(h: JoinHandle<Result<T>>, what: &str) -> Result<T> {
    h.join().map_err(|_| anyhow::anyhow!("{what} probe panicked"))?
}

/// n, p50, p99, max of latencies in µs.
fn stats(v: &mut [f64]) -> Value {
    if v.is_empty() {
        return json!({"n": 0});
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    json!({"n": v.len(), "p50_us": q(0.5), "p99_us": q(0.99), "max_us": v[v.len() - 1]})
}

/// The table of the row.
pub fn print(row: &Value) {
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    println!("\nbridges at 100 poses/s (replay, policy estimate): latency from pose_published (µs)");
    println!("{:<36} {:>7} {:>9} {:>9} {:>9}", "", "n", "p50", "p99", "max");
    for (name, k) in [
        ("iceoryx2 → Zenoh (tcp) → iceoryx2", "zenoh"),
        ("→ DDS reader (ros2 service)", "dds"),
    ] {
        let r = &row[k];
        println!(
            "{name:<36} {:>7} {:>9.1} {:>9.1} {:>9.1}",
            r["n"],
            f(&r["p50_us"]),
            f(&r["p99_us"]),
            f(&r["max_us"])
        );
    }
    let c = &row["cpu_percent"];
    println!(
        "bridge CPU (% of a core): zenoh publish {:.2}, zenoh subscribe {:.2}, ros2 {:.2}",
        f(&c["zenoh_publish"]),
        f(&c["zenoh_subscribe"]),
        f(&c["ros2"])
    );
}
