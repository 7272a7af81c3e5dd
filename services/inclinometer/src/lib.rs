//! The inclinometer service: publishes (η, θ) samples on `tilt`. Its source is injected: a
//! serial sensor through a [`TiltDriver`] (`hca`: the binary `0x68` family of ±15°-class
//! sensors; `nivel`: Leica Nivel210/220, near-level set-ups), or any other [`SampleSource`]
//! the launcher provides (the simulated scene). These sensors have no clock: the `clock`
//! table gives the time (receive time − `min_delay_ms`), mapped once by the source runtime.

use serde::{Deserialize, Serialize};
use std::time::Duration;
use tspose_devices::hca::{HcaConfig, HcaDriver, OutputMode, Resolution};
use tspose_devices::nivel::{NivelConfig, NivelDriver};
use tspose_devices::{AxisMapping, LinkConfig, TiltDriver, TiltReading, Transport};
use tspose_ipc_types::{TiltSample, stage, tilt_flags, topic};
use tspose_node::Runtime;
use tspose_node::source::{
    Backoff, Connect, DeviceError, DeviceSession, DeviceThread, SampleService, SourceError,
};
use tspose_time::ClockConfig;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TiltSourceKind {
    /// Simulated from the launch file's scene (provided by the launcher).
    Sim,
    Hca,
    Nivel,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InclinometerConfig {
    pub source: TiltSourceKind,
    /// How measurement times are obtained (device clock mapping or receive time − latency).
    #[serde(default)]
    pub clock: ClockConfig,
    /// The sensor's filter delay: a reading shows the tilt of this long before its stamp.
    #[serde(default)]
    pub filter_delay_ms: f64,
    /// `source = "hca"`.
    #[serde(default)]
    pub hca: Option<HcaSourceConfig>,
    /// `source = "nivel"`.
    #[serde(default)]
    pub nivel: Option<NivelSourceConfig>,
}

impl InclinometerConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.clock.validate()?;
        if !(self.filter_delay_ms >= 0.0 && self.filter_delay_ms.is_finite()) {
            return Err(format!(
                "filter_delay_ms must be ≥ 0, not {}",
                self.filter_delay_ms
            ));
        }
        if self.clock.device_clock && self.source != TiltSourceKind::Sim {
            return Err("clock.device_clock: HCA and Nivel sensors have no clock (use min_delay_ms)".into());
        }
        match (self.source, &self.hca, &self.nivel) {
            (TiltSourceKind::Sim, None, None) => Ok(()),
            (TiltSourceKind::Hca, Some(h), None) => h.validate().map(|_| ()),
            (TiltSourceKind::Nivel, None, Some(n)) => n.validate(),
            (s, _, _) => Err(format!(
                "source `{}` takes {}",
                format!("{s:?}").to_lowercase(),
                match s {
                    TiltSourceKind::Sim => "neither an `hca` nor a `nivel` table",
                    TiltSourceKind::Hca => "an `hca` table (only)",
                    TiltSourceKind::Nivel => "a `nivel` table (only)",
                }
            )),
        }
    }
}

impl SampleService for InclinometerConfig {
    type Sample = TiltSample;
    const TOPIC: &'static str = topic::TILT;
    fn clock(&self) -> ClockConfig {
        self.clock
    }
    fn delay_ns(&self) -> u64 {
        (self.filter_delay_ms.max(0.0) * 1e6) as u64
    }
}

/// Opens the serial link and builds the configured driver on it.
struct TiltConnect {
    link: LinkConfig,
    driver: DriverConfig,
}

/// The driver of a device source and its settings.
#[derive(Debug, Clone, PartialEq)]
pub enum DriverConfig {
    Hca(HcaConfig),
    Nivel(NivelConfig),
}

impl DriverConfig {
    /// The driver on an open link (not started).
    pub fn driver(&self, transport: Box<dyn Transport>) -> Box<dyn TiltDriver> {
        match self {
            Self::Hca(c) => Box::new(HcaDriver::new(transport, *c)),
            Self::Nivel(c) => Box::new(NivelDriver::new(transport, c.clone())),
        }
    }
}

impl Connect<TiltSample> for TiltConnect {
    fn connect(&mut self) -> Result<Box<dyn DeviceSession<TiltSample>>, DeviceError> {
        let transport = self
            .link
            .open(Duration::from_secs(2))
            .map_err(|e| DeviceError::new("cannot open the port", e))?;
        let mut driver = self.driver.driver(transport);
        if let Err(e) = driver.start() {
            return Err(DeviceError::new("set-up failed", e).with_errors(driver.errors()));
        }
        Ok(Box::new(TiltSession(driver)))
    }
}

struct TiltSession(Box<dyn TiltDriver>);

impl DeviceSession<TiltSample> for TiltSession {
    fn next_sample(&mut self) -> Result<Option<TiltSample>, DeviceError> {
        match self.0.next_reading() {
            Ok(r) => Ok(r.map(|r| to_message(&r))),
            Err(e) => Err(DeviceError::new("link", e)),
        }
    }
    fn errors(&self) -> u64 {
        self.0.errors()
    }
}

/// The message of one reading (the publisher numbers it, the source runtime times it).
pub fn to_message(r: &TiltReading) -> TiltSample {
    let mut m = TiltSample {
        receive_time_ns: r.receive_ns,
        eta_rad: r.eta_rad,
        theta_rad: r.theta_rad,
        temperature_c: r.temperature_c,
        flags: if r.out_of_range {
            tilt_flags::OUT_OF_RANGE
        } else {
            tilt_flags::VALID
        },
        ..TiltSample::default()
    };
    m.trail.stamp(stage::ACQUIRED, r.receive_ns);
    m
}

/// The device source of `config` (`hca` or `nivel`): a device thread reading the sensor,
/// reopening the port with backoff.
pub fn device_source(
    rt: &Runtime,
    config: &InclinometerConfig,
) -> Result<DeviceThread<TiltSample>, SourceError> {
    let (link, driver, ring) = device_link(config)?;
    Ok(DeviceThread::spawn(
        rt,
        "tilt-reader",
        TiltConnect { link, driver },
        ring,
        Backoff::default(),
    )?)
}

/// The link, the driver settings and the ring capacity of a device source (`hca` or
/// `nivel`), validated: what the device thread opens (and `tspose doctor` checks).
pub fn device_link(config: &InclinometerConfig) -> Result<(LinkConfig, DriverConfig, usize), SourceError> {
    config.validate().map_err(SourceError::config("inclinometer"))?;
    match (&config.hca, &config.nivel) {
        (Some(h), _) if config.source == TiltSourceKind::Hca => {
            let resolution = h.validate().map_err(SourceError::config("inclinometer"))?;
            tracing::info!(resolution_deg = resolution.deg(), angle_bytes = resolution.bytes, mode = ?h.mode, port = %h.port, "hca inclinometer");
            let link = LinkConfig::Serial {
                path: h.port.clone(),
                baud: h.baud,
            };
            Ok((
                link,
                DriverConfig::Hca(h.driver_config(resolution)),
                h.ring_capacity,
            ))
        }
        (_, Some(n)) if config.source == TiltSourceKind::Nivel => {
            tracing::info!(port = %n.port, sensor = %n.sensor_address, "nivel inclinometer");
            let link = LinkConfig::Serial {
                path: n.port.clone(),
                baud: n.baud,
            };
            Ok((link, DriverConfig::Nivel(n.driver_config()), n.ring_capacity))
        }
        _ => Err(SourceError::config("inclinometer")("not a device source".into())),
    }
}

/// The `[config.hca]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HcaSourceConfig {
    /// The serial device (e.g. `/dev/ttyUSB0`).
    pub port: String,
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
            port: String::new(),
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
    /// The serial device.
    pub port: String,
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
            port: String::new(),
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

fn check_link(port: &str, baud: u32, what: &str) -> Result<(), String> {
    if !tspose_devices::STANDARD_BAUDS.contains(&baud) {
        return Err(format!(
            "{what}.baud {baud} is not one of {:?}",
            tspose_devices::STANDARD_BAUDS
        ));
    }
    if port.is_empty() {
        return Err(format!("{what}: `port` is missing"));
    }
    Ok(())
}

impl HcaSourceConfig {
    pub fn validate(&self) -> Result<Resolution, String> {
        check_link(&self.port, self.baud, "hca")?;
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
            mapping: self.mapping,
            range_deg: self.range_deg,
        }
    }
}

impl NivelSourceConfig {
    pub fn validate(&self) -> Result<(), String> {
        check_link(&self.port, self.baud, "nivel")?;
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
            mapping: self.mapping,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_are_checked() {
        for good in [
            "source = \"hca\"\n[hca]\nport = \"/dev/x\"\n",
            "source = \"nivel\"\n[nivel]\nport = \"/dev/x\"\nsensor_address = \"N3\"\n",
            "source = \"sim\"\nfilter_delay_ms = 2.5\n",
        ] {
            let c: InclinometerConfig = toml::from_str(good).unwrap();
            assert_eq!(c.validate(), Ok(()), "{good}");
        }
        for bad in [
            "source = \"hca\"\n[hca]\nport = \"/dev/x\"\nresolution_deg = 0.5\n",
            "source = \"hca\"\n[hca]\nport = \"/dev/x\"\nmapping = { eta = \"+x\", theta = \"-x\" }\n",
            "source = \"hca\"\n[hca]\nbaud = 9600\n",
            "source = \"hca\"\n[nivel]\nport = \"/dev/x\"\n",
            "source = \"sim\"\n[hca]\nport = \"/dev/x\"\n",
            "source = \"hca\"\nclock = { device_clock = true }\n[hca]\nport = \"/dev/x\"\n",
            "source = \"sim\"\nfilter_delay_ms = -1.0\n",
            "source = \"hca\"\n[hca]\nemulate = true\n",
        ] {
            let rejected = toml::from_str::<InclinometerConfig>(bad).map_or(true, |c| c.validate().is_err());
            assert!(rejected, "{bad}");
        }
    }

    /// Ends the test process if `limit` passes before the returned sender is dropped: a
    /// device thread that never stops would hang the test instead of failing it.
    fn watchdog(limit: Duration) -> std::sync::mpsc::Sender<()> {
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        std::thread::spawn(move || {
            if rx.recv_timeout(limit) == Err(std::sync::mpsc::RecvTimeoutError::Timeout) {
                eprintln!("the device thread did not stop within {limit:?}");
                std::process::exit(101);
            }
        });
        tx
    }

    fn hca_on(port: &str) -> InclinometerConfig {
        toml::from_str(&format!(
            "source = \"hca\"\nclock = {{ min_delay_ms = 1.0 }}\n[hca]\nport = \"{port}\"\nbaud = 9600\nresolution_deg = 0.0001\n"
        ))
        .unwrap()
    }

    /// Polls `f` every 5 ms until it gives a value or `limit` passes.
    fn wait_for<T>(limit: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < limit {
            if let Some(x) = f() {
                return Some(x);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    #[test]
    fn a_line_that_never_goes_quiet_is_named_counted_and_does_not_block_stop() {
        use tspose_node::source::Acquisition;
        use tspose_sim::emulators::hca;
        let _watchdog = watchdog(Duration::from_secs(120));
        // After 20 polls the sensor restarts in automatic output and keeps the line busy.
        let emu = hca::spawn_pty_streaming_after(20).unwrap();
        let instance = format!("inclquiet{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "inclinometer", tspose_node::TopicsConfig::default()).unwrap();
        let mut source = device_source(&rt, &hca_on(emu.path())).unwrap();
        assert!(
            source.wait_first(Duration::from_secs(20)),
            "polled readings first"
        );
        let t0 = std::time::Instant::now();
        let error = wait_for(Duration::from_secs(30), || source.take_last_error());
        let named_after = t0.elapsed();
        let error = error.expect("the device thread reports an error");
        println!("after the power cycle: `{error}` ({named_after:?} after the first reading)");
        assert!(error.contains("never went quiet"), "{error}");
        assert!(source.take_errors() >= 1, "counted");
        // The session ended, the link was reopened and the output mode set again: readings.
        let produced = source.produced();
        assert!(
            wait_for(Duration::from_secs(30), || (source.produced() >= produced + 10)
                .then_some(()))
            .is_some(),
            "readings again"
        );
        let t0 = std::time::Instant::now();
        source.stop();
        let stopped_in = t0.elapsed();
        println!("stopped in {stopped_in:?}");
        assert!(stopped_in < Duration::from_secs(2), "{stopped_in:?}");
        emu.stop();
    }

    #[test]
    fn a_chattering_line_is_named_and_does_not_block_stop() {
        use tspose_node::source::Acquisition;
        let _watchdog = watchdog(Duration::from_secs(120));
        let line =
            tspose_sim::emulators::chatter::spawn_pty(vec![0x55; 8], Duration::from_millis(1)).unwrap();
        let instance = format!("inclchatter{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "inclinometer", tspose_node::TopicsConfig::default()).unwrap();
        let mut source = device_source(&rt, &hca_on(line.path())).unwrap();
        let error = wait_for(Duration::from_secs(30), || source.take_last_error()).expect("an error");
        println!("chattering line: `{error}`");
        assert!(error.contains("another device"), "{error}");
        assert!(source.take_errors() >= 1);
        let t0 = std::time::Instant::now();
        source.stop();
        let stopped_in = t0.elapsed();
        println!("stopped in {stopped_in:?}");
        assert!(stopped_in < Duration::from_secs(2), "{stopped_in:?}");
        line.stop();
    }

    #[test]
    fn readings_become_messages() {
        let m = to_message(&TiltReading {
            receive_ns: 7,
            eta_rad: 0.1,
            theta_rad: -0.2,
            temperature_c: f64::NAN,
            out_of_range: true,
        });
        assert_eq!(
            (m.receive_time_ns, m.flags, m.trail.stamps_ns[stage::ACQUIRED]),
            (7, tilt_flags::OUT_OF_RANGE, 7)
        );
    }
}
