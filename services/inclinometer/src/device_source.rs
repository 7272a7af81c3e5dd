//! Serial inclinometers: `source = "hca"` (the binary `0x68` family, ±15° class) and
//! `source = "nivel"` (Leica Nivel210/220, a few mrad). A reader thread owns the port and the
//! driver, pushes samples into an `rtrb` ring and wakes the service loop; device errors are
//! counted by the thread and reported through the source. These sensors have no clock: the
//! service's `clock` table gives the time (receive time − `min_delay_ms`).

use crate::{InclinometerError, TiltSource};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;
use tspose_devices::hca::{HcaConfig, HcaDriver, OutputMode, Resolution};
use tspose_devices::nivel::{NivelConfig, NivelDriver};
use tspose_devices::{AxisMapping, LinkConfig, RateLimitedLog, TransportError, monotonic_ns};
use tspose_ipc_types::{TiltSample, stage, tilt_flags};
use tspose_node::WakerSpec;
use tspose_sim::emulators::{EmulatorHandle, FaultSummary};

/// The `[config.hca]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HcaSourceConfig {
    pub port: Option<String>,
    /// Start the emulated sensor (from the scene) on a pseudo-terminal pair in this service.
    pub emulate: bool,
    pub baud: u32,
    pub address: u8,
    /// The model's angle resolution: 0.0001 (4-byte ±XXX.XXXX°), 0.001 (3-byte ±XX.XXX°)
    /// or 0.01 (3-byte ±XXX.XX°).
    pub resolution_deg: f64,
    pub mode: OutputMode,
    /// Polled mode: requests a second.
    pub poll_rate_hz: f64,
    /// Automatic mode: the byte sent with command 0x0C (the model's rate code).
    pub auto_code: u8,
    pub timeout_ms: u64,
    /// Readings beyond this are flagged out of range.
    pub range_deg: f64,
    pub mapping: AxisMapping,
    pub ring_capacity: usize,
}

impl Default for HcaSourceConfig {
    fn default() -> Self {
        Self {
            port: None,
            emulate: false,
            baud: 9600,
            address: 0,
            resolution_deg: 0.0001,
            mode: OutputMode::Polled,
            poll_rate_hz: 50.0,
            auto_code: 0x05,
            timeout_ms: 100,
            range_deg: 15.0,
            mapping: AxisMapping::default(),
            ring_capacity: 512,
        }
    }
}

/// The `[config.nivel]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NivelSourceConfig {
    pub port: Option<String>,
    pub emulate: bool,
    pub baud: u32,
    /// The sensor's address (`N1` … `NZ`) and the host's (`C1`).
    pub sensor_address: String,
    pub host_address: String,
    pub poll_period_ms: u64,
    pub timeout_ms: u64,
    /// The model's range: A 1.51, B 2.51, C 3.00 mrad.
    pub range_mrad: f64,
    /// Ask for the status every this many polls (0: never).
    pub status_every: u32,
    pub mapping: AxisMapping,
    pub ring_capacity: usize,
}

impl Default for NivelSourceConfig {
    fn default() -> Self {
        Self {
            port: None,
            emulate: false,
            baud: 9600,
            sensor_address: "N1".into(),
            host_address: "C1".into(),
            poll_period_ms: 1000,
            timeout_ms: 500,
            range_mrad: 1.51,
            status_every: 10,
            mapping: AxisMapping::default(),
            ring_capacity: 64,
        }
    }
}

fn check_link(port: &Option<String>, emulate: bool, baud: u32, what: &str) -> Result<(), String> {
    if !tspose_devices::STANDARD_BAUDS.contains(&baud) {
        return Err(format!(
            "{what}.baud {baud} is not one of {:?}",
            tspose_devices::STANDARD_BAUDS
        ));
    }
    if emulate == port.is_some() {
        return Err(format!("{what}: give `port` or `emulate = true` (not both)"));
    }
    Ok(())
}

impl HcaSourceConfig {
    pub fn validate(&self) -> Result<Resolution, String> {
        check_link(&self.port, self.emulate, self.baud, "hca")?;
        self.mapping.validate()?;
        if !(self.poll_rate_hz > 0.0 && self.poll_rate_hz.is_finite()) {
            return Err("hca.poll_rate_hz must be positive".into());
        }
        if !(self.range_deg > 0.0) || self.timeout_ms == 0 || self.ring_capacity == 0 {
            return Err("hca: range_deg, timeout_ms and ring_capacity must be positive".into());
        }
        if self.mode == OutputMode::Auto && self.auto_code == 0 {
            return Err("hca: auto_code 0 is the answer (polled) mode".into());
        }
        Resolution::from_deg(self.resolution_deg)
    }

    pub fn driver_config(&self, resolution: Resolution) -> HcaConfig {
        HcaConfig {
            address: self.address,
            resolution,
            mode: self.mode,
            poll_rate_hz: self.poll_rate_hz,
            auto_code: self.auto_code,
            timeout: Duration::from_millis(self.timeout_ms),
            // Timing is the service's `clock` table (receive time − min_delay_ms).
            latency: Duration::ZERO,
            mapping: self.mapping,
            range_deg: self.range_deg,
        }
    }
}

impl NivelSourceConfig {
    pub fn validate(&self) -> Result<(), String> {
        check_link(&self.port, self.emulate, self.baud, "nivel")?;
        self.mapping.validate()?;
        let addr_ok = |a: &str, first: char| {
            a.len() == 2
                && a.starts_with(first)
                && a.chars().nth(1).is_some_and(|c| c.is_ascii_alphanumeric())
        };
        if !addr_ok(&self.sensor_address, 'N') || !addr_ok(&self.host_address, 'C') {
            return Err("nivel: sensor_address is `N` + one character, host_address `C` + one".into());
        }
        if !(self.range_mrad > 0.0)
            || self.poll_period_ms == 0
            || self.timeout_ms == 0
            || self.ring_capacity == 0
        {
            return Err("nivel: range, period, timeout and ring_capacity must be positive".into());
        }
        Ok(())
    }

    pub fn driver_config(&self) -> NivelConfig {
        NivelConfig {
            sensor_address: self.sensor_address.clone(),
            host_address: self.host_address.clone(),
            poll_period: Duration::from_millis(self.poll_period_ms),
            timeout: Duration::from_millis(self.timeout_ms),
            range_mrad: self.range_mrad,
            status_every: self.status_every,
            latency: Duration::ZERO,
            mapping: self.mapping,
        }
    }
}

/// A driver the reader thread runs.
pub enum Driver {
    Hca(HcaDriver),
    Nivel(NivelDriver),
}

impl Driver {
    fn start(&mut self) -> Result<(), TransportError> {
        match self {
            Self::Hca(d) => d.start(),
            Self::Nivel(_) => Ok(()),
        }
    }

    fn next_sample(&mut self) -> Result<Option<TiltSample>, TransportError> {
        let msg = |time_ns: u64, receive_ns: u64, eta: f64, theta: f64, t_c: f64, out: bool| {
            let mut m = TiltSample {
                sequence: 0,
                time_ns,
                device_time_ns: 0,
                receive_time_ns: receive_ns,
                eta_rad: eta,
                theta_rad: theta,
                temperature_c: t_c,
                flags: if out {
                    tilt_flags::OUT_OF_RANGE
                } else {
                    tilt_flags::VALID
                },
                ..TiltSample::default()
            };
            m.trail.stamp(stage::ACQUIRED, receive_ns);
            m
        };
        Ok(match self {
            Self::Hca(d) => d.next_sample()?.map(|s| {
                msg(
                    s.time_ns,
                    s.receive_ns,
                    s.eta_rad,
                    s.theta_rad,
                    f64::NAN,
                    s.out_of_range,
                )
            }),
            Self::Nivel(d) => d.next_sample()?.map(|s| {
                msg(
                    s.time_ns,
                    s.receive_ns,
                    s.eta_rad,
                    s.theta_rad,
                    s.temperature_c,
                    s.out_of_range,
                )
            }),
        })
    }

    fn errors(&self) -> u64 {
        match self {
            Self::Hca(d) => d.errors(),
            Self::Nivel(d) => d.errors(),
        }
    }
}

/// How to build a driver on a freshly opened link.
pub enum DriverSpec {
    Hca(HcaConfig),
    Nivel(NivelConfig),
}

#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    errors: AtomicU64,
    dropped: AtomicU64,
    produced: AtomicU64,
}

pub struct DeviceTiltSource {
    consumer: rtrb::Consumer<TiltSample>,
    shared: Arc<Shared>,
    reported_errors: u64,
    reported_dropped: u64,
    thread: Option<JoinHandle<()>>,
    emulator: Option<EmulatorHandle>,
}

impl DeviceTiltSource {
    pub fn spawn(
        spec: DriverSpec,
        link: LinkConfig,
        ring_capacity: usize,
        waker: Option<WakerSpec>,
        emulator: Option<EmulatorHandle>,
    ) -> Result<Self, InclinometerError> {
        let (producer, consumer) = rtrb::RingBuffer::new(ring_capacity);
        let shared = Arc::new(Shared::default());
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("tilt-reader".into())
            .spawn(move || reader(spec, link, waker, producer, &s))
            .map_err(|e| InclinometerError::Config(format!("cannot start the reader thread: {e}")))?;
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

    /// Stops the reader and the emulator; returns what the emulator injected.
    pub fn stop(&mut self) -> Option<FaultSummary> {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.emulator.take().map(EmulatorHandle::stop)
    }

    pub fn errors(&self) -> u64 {
        self.shared.errors.load(Ordering::Relaxed)
    }
}

impl Drop for DeviceTiltSource {
    fn drop(&mut self) {
        self.stop();
    }
}

impl TiltSource for DeviceTiltSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(monotonic_ns() + 250_000_000)
    }

    fn poll(&mut self, _now_ns: u64, emit: &mut dyn FnMut(TiltSample)) {
        while let Ok(m) = self.consumer.pop() {
            emit(m);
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
    spec: DriverSpec,
    link: LinkConfig,
    waker: Option<WakerSpec>,
    mut producer: rtrb::Producer<TiltSample>,
    shared: &Shared,
) {
    let waker = waker.and_then(|s| match s.connect() {
        Ok(w) => Some(w),
        Err(e) => {
            tracing::warn!("inclinometer: no waker ({e}); the loop polls");
            None
        }
    });
    let wake = || {
        if let Some(w) = &waker {
            w.wake();
        }
    };
    let mut log = RateLimitedLog::per_second("inclinometer");
    let mut base_errors = 0u64;
    while !shared.stop.load(Ordering::Relaxed) {
        let transport = match link.open(Duration::from_secs(2)) {
            Ok(t) => t,
            Err(e) => {
                base_errors += 1;
                shared.errors.store(base_errors, Ordering::Relaxed);
                wake();
                log.warn(monotonic_ns(), format_args!("cannot open the port: {e}"));
                sleep_unless_stopped(shared, Duration::from_secs(1));
                continue;
            }
        };
        let mut driver = match &spec {
            DriverSpec::Hca(c) => Driver::Hca(HcaDriver::new(transport, *c)),
            DriverSpec::Nivel(c) => Driver::Nivel(NivelDriver::new(transport, c.clone())),
        };
        if let Err(e) = driver.start() {
            base_errors += driver.errors() + 1;
            shared.errors.store(base_errors, Ordering::Relaxed);
            wake();
            log.warn(monotonic_ns(), format_args!("set-up failed: {e}"));
            sleep_unless_stopped(shared, Duration::from_millis(500));
            continue;
        }
        let mut reported = base_errors;
        let failed = loop {
            if shared.stop.load(Ordering::Relaxed) {
                break false;
            }
            let r = driver.next_sample();
            let errors = base_errors + driver.errors();
            let mut woke = false;
            if errors != reported {
                reported = errors;
                shared.errors.store(errors, Ordering::Relaxed);
                woke = true;
            }
            match r {
                Ok(Some(m)) => {
                    shared.produced.fetch_add(1, Ordering::Relaxed);
                    if producer.push(m).is_err() {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    woke = true;
                }
                Ok(None) => {}
                Err(e) => {
                    log.warn(monotonic_ns(), format_args!("link: {e}"));
                    break true;
                }
            }
            if woke {
                wake();
            }
        };
        base_errors += driver.errors();
        shared.errors.store(base_errors, Ordering::Relaxed);
        wake();
        if failed {
            sleep_unless_stopped(shared, Duration::from_millis(200));
        }
    }
}
