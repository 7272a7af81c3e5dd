//! `source = "geocom"`: a Leica instrument in tracking mode over a serial port or TCP (or the
//! emulated one with `emulate = true`). A reader thread owns the link and the tracking
//! session, pushes observations into an `rtrb` ring and wakes the service loop, which
//! drains the ring and publishes. Device errors are counted by the thread and reported
//! through the source. The observations carry the instrument's DistTime as `device_time_ns`;
//! the service's `clock` table maps it to host time (`device_clock = true`, `min_delay_ms` ≈
//! processing + the reply's time on the wire).

use crate::{StationError, StationSource};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;
use tspose_devices::geocom::{
    Client, ClientConfig, Observation, ObservationKind, RelockPolicy, TrackingConfig, TrackingSession,
};
use tspose_devices::{LinkConfig, MinDelayOffset, RateLimitedLog, monotonic_ns};
use tspose_ipc_types::{StationObservation, stage, station_flags};
use tspose_node::WakerSpec;
use tspose_sim::emulators::{EmulatorHandle, FaultSummary};

/// The `[config.geocom]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeocomSourceConfig {
    /// Serial device (e.g. `/dev/ttyUSB0`).
    pub port: Option<String>,
    /// `host:port` of a TCP link. With `emulate`, the address the emulator listens on
    /// (`127.0.0.1:0`: any free port).
    pub tcp: Option<String>,
    /// Start the emulated instrument (from the scene) inside this service: on a
    /// pseudo-terminal pair, or on TCP loopback when `tcp` is set.
    pub emulate: bool,
    /// Serial rate (the instrument's default is 19200; up to 115200).
    pub baud: u32,
    /// Add the CRC-16 field to requests and require it in replies.
    pub crc: bool,
    /// Timeout of one measurement call.
    pub timeout_ms: u64,
    /// Timeout of the set-up and re-lock calls (they move the telescope).
    pub setup_timeout_ms: u64,
    pub connect_timeout_ms: u64,
    /// Consecutive timeouts after which the link is reopened.
    pub reconnect_after_timeouts: u32,
    /// WaitTime of TMC_GetFullMeas (ms).
    pub wait_ms: u32,
    /// TMC_INCLINE_PRG: 0 measure, 1 automatic, 2 model.
    pub incline_mode: u8,
    /// EDM mode for tracking (7 = EDM_CONT_DYNAMIC, IR tracking).
    pub edm_mode: u8,
    /// AUT_FineAdjust before AUT_LockIn.
    pub fine_adjust: bool,
    /// Time between re-lock attempts while the lock is lost.
    pub relock_interval_ms: u64,
    /// Re-lock attempts before giving up (0: never).
    pub relock_max_attempts: u32,
    /// Pairs in the clock offset window.
    pub clock_window: usize,
    /// Observations the ring holds between the reader thread and the loop.
    pub ring_capacity: usize,
}

impl Default for GeocomSourceConfig {
    fn default() -> Self {
        Self {
            port: None,
            tcp: None,
            emulate: false,
            baud: 19200,
            crc: false,
            timeout_ms: 300,
            setup_timeout_ms: 5000,
            connect_timeout_ms: 2000,
            reconnect_after_timeouts: 3,
            wait_ms: 0,
            incline_mode: 1,
            edm_mode: tspose_devices::geocom::edm_mode::CONT_DYNAMIC,
            fine_adjust: true,
            relock_interval_ms: 200,
            relock_max_attempts: 0,
            clock_window: 200,
            ring_capacity: 256,
        }
    }
}

impl GeocomSourceConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !tspose_devices::STANDARD_BAUDS.contains(&self.baud) {
            return Err(format!(
                "geocom.baud {} is not one of {:?}",
                self.baud,
                tspose_devices::STANDARD_BAUDS
            ));
        }
        if !self.emulate && self.port.is_none() == self.tcp.is_none() {
            return Err("geocom: give exactly one of `port` or `tcp` (or `emulate = true`)".into());
        }
        if self.emulate && self.port.is_some() {
            return Err("geocom: `emulate` makes its own port; drop `port`".into());
        }
        if self.timeout_ms == 0 || self.setup_timeout_ms == 0 || self.ring_capacity == 0 {
            return Err("geocom: timeouts and ring_capacity must be positive".into());
        }
        Ok(())
    }

    pub fn tracking(&self) -> TrackingConfig {
        TrackingConfig {
            wait_ms: self.wait_ms,
            incline_mode: self.incline_mode,
            edm_mode: self.edm_mode,
            fine_adjust: self.fine_adjust,
            setup_timeout: Duration::from_millis(self.setup_timeout_ms),
            relock: RelockPolicy {
                interval: Duration::from_millis(self.relock_interval_ms),
                max_attempts: self.relock_max_attempts,
            },
            ..TrackingConfig::default()
        }
    }

    pub fn client(&self) -> ClientConfig {
        ClientConfig {
            crc: self.crc,
            timeout: Duration::from_millis(self.timeout_ms),
            reconnect_after_timeouts: self.reconnect_after_timeouts,
        }
    }
}

/// The message of one observation (the publisher numbers it).
pub fn to_message(o: &Observation) -> StationObservation {
    let mut flags = match o.kind {
        ObservationKind::Full => station_flags::VALID,
        ObservationKind::Warning => station_flags::VALID | station_flags::WARNING,
        ObservationKind::AnglesOnly => station_flags::ANGLES_ONLY,
    };
    if o.lock_lost {
        flags |= station_flags::LOCK_LOST;
    }
    if o.clock_relocked {
        flags |= station_flags::CLOCK_RELOCKED;
    }
    let mut msg = StationObservation {
        sequence: 0,
        time_ns: o.time_ns,
        device_time_ns: u64::try_from(o.device_time_ms)
            .unwrap_or(0)
            .saturating_mul(1_000_000),
        receive_time_ns: o.receive_ns,
        hz_rad: o.hz_rad,
        zenith_rad: o.zenith_rad,
        slope_distance_m: o.slope_distance_m,
        flags,
        return_code: o.return_code.code(),
        ..StationObservation::default()
    };
    msg.trail.stamp(stage::ACQUIRED, o.receive_ns);
    msg
}

#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    errors: AtomicU64,
    dropped: AtomicU64,
    produced: AtomicU64,
}

/// The reader thread's end: the ring consumer and the counters.
pub struct GeocomSource {
    consumer: rtrb::Consumer<StationObservation>,
    shared: Arc<Shared>,
    reported_errors: u64,
    reported_dropped: u64,
    thread: Option<JoinHandle<()>>,
    emulator: Option<EmulatorHandle>,
}

impl GeocomSource {
    /// Starts the reader thread on `link`; `waker` (from `Runtime::wake_channel`) wakes the loop.
    pub fn spawn(
        config: GeocomSourceConfig,
        link: LinkConfig,
        waker: Option<WakerSpec>,
        emulator: Option<EmulatorHandle>,
    ) -> Result<Self, StationError> {
        let (producer, consumer) = rtrb::RingBuffer::new(config.ring_capacity);
        let shared = Arc::new(Shared::default());
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("geocom-reader".into())
            .spawn(move || reader(config, link, waker, producer, &s))
            .map_err(|e| StationError::Config(format!("cannot start the reader thread: {e}")))?;
        Ok(Self {
            consumer,
            shared,
            reported_errors: 0,
            reported_dropped: 0,
            thread: Some(thread),
            emulator,
        })
    }

    /// Waits until the first sample is in the ring (or `limit` passed): a service is "ready"
    /// once its device produces. Returns whether a sample came.
    pub fn wait_first(&self, limit: Duration) -> bool {
        let end = monotonic_ns() + limit.as_nanos() as u64;
        while monotonic_ns() < end {
            if self.shared.produced.load(Ordering::Relaxed) > 0 {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }

    /// Stops the reader thread and the emulator; returns the faults the emulator injected.
    pub fn stop(&mut self) -> Option<FaultSummary> {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.emulator.take().map(EmulatorHandle::stop)
    }

    /// Device errors counted by the reader thread so far.
    pub fn errors(&self) -> u64 {
        self.shared.errors.load(Ordering::Relaxed)
    }
}

impl Drop for GeocomSource {
    fn drop(&mut self) {
        self.stop();
    }
}

impl StationSource for GeocomSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        // The reader wakes the loop; this only bounds a missed wake-up.
        Some(monotonic_ns() + 250_000_000)
    }

    fn poll(&mut self, _now_ns: u64, emit: &mut dyn FnMut(StationObservation)) {
        while let Ok(msg) = self.consumer.pop() {
            emit(msg);
        }
    }

    fn take_errors(&mut self) -> u64 {
        let e = self.shared.errors.load(Ordering::Relaxed);
        let d = e.saturating_sub(self.reported_errors);
        self.reported_errors = e;
        d
    }

    fn take_lost(&mut self) -> u64 {
        let e = self.shared.dropped.load(Ordering::Relaxed);
        let d = e.saturating_sub(self.reported_dropped);
        self.reported_dropped = e;
        d
    }
}

fn sleep_unless_stopped(shared: &Shared, d: Duration) {
    let end = monotonic_ns() + d.as_nanos() as u64;
    while !shared.stop.load(Ordering::Relaxed) && monotonic_ns() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn reader(
    config: GeocomSourceConfig,
    link: LinkConfig,
    waker: Option<WakerSpec>,
    mut producer: rtrb::Producer<StationObservation>,
    shared: &Shared,
) {
    let waker = waker.and_then(|spec| match spec.connect() {
        Ok(w) => Some(w),
        Err(e) => {
            tracing::warn!("geocom: no waker ({e}); the loop polls");
            None
        }
    });
    let wake = || {
        if let Some(w) = &waker {
            w.wake();
        }
    };
    let mut log = RateLimitedLog::per_second("geocom");
    // Errors of sessions that ended, plus link and set-up failures.
    let mut base_errors = 0u64;
    let connect_timeout = Duration::from_millis(config.connect_timeout_ms);
    while !shared.stop.load(Ordering::Relaxed) {
        let transport = match link.open(connect_timeout) {
            Ok(t) => t,
            Err(e) => {
                base_errors += 1;
                shared.errors.store(base_errors, Ordering::Relaxed);
                wake();
                log.warn(monotonic_ns(), format_args!("cannot open the link: {e}"));
                sleep_unless_stopped(shared, Duration::from_secs(1));
                continue;
            }
        };
        let client = Client::new(transport, config.client());
        let clock = Box::new(MinDelayOffset::new(config.clock_window, 1_000_000_000));
        let mut session = TrackingSession::new(client, config.tracking(), clock);
        if let Err(e) = session.start() {
            base_errors += session.errors() + 1;
            shared.errors.store(base_errors, Ordering::Relaxed);
            wake();
            log.warn(monotonic_ns(), format_args!("set-up failed: {e}"));
            sleep_unless_stopped(shared, Duration::from_millis(500));
            continue;
        }
        let mut reported = base_errors;
        let ended = loop {
            if shared.stop.load(Ordering::Relaxed) {
                break None;
            }
            let step = session.step();
            let errors = base_errors + session.errors();
            let mut woke = false;
            if errors != reported {
                reported = errors;
                shared.errors.store(errors, Ordering::Relaxed);
                woke = true;
            }
            match step {
                Ok(Some(o)) => {
                    shared.produced.fetch_add(1, Ordering::Relaxed);
                    if producer.push(to_message(&o)).is_err() {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    woke = true;
                }
                Ok(None) => {}
                Err(e) => break Some(e),
            }
            if woke {
                wake();
            }
        };
        let c = session.client().stats;
        tracing::info!(
            errors = session.errors(),
            lock_losses = session.lock_losses,
            relocks = session.relocks,
            repeats = session.repeats,
            calls = c.calls,
            timeouts = c.timeouts,
            stale_replies = c.stale_replies,
            reconnects = c.reconnects,
            "geocom session ended"
        );
        base_errors += session.errors();
        shared.errors.store(base_errors, Ordering::Relaxed);
        wake();
        if let Some(e) = &ended {
            log.warn(monotonic_ns(), format_args!("session ended: {e}"));
            sleep_unless_stopped(shared, Duration::from_millis(200));
        }
    }
}
