//! One 1280×1024 Mono8 frame (1.3 MB) from one thread to another, one-way latency. Every
//! receiver reads every byte (a checksum over the frame, checked against the sender's) before
//! it stamps the arrival, so no transport is credited for bytes it never had to move:
//!
//! - iceoryx2: our frame topic ([`Runtime::frame_publisher`] / [`Runtime::frame_subscriber`]);
//!   the sender's `FramePublisher::publish` stamps the header just before `send()`, the
//!   receiver sleeps in its WaitSet ([`Runtime::run`], as every service does), holds the
//!   sample in shared memory (zero copy) and sums it.
//! - busy polling: the same, the receiver spinning on `receive()` instead of waiting.
//! - Zenoh with its shared-memory transport (what a user would pick instead): two peer sessions
//!   on loopback TCP, the sender allocating the frame in Zenoh's POSIX shared memory, the
//!   receiver summing the buffer it is handed (counted: received in shared memory or not).
//! - Unix domain socket: the sender writes the whole buffer (stamp in its first 8 bytes),
//!   the receiver reads it into its own buffer; both blocking.
//! - The machine's wake-up floor: an 8-byte Unix datagram to a thread blocked in `recv()`,
//!   the sender doing the same 1.3 MB copy between hops as the iceoryx2 sender's fill (so the
//!   receiver sleeps as long). On a virtual machine whose idle vCPUs halt this alone can be
//!   tens of µs. With [`FrameHopConfig::cpu_latency_zero`] the run holds a 0 µs PM QoS request
//!   (`/dev/cpu_dma_latency`), so that idle cores poll instead of sleeping.
//!
//! Each hop is acknowledged (an iceoryx2 event, a byte on the socket, a channel) before the
//! next one (after an optional gap), so no frame queues behind another. The transports take
//! turns in rounds so that they share the machine's conditions. Ports are created in the
//! thread that uses them.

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
    /// Zenoh over its shared-memory transport, and how many measured frames arrived in
    /// shared memory (the rest were copied over TCP).
    pub zenoh_shm: Latency,
    pub zenoh_frames_in_shm: usize,
    /// Sender side, for reference: `publish()` after the pixels are written (stamp,
    /// `send()`, `notify()`), WaitSet run.
    pub send_call: Latency,
    /// An 8-byte Unix datagram to a blocked thread: the kernel's (and hypervisor's) wake-up.
    pub wake_floor: Latency,
    /// 1-minute load average before and after the run (the machine may be shared).
    pub load_avg_1min: [Option<f64>; 2],
}

impl FrameHopResult {
    /// UDS copy p50 over iceoryx2 (WaitSet) p50, both receivers reading every byte.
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
            "zenoh_shm_p50_us": self.zenoh_shm.p50_us,
            "zenoh_shm_p99_us": self.zenoh_shm.p99_us,
            "zenoh_shm": self.zenoh_shm.to_json(),
            "zenoh_frames_in_shm": self.zenoh_frames_in_shm,
            "receivers_read_every_byte": true,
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
            "load_avg_1min": self.load_avg_1min,
        })
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "frame hop, {}×{} Mono8 ({} bytes), thread to thread, one-way, every byte summed by the receiver, {} hops each in {} rounds, gap {} µs{}\n",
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
            ("Zenoh, shared-memory transport", &self.zenoh_shm),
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
            "Zenoh: {} of {} frames arrived in shared memory; Zenoh / iceoryx2 p50: {:.1}×\n",
            self.zenoh_frames_in_shm,
            self.zenoh_shm.samples,
            self.zenoh_shm.p50_us / self.iceoryx2.p50_us
        );
        s += &format!(
            "UDS / iceoryx2 p50, both receivers reading every byte: {:.1}×; load average {} → {}\n",
            self.ratio(),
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

/// The frames' pattern (every transport sends the same bytes).
fn pattern(bytes: usize) -> Vec<u8> {
    (0..bytes).map(|i| (i % 251) as u8).collect()
}

/// A sum over every byte after the first 8 (where the socket transports carry their stamp), as
/// little-endian u64 words: reads the whole frame at memory speed.
pub fn checksum(frame: &[u8]) -> u64 {
    let body = frame.get(8..).unwrap_or_default();
    let words = body.chunks_exact(8);
    let tail = words
        .remainder()
        .iter()
        .fold(0u64, |a, &b| a.rotate_left(8) ^ u64::from(b));
    words
        .map(|w| u64::from_le_bytes(w.try_into().unwrap_or_default()))
        .fold(0u64, u64::wrapping_add)
        .wrapping_add(tail)
}

/// Checks a received frame's sum, then keeps receive − send.
fn record_frame(latencies: &mut Vec<u64>, expected: u64, frame: &[u8], sent_ns: u64) -> Result<(), HopError> {
    if checksum(black_box(frame)) != expected {
        return Err(failed("a frame arrived with the wrong checksum"));
    }
    latencies.push(monotonic_ns().saturating_sub(sent_ns));
    Ok(())
}

fn record(
    latencies: &mut Vec<u64>,
    expected: u64,
    header: &tspose_ipc_types::FrameHeader,
    pixels: &[u8],
) -> Result<(), HopError> {
    record_frame(
        latencies,
        expected,
        pixels,
        header.trail.stamps_ns[stage::SOURCE_PUBLISHED],
    )
}

/// The blocking receiver's event handler: frames until `total`, or a timeout.
struct Receive<'a> {
    frames: &'a FrameSubscriber,
    expected: u64,
    ack: &'a Waker,
    latencies: Vec<u64>,
    total: usize,
    timeout_ns: u64,
    last_ns: u64,
    error: Option<HopError>,
}

impl EventHandler for Receive<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        let (latencies, expected) = (&mut self.latencies, self.expected);
        let mut bad = None;
        if let Err(e) = self.frames.drain(|h, p| {
            if let Err(e) = record(latencies, expected, h, p) {
                bad = Some(e);
            }
        }) {
            self.error = Some(e.into());
            return Flow::Stop;
        }
        if let Some(e) = bad {
            self.error = Some(e);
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
    expected: u64,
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
        let mut bad = None;
        while latencies.len() < total {
            let before = latencies.len();
            let t0 = Instant::now();
            let mut spins = 0u64;
            while latencies.len() == before {
                frames.drain(|h, p| {
                    if let Err(e) = record(&mut latencies, expected, h, p) {
                        bad = Some(e);
                    }
                })?;
                if let Some(e) = bad.take() {
                    return Err(e);
                }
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
        expected,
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
    let source = pattern(bytes);
    let expected = checksum(&source);
    let receiver = std::thread::Builder::new().name("hop-rx".into()).spawn(move || {
        iceoryx2_receiver(&rx_instance, expected, busy_poll, total, timeout, spec, ready_tx)
    })?;
    let sent = (|| {
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .map_err(|_| failed("receiver did not start"))?;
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
    let mut frame = pattern(bytes);
    let expected = checksum(&frame);
    let receiver =
        std::thread::Builder::new()
            .name("uds-rx".into())
            .spawn(move || -> Result<Vec<u64>, HopError> {
                let mut buf = vec![0u8; bytes];
                let mut latencies = Vec::with_capacity(total);
                for _ in 0..total {
                    rx.read_exact(&mut buf)?;
                    record_frame(&mut latencies, expected, &buf, stamp_of(&buf))?;
                    rx.write_all(&[1])?;
                }
                Ok(latencies)
            })?;
    let sent = (|| -> std::io::Result<()> {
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

/// The send stamp in a frame's first 8 bytes.
fn stamp_of(frame: &[u8]) -> u64 {
    frame
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map_or(0, u64::from_le_bytes)
}

/// Zenoh one-way latencies (ns) over its shared-memory transport, and how many frames arrived
/// in shared memory: two peer sessions on loopback TCP, the frame allocated in the sender's
/// POSIX shared-memory provider.
fn zenoh_hops(cfg: &FrameHopConfig) -> Result<(Vec<u64>, usize), HopError> {
    use zenoh::Wait;
    use zenoh::shm::{BlockOn, GarbageCollect, ShmProviderBuilder};
    let zerr = |what: &'static str| move |e: zenoh::Error| failed(format!("zenoh {what}: {e}"));
    let bytes = cfg.frame_bytes().max(16);
    let total = cfg.warmup_hops + cfg.hops;
    let timeout = Duration::from_millis(cfg.timeout_ms);
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0")?;
        l.local_addr()?.port()
    };
    let config = |listen: bool| -> Result<zenoh::Config, HopError> {
        let mut c = zenoh::Config::default();
        let endpoint = format!("[\"tcp/127.0.0.1:{port}\"]");
        let set = |c: &mut zenoh::Config, k: &str, v: &str| {
            c.insert_json5(k, v)
                .map_err(|e| failed(format!("zenoh config {k}: {e}")))
        };
        set(&mut c, "mode", "\"peer\"")?;
        set(&mut c, "scouting/multicast/enabled", "false")?;
        set(&mut c, "transport/shared_memory/enabled", "true")?;
        set(
            &mut c,
            if listen {
                "listen/endpoints"
            } else {
                "connect/endpoints"
            },
            &endpoint,
        )?;
        if !listen {
            set(&mut c, "listen/endpoints", "[]")?;
        }
        Ok(c)
    };
    let tx = zenoh::open(config(true)?).wait().map_err(zerr("open"))?;
    let rx = zenoh::open(config(false)?).wait().map_err(zerr("open"))?;
    let key = format!("tspose/bench/hop{}", unique_instance("z"));
    let (ack_tx, ack_rx) = mpsc::channel::<()>();
    let subscriber = rx.declare_subscriber(&key).wait().map_err(zerr("subscriber"))?;
    let publisher = tx.declare_publisher(&key).wait().map_err(zerr("publisher"))?;
    let source = pattern(bytes);
    let expected = checksum(&source);
    let receiver = std::thread::Builder::new().name("zenoh-rx".into()).spawn(
        move || -> Result<(Vec<u64>, usize), HopError> {
            let mut latencies = Vec::with_capacity(total);
            let mut in_shm = 0;
            while latencies.len() < total {
                let sample = subscriber
                    .recv_timeout(timeout)
                    .map_err(|e| failed(format!("zenoh receive: {e}")))?
                    .ok_or_else(|| failed("zenoh: no frame"))?;
                let payload = sample.payload();
                match payload.as_shm() {
                    Some(shm) => {
                        in_shm += 1;
                        record_frame(&mut latencies, expected, shm, stamp_of(shm))?;
                    }
                    None => {
                        let b = payload.to_bytes();
                        record_frame(&mut latencies, expected, &b, stamp_of(&b))?;
                    }
                }
                let _ = ack_tx.send(());
            }
            Ok((latencies, in_shm))
        },
    )?;
    // The subscriber's declaration reaches the publisher's session first: wait for the match
    // event (the listener is declared before the status is read, so none is missed).
    let matches = publisher
        .matching_listener()
        .wait()
        .map_err(zerr("matching listener"))?;
    let mut matched = publisher
        .matching_status()
        .wait()
        .map_err(zerr("matching status"))?
        .matching();
    let t0 = Instant::now();
    while !matched {
        let left = timeout
            .checked_sub(t0.elapsed())
            .ok_or_else(|| failed("zenoh: the subscriber never matched"))?;
        matched = matches
            .recv_timeout(left)
            .map_err(zerr("matching listener"))?
            .is_some_and(|m| m.matching());
    }
    drop(matches);
    let provider = ShmProviderBuilder::default_backend(bytes * 8)
        .wait()
        .map_err(zerr("shared-memory provider"))?;
    let sent = (|| -> Result<(), HopError> {
        for _ in 0..total {
            let mut buf = provider
                .alloc(bytes)
                .with_policy::<BlockOn<GarbageCollect>>()
                .wait()
                .map_err(|e| failed(format!("zenoh shared-memory allocation: {e:?}")))?;
            buf[8..].copy_from_slice(&source[8..]);
            buf[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
            publisher.put(buf).wait().map_err(zerr("put"))?;
            ack_rx
                .recv_timeout(timeout)
                .map_err(|_| failed("no ack from the zenoh receiver"))?;
            if cfg.gap_us > 0 {
                std::thread::sleep(Duration::from_micros(cfg.gap_us));
            }
        }
        Ok(())
    })();
    drop(publisher);
    let received = receiver.join().map_err(|_| failed("receiver panicked"))?;
    let _ = tx.close().wait();
    let _ = rx.close().wait();
    sent?;
    let (mut latencies, in_shm) = received?;
    latencies.drain(..cfg.warmup_hops.min(latencies.len()));
    Ok((latencies, in_shm))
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
        let source = pattern(bytes);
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
    let (mut zenoh, mut zenoh_in_shm) = (Vec::new(), 0);
    for round in 0..rounds {
        // The hops split over the rounds, the remainder in the first.
        let hops = cfg.hops / rounds + if round == 0 { cfg.hops % rounds } else { 0 };
        let part = FrameHopConfig { hops, ..*cfg };
        let (latencies, send) = iceoryx2_hops(&part, false)?;
        iceoryx2.extend(latencies);
        send_call.extend(send);
        uds.extend(uds_hops(&part)?);
        let (z, in_shm) = zenoh_hops(&part)?;
        zenoh.extend(z);
        zenoh_in_shm += in_shm.min(hops);
        busy.extend(iceoryx2_hops(&part, true)?.0);
        floor.extend(datagram_hops(&part)?);
    }
    Ok(FrameHopResult {
        config: *cfg,
        iceoryx2: Latency::from_ns(iceoryx2),
        busy_poll: Latency::from_ns(busy),
        uds_copy: Latency::from_ns(uds),
        zenoh_shm: Latency::from_ns(zenoh),
        zenoh_frames_in_shm: zenoh_in_shm,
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
        for l in [r.iceoryx2, r.busy_poll, r.uds_copy, r.zenoh_shm, r.wake_floor] {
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
            "zenoh_shm_p50_us",
            "ratio",
        ] {
            assert!(json[key].as_f64().is_some(), "{key}: {json}");
        }
        assert_eq!(r.zenoh_frames_in_shm, 21, "Zenoh fell back to copying over TCP");
    }

    #[test]
    fn the_checksum_reads_every_byte_after_the_stamp() {
        let mut f = pattern(1001);
        let sum = checksum(&f);
        f[..8].copy_from_slice(&[9; 8]);
        assert_eq!(checksum(&f), sum);
        for i in [8, 500, 1000] {
            let mut g = f.clone();
            g[i] ^= 1;
            assert_ne!(checksum(&g), sum, "byte {i}");
        }
    }
}
