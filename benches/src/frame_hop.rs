//! One 1280×1024 Mono8 frame (1.3 MB) from one thread to another, one-way latency:
//!
//! - iceoryx2: our frame topic ([`Runtime::frame_publisher`] / [`Runtime::frame_subscriber`]);
//!   the sender's `FramePublisher::publish` stamps the header just before `send()`, the
//!   receiver sleeps in its WaitSet ([`Runtime::run`], as every service does) and stamps when
//!   it holds the sample (zero copy: no byte is copied or read beyond the first and last).
//! - busy polling: the same, the receiver spinning on `receive()` instead of waiting.
//! - Unix domain socket: the sender writes the whole buffer (stamp in its first 8 bytes),
//!   the receiver reads it into its own buffer; both blocking; stamp after the last byte.
//! - The machine's wake-up floor: an 8-byte Unix datagram to a thread blocked in `recv()`,
//!   the sender doing the same 1.3 MB copy between hops as the iceoryx2 sender's fill (so the
//!   receiver sleeps as long). On a virtual machine whose idle vCPUs halt this alone can be
//!   tens of µs; iceoryx2's own cost is its figure minus this one. With
//!   [`FrameHopConfig::cpu_latency_zero`] the run holds a 0 µs PM QoS request
//!   (`/dev/cpu_dma_latency`), so that idle cores poll instead of sleeping.
//!
//! Each hop is acknowledged (an iceoryx2 event, a byte on the socket) before the next one
//! (after an optional gap), so no frame queues behind another. The transports take turns in
//! rounds so that they share the machine's conditions. Ports are created in the thread that
//! uses them.

use std::hint::black_box;
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tspose_ipc_types::{pixel_format, stage};
use tspose_node::{
    Counters, EventHandler, Flow, FrameSubscriber, NodeError, Runtime, TopicsConfig, Waker, monotonic_ns,
};

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHopConfig {
    pub width_px: usize,
    pub height_px: usize,
    /// Measured hops per transport, split over `rounds`.
    pub hops: usize,
    /// Unmeasured hops at the start of each round.
    pub warmup_hops: usize,
    /// The transports take turns this many times.
    pub rounds: usize,
    /// Pause of the sender after each acknowledgement (0: next frame at once; a camera at
    /// 100 fps leaves 10 ms, in which an idle core goes to sleep).
    pub gap_us: u64,
    /// Give up on a hop after this long.
    pub timeout_ms: u64,
    /// Hold a 0 µs CPU wake-up latency request (`/dev/cpu_dma_latency`, needs root) during
    /// the run: what a real-time deployment would do.
    pub cpu_latency_zero: bool,
}

impl FrameHopConfig {
    /// The full run (a few seconds).
    pub fn full() -> Self {
        Self {
            width_px: 1280,
            height_px: 1024,
            hops: 2000,
            warmup_hops: 20,
            rounds: 4,
            gap_us: 0,
            timeout_ms: 2000,
            cpu_latency_zero: false,
        }
    }

    /// A short run (under a second).
    pub fn quick() -> Self {
        Self {
            hops: 200,
            warmup_hops: 10,
            rounds: 2,
            ..Self::full()
        }
    }

    pub fn frame_bytes(&self) -> usize {
        self.width_px * self.height_px
    }
}

#[derive(Debug, thiserror::Error)]
pub enum HopError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error("socket: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Failed(String),
}

/// One-way latency statistics of one transport.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Latency {
    pub p50_us: f64,
    pub p99_us: f64,
    pub min_us: f64,
    pub max_us: f64,
    pub samples: usize,
}

impl Latency {
    fn from_ns(mut ns: Vec<u64>) -> Self {
        ns.sort_unstable();
        if ns.is_empty() {
            return Self {
                p50_us: f64::NAN,
                p99_us: f64::NAN,
                min_us: f64::NAN,
                max_us: f64::NAN,
                samples: 0,
            };
        }
        let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize] as f64 * 1e-3;
        Self {
            p50_us: at(0.5),
            p99_us: at(0.99),
            min_us: at(0.0),
            max_us: at(1.0),
            samples: ns.len(),
        }
    }

    fn to_json(self) -> serde_json::Value {
        serde_json::json!({"p50_us": self.p50_us, "p99_us": self.p99_us, "min_us": self.min_us,
            "max_us": self.max_us, "samples": self.samples})
    }
}

/// The figures of one run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHopResult {
    pub config: FrameHopConfig,
    pub iceoryx2: Latency,
    pub busy_poll: Latency,
    pub uds_copy: Latency,
    /// Sender side, for reference: `publish()` after the pixels are written (stamp,
    /// `send()`, `notify()`), WaitSet run.
    pub send_call: Latency,
    /// An 8-byte Unix datagram to a blocked thread: the kernel's (and hypervisor's) wake-up.
    pub wake_floor: Latency,
    /// 1-minute load average before and after the run (the machine may be shared).
    pub load_avg_1min: [Option<f64>; 2],
}

impl FrameHopResult {
    /// UDS copy p50 over iceoryx2 (WaitSet) p50 (target ≥ 10).
    pub fn ratio(&self) -> f64 {
        self.uds_copy.p50_us / self.iceoryx2.p50_us
    }

    /// The `"frame_hop"` object of the results JSON.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "iceoryx2_p50_us": self.iceoryx2.p50_us,
            "iceoryx2_p99_us": self.iceoryx2.p99_us,
            "uds_copy_p50_us": self.uds_copy.p50_us,
            "uds_copy_p99_us": self.uds_copy.p99_us,
            "busy_poll_p50_us": self.busy_poll.p50_us,
            "busy_poll_p99_us": self.busy_poll.p99_us,
            "ratio": self.ratio(),
            "frame_bytes": self.config.frame_bytes(),
            "hops": self.config.hops,
            "rounds": self.config.rounds,
            "gap_us": self.config.gap_us,
            "cpu_latency_zero": self.config.cpu_latency_zero,
            "iceoryx2": self.iceoryx2.to_json(),
            "busy_poll": self.busy_poll.to_json(),
            "uds_copy": self.uds_copy.to_json(),
            "send_call": self.send_call.to_json(),
            "wake_floor_p50_us": self.wake_floor.p50_us,
            "wake_floor": self.wake_floor.to_json(),
            "target_ratio_min": 10.0,
            "load_avg_1min": self.load_avg_1min,
        })
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "frame hop, {}×{} Mono8 ({} bytes), thread to thread, one-way, {} hops each in {} rounds, gap {} µs{}\n",
            c.width_px,
            c.height_px,
            c.frame_bytes(),
            c.hops,
            c.rounds,
            c.gap_us,
            if c.cpu_latency_zero {
                ", cpu_dma_latency 0 µs held"
            } else {
                ""
            }
        );
        s += &format!(
            "{:<36} {:>9} {:>9} {:>9} {:>9}\n",
            "transport", "p50 µs", "p99 µs", "min µs", "max µs"
        );
        for (name, l) in [
            ("iceoryx2, WaitSet wake-up", &self.iceoryx2),
            ("iceoryx2, busy-polling receive()", &self.busy_poll),
            ("Unix socket, copy on each side", &self.uds_copy),
            ("wake-up floor: 8-byte Unix datagram", &self.wake_floor),
            ("(sender: publish() after the fill)", &self.send_call),
        ] {
            s += &format!(
                "{name:<36} {:>9.1} {:>9.1} {:>9.1} {:>9.1}\n",
                l.p50_us, l.p99_us, l.min_us, l.max_us
            );
        }
        s += &format!(
            "UDS / iceoryx2 p50: {:.1}× (target ≥ 10): {}; load average {} → {}\n",
            self.ratio(),
            if self.ratio() >= 10.0 { "met" } else { "MISSED" },
            crate::fmt_load(self.load_avg_1min[0]),
            crate::fmt_load(self.load_avg_1min[1]),
        );
        s
    }
}

fn failed(what: impl Into<String>) -> HopError {
    HopError::Failed(what.into())
}

/// An instance name no other run uses.
fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "bench{tag}{}x{}x{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed),
        monotonic_ns() % 1_000_000
    )
}

/// Keeps receive − send of one frame.
fn record(latencies: &mut Vec<u64>, header: &tspose_ipc_types::FrameHeader, pixels: &[u8]) {
    let now = monotonic_ns();
    black_box((pixels.first(), pixels.last()));
    let sent = header.trail.stamps_ns[stage::SOURCE_PUBLISHED];
    latencies.push(now.saturating_sub(sent));
}

/// The blocking receiver's event handler: frames until `total`, or a timeout.
struct Receive<'a> {
    frames: &'a FrameSubscriber,
    ack: &'a Waker,
    latencies: Vec<u64>,
    total: usize,
    timeout_ns: u64,
    last_ns: u64,
    error: Option<HopError>,
}

impl EventHandler for Receive<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        let latencies = &mut self.latencies;
        if let Err(e) = self.frames.drain(|h, p| record(latencies, h, p)) {
            self.error = Some(e.into());
            return Flow::Stop;
        }
        self.last_ns = monotonic_ns();
        self.ack.wake();
        if self.latencies.len() >= self.total {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        Some(self.last_ns + self.timeout_ns)
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        self.error = Some(failed("receiver: no frame"));
        Flow::Stop
    }
}

/// The receiving side of the iceoryx2 hop; returns receive − send per frame.
fn iceoryx2_receiver(
    instance: &str,
    busy_poll: bool,
    total: usize,
    timeout: Duration,
    ack: Waker,
    ready: mpsc::Sender<()>,
) -> Result<Vec<u64>, HopError> {
    let rt = Runtime::new_tool(instance, "hop-rx", TopicsConfig::default())?;
    let frames = rt.frame_subscriber()?;
    let _ = ready.send(());
    if busy_poll {
        let mut latencies = Vec::with_capacity(total);
        while latencies.len() < total {
            let before = latencies.len();
            let t0 = Instant::now();
            let mut spins = 0u64;
            while latencies.len() == before {
                frames.drain(|h, p| record(&mut latencies, h, p))?;
                spins += 1;
                if spins.is_multiple_of(4096) && t0.elapsed() > timeout {
                    return Err(failed("busy poll: no frame"));
                }
                std::hint::spin_loop();
            }
            // The notifications would pile up unread otherwise.
            let _ = frames.listener().try_wait(|_| {});
            ack.wake();
        }
        return Ok(latencies);
    }
    let mut handler = Receive {
        frames: &frames,
        ack: &ack,
        latencies: Vec::with_capacity(total),
        total,
        timeout_ns: timeout.as_nanos() as u64,
        last_ns: monotonic_ns(),
        error: None,
    };
    rt.run(&[frames.input()], &mut handler)?;
    match handler.error {
        Some(e) => Err(e),
        None if handler.latencies.len() < total => Err(failed("receiver interrupted")),
        None => Ok(handler.latencies),
    }
}

/// iceoryx2 one-way latencies (ns), the receiver waiting in its WaitSet or busy polling, and
/// the sender's cost of `publish()` after the pixels are written (stamp, `send()`, `notify()`).
fn iceoryx2_hops(cfg: &FrameHopConfig, busy_poll: bool) -> Result<(Vec<u64>, Vec<u64>), HopError> {
    let instance = unique_instance(if busy_poll { "poll" } else { "hop" });
    let bytes = cfg.frame_bytes();
    let total = cfg.warmup_hops + cfg.hops;
    let timeout = Duration::from_millis(cfg.timeout_ms);
    let rt = Runtime::new_tool(&instance, "hop-tx", TopicsConfig::default())?;
    let publisher = rt.frame_publisher(bytes)?;
    let (ack, spec) = rt.wake_channel("ack")?;
    // `spec`: the receiver thread's end of the acknowledgement channel.
    let (ready_tx, ready_rx) = mpsc::channel();
    let rx_instance = instance.clone();
    let receiver = std::thread::Builder::new()
        .name("hop-rx".into())
        .spawn(move || iceoryx2_receiver(&rx_instance, busy_poll, total, timeout, spec, ready_tx))?;
    let sent = (|| {
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .map_err(|_| failed("receiver did not start"))?;
        let source: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
        let counters = Counters::default();
        let mut send_ns = Vec::with_capacity(total);
        for _ in 0..total {
            let mut filled_ns = 0;
            publisher
                .publish(&counters, bytes, |h, px| {
                    px.write_from(&source);
                    h.width_px = cfg.width_px as u32;
                    h.height_px = cfg.height_px as u32;
                    h.stride_bytes = cfg.width_px as u32;
                    h.pixel_format = pixel_format::MONO8;
                    filled_ns = monotonic_ns();
                    true
                })
                .map_err(|e| failed(e.to_string()))?;
            send_ns.push(monotonic_ns().saturating_sub(filled_ns));
            if !ack.wait_timeout(timeout) {
                return Err(failed("no ack from the receiver"));
            }
            if cfg.gap_us > 0 {
                std::thread::sleep(Duration::from_micros(cfg.gap_us));
            }
        }
        Ok(send_ns)
    })();
    let received = receiver.join().map_err(|_| failed("receiver panicked"))?;
    let mut send_ns = sent?;
    let mut latencies = received?;
    latencies.drain(..cfg.warmup_hops.min(latencies.len()));
    send_ns.drain(..cfg.warmup_hops.min(send_ns.len()));
    Ok((latencies, send_ns))
}

/// Unix-socket one-way latencies (ns): write of the whole frame to the end of the read.
fn uds_hops(cfg: &FrameHopConfig) -> Result<Vec<u64>, HopError> {
    let bytes = cfg.frame_bytes().max(8);
    let total = cfg.warmup_hops + cfg.hops;
    let timeout = Some(Duration::from_millis(cfg.timeout_ms));
    let (mut tx, mut rx) = UnixStream::pair()?;
    tx.set_read_timeout(timeout)?;
    rx.set_read_timeout(timeout)?;
    let receiver =
        std::thread::Builder::new()
            .name("uds-rx".into())
            .spawn(move || -> std::io::Result<Vec<u64>> {
                let mut buf = vec![0u8; bytes];
                let mut latencies = Vec::with_capacity(total);
                for _ in 0..total {
                    rx.read_exact(&mut buf)?;
                    let now = monotonic_ns();
                    let mut stamp = [0u8; 8];
                    stamp.copy_from_slice(&buf[..8]);
                    latencies.push(now.saturating_sub(u64::from_le_bytes(stamp)));
                    rx.write_all(&[1])?;
                }
                Ok(latencies)
            })?;
    let sent = (|| -> std::io::Result<()> {
        let mut frame: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
        let mut ack = [0u8; 1];
        for _ in 0..total {
            frame[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
            tx.write_all(&frame)?;
            tx.read_exact(&mut ack)?;
            if cfg.gap_us > 0 {
                std::thread::sleep(Duration::from_micros(cfg.gap_us));
            }
        }
        Ok(())
    })();
    if sent.is_err() {
        let _ = tx.shutdown(std::net::Shutdown::Both);
    }
    let received = receiver.join().map_err(|_| failed("receiver panicked"))?;
    sent?;
    let mut latencies = received?;
    latencies.drain(..cfg.warmup_hops.min(latencies.len()));
    Ok(latencies)
}

/// Wake-up floor (ns): an 8-byte datagram to a thread blocked in `recv()`; the sender copies
/// a frame between hops, as the iceoryx2 sender does.
fn datagram_hops(cfg: &FrameHopConfig) -> Result<Vec<u64>, HopError> {
    use std::os::unix::net::UnixDatagram;
    let bytes = cfg.frame_bytes();
    let total = cfg.warmup_hops + cfg.hops;
    let timeout = Some(Duration::from_millis(cfg.timeout_ms));
    let (tx, rx) = UnixDatagram::pair()?;
    let (ack_tx, ack_rx) = UnixDatagram::pair()?;
    rx.set_read_timeout(timeout)?;
    ack_rx.set_read_timeout(timeout)?;
    let receiver =
        std::thread::Builder::new()
            .name("dgram-rx".into())
            .spawn(move || -> std::io::Result<Vec<u64>> {
                let mut latencies = Vec::with_capacity(total);
                let mut stamp = [0u8; 8];
                for _ in 0..total {
                    rx.recv(&mut stamp)?;
                    let now = monotonic_ns();
                    latencies.push(now.saturating_sub(u64::from_le_bytes(stamp)));
                    ack_tx.send(&[1])?;
                }
                Ok(latencies)
            })?;
    let sent = (|| -> std::io::Result<()> {
        let source: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
        let mut scratch = vec![0u8; bytes];
        let mut ack = [0u8; 1];
        for _ in 0..total {
            scratch.copy_from_slice(black_box(&source));
            black_box(&mut scratch);
            tx.send(&monotonic_ns().to_le_bytes())?;
            ack_rx.recv(&mut ack)?;
            if cfg.gap_us > 0 {
                std::thread::sleep(Duration::from_micros(cfg.gap_us));
            }
        }
        Ok(())
    })();
    let received = receiver.join().map_err(|_| failed("receiver panicked"))?;
    sent?;
    let mut latencies = received?;
    latencies.drain(..cfg.warmup_hops.min(latencies.len()));
    Ok(latencies)
}

/// Holds a PM QoS request for 0 µs CPU wake-up latency while alive: idle cores poll
/// instead of entering a sleep state (or, in a VM, halting the vCPU).
pub struct CpuLatencyZero {
    _request: std::fs::File,
}

impl CpuLatencyZero {
    pub fn request() -> std::io::Result<Self> {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")?;
        f.write_all(&0i32.to_ne_bytes())?;
        Ok(Self { _request: f })
    }
}

/// Runs the transports in turns, in this process.
pub fn run(cfg: &FrameHopConfig) -> Result<FrameHopResult, HopError> {
    let _latency_request = if cfg.cpu_latency_zero {
        Some(CpuLatencyZero::request().map_err(|e| failed(format!("/dev/cpu_dma_latency: {e}")))?)
    } else {
        None
    };
    let load_before = crate::load_average_1min();
    let rounds = cfg.rounds.max(1);
    let (mut iceoryx2, mut send_call, mut uds, mut busy, mut floor) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for round in 0..rounds {
        // The hops split over the rounds, the remainder in the first.
        let hops = cfg.hops / rounds + if round == 0 { cfg.hops % rounds } else { 0 };
        let part = FrameHopConfig { hops, ..*cfg };
        let (latencies, send) = iceoryx2_hops(&part, false)?;
        iceoryx2.extend(latencies);
        send_call.extend(send);
        uds.extend(uds_hops(&part)?);
        busy.extend(iceoryx2_hops(&part, true)?.0);
        floor.extend(datagram_hops(&part)?);
    }
    Ok(FrameHopResult {
        config: *cfg,
        iceoryx2: Latency::from_ns(iceoryx2),
        busy_poll: Latency::from_ns(busy),
        uds_copy: Latency::from_ns(uds),
        send_call: Latency::from_ns(send_call),
        wake_floor: Latency::from_ns(floor),
        load_avg_1min: [load_before, crate::load_average_1min()],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tiny_run_measures_every_transport() {
        let cfg = FrameHopConfig {
            width_px: 320,
            height_px: 240,
            hops: 21,
            warmup_hops: 2,
            rounds: 2,
            gap_us: 100,
            timeout_ms: 5000,
            cpu_latency_zero: false,
        };
        let r = run(&cfg).unwrap();
        for l in [r.iceoryx2, r.busy_poll, r.uds_copy, r.wake_floor] {
            assert_eq!(l.samples, 21);
            assert!(l.p50_us > 0.0 && l.p50_us <= l.p99_us, "{l:?}");
        }
        let json = r.to_json();
        for key in [
            "iceoryx2_p50_us",
            "iceoryx2_p99_us",
            "uds_copy_p50_us",
            "uds_copy_p99_us",
            "busy_poll_p50_us",
            "ratio",
        ] {
            assert!(json[key].as_f64().is_some(), "{key}: {json}");
        }
    }
}
