//! Device links against the emulators of tspose-sim: GeoCOM TMC_GetFullMeas polling through
//! a pseudo-terminal at 115200 and 19200 baud and over TCP loopback (rate, calls per new
//! measurement, age of a measurement when its reply is in), the HCA inclinometer's automatic
//! output through a PTY, and the emulators' byte pacing against the nominal wire time.
//! These are the timing figures the device tests do not assert (a busy machine moves them).

use std::path::Path;
use std::time::Duration;
use tspose_devices::geocom::{Client, ClientConfig, SessionError, TrackingConfig, TrackingSession};
use tspose_devices::hca::{HcaConfig, HcaDriver, OutputMode, Resolution};
use tspose_devices::{
    AxisMapping, LinkConfig, SerialTransport, TiltDriver, TransportError, monotonic_ns, wire_time_ns,
};
use tspose_sim::emulators::geocom::{GeocomOptions, POWER_ON_BEFORE_EPOCH_MS};
use tspose_sim::emulators::{Pacer, hca};
use tspose_sim::{Scene, SceneError};

#[derive(Debug, thiserror::Error)]
pub enum DeviceLinksError {
    #[error("scene: {0}")]
    Scene(#[from] SceneError),
    #[error("emulator: {0}")]
    Emulator(#[from] std::io::Error),
    #[error("link: {0}")]
    Transport(#[from] TransportError),
    #[error("session: {0}")]
    Session(#[from] SessionError),
}

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceLinksConfig {
    /// Polling time per GeoCOM link.
    pub geocom_s: f64,
    /// HCA automatic-output time.
    pub hca_s: f64,
    /// Pacer writes per baud.
    pub pacer_writes: usize,
}

impl DeviceLinksConfig {
    /// The full run (~25 s).
    pub fn full() -> Self {
        Self {
            geocom_s: 6.0,
            hca_s: 4.0,
            pacer_writes: 20,
        }
    }

    /// A short run (~8 s).
    pub fn quick() -> Self {
        Self {
            geocom_s: 2.0,
            hca_s: 1.5,
            pacer_writes: 5,
        }
    }
}

/// One GeoCOM link.
#[derive(Debug, Clone)]
pub struct GeocomRow {
    /// "pty 115200", "pty 19200", "tcp".
    pub link: String,
    pub instrument_hz: f64,
    pub observed_hz: f64,
    pub calls_per_measurement: f64,
    pub repeats: u64,
    /// Receive time − measurement time (the emulator's schedule), ms.
    pub age_median_ms: f64,
    pub age_p90_ms: f64,
    pub errors: u64,
}

/// The emulators' pacing of one write.
#[derive(Debug, Clone)]
pub struct PacerRow {
    pub baud: u32,
    pub bytes: usize,
    pub nominal_ms: f64,
    pub median_ms: f64,
    pub max_ms: f64,
}

#[derive(Debug, Clone)]
pub struct DeviceLinksResult {
    pub config: DeviceLinksConfig,
    pub geocom: Vec<GeocomRow>,
    pub hca_auto_hz: f64,
    pub hca_emulated_hz: f64,
    pub pacer: Vec<PacerRow>,
    pub load_1min: Option<f64>,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn scene(text: &str) -> Result<Scene, DeviceLinksError> {
    Ok(Scene::from_toml_str(text, "device_links", Path::new("."))?)
}

const STATION_HZ: f64 = 20.0;

fn geocom_row(
    name: &str,
    link: &LinkConfig,
    epoch_ns: u64,
    seconds: f64,
) -> Result<GeocomRow, DeviceLinksError> {
    let client = Client::new(
        link.open(Duration::from_secs(2))?,
        ClientConfig {
            crc: true,
            timeout: Duration::from_secs(1),
            reconnect_after_timeouts: 0,
        },
    );
    let mut s = TrackingSession::new(client, TrackingConfig::default());
    s.start()?;
    // Warm-up: the period estimate.
    let warm = monotonic_ns() + 500_000_000;
    while monotonic_ns() < warm {
        s.step()?;
    }
    let (calls0, repeats0) = (s.client().stats.calls, s.repeats);
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    let mut ages_ms = Vec::new();
    while monotonic_ns() < end {
        let Some(o) = s.step()? else { continue };
        let since_power_on = u64::try_from(o.device_time_ms)
            .unwrap_or(0)
            .saturating_sub(POWER_ON_BEFORE_EPOCH_MS);
        let measured_ns = epoch_ns + since_power_on * 1_000_000;
        ages_ms.push((o.receive_ns as f64 - measured_ns as f64) * 1e-6);
    }
    let elapsed_s = (monotonic_ns() - t0) as f64 * 1e-9;
    let n = ages_ms.len();
    Ok(GeocomRow {
        link: name.to_string(),
        instrument_hz: STATION_HZ,
        observed_hz: n as f64 / elapsed_s,
        calls_per_measurement: (s.client().stats.calls - calls0) as f64 / n.max(1) as f64,
        repeats: s.repeats - repeats0,
        age_median_ms: quantile(&mut ages_ms, 0.5),
        age_p90_ms: quantile(&mut ages_ms, 0.9),
        errors: s.errors(),
    })
}

fn hca_auto_hz(seconds: f64) -> Result<(f64, f64), DeviceLinksError> {
    let rate_hz = 100.0;
    let s = scene(&format!(
        "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[inclinometer]\nrate_hz = {rate_hz}\n"
    ))?;
    let res = Resolution::BCD4_DEG_0_0001;
    let options = hca::HcaOptions {
        baud: 115_200,
        address: 0,
        angle_bytes: res.bytes,
        decimals: res.decimals,
        to_device: Box::new(|eta, theta| (eta, theta)),
        auto_at_start: false,
    };
    let emu = hca::spawn_pty(s, monotonic_ns(), options)?;
    let config = HcaConfig {
        address: 0,
        resolution: res,
        mode: OutputMode::Auto,
        poll_rate_hz: 1.0,
        auto_code: 0x06,
        timeout: Duration::from_secs(1),
        mapping: AxisMapping::default(),
        range_deg: 15.0,
    };
    let mut d = HcaDriver::new(Box::new(SerialTransport::open(emu.path(), 115_200)?), config);
    d.start()?;
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    let mut n = 0u64;
    while monotonic_ns() < end {
        if d.next_reading()?.is_some() {
            n += 1;
        }
    }
    let hz = n as f64 / ((monotonic_ns() - t0) as f64 * 1e-9);
    drop(d);
    emu.stop();
    Ok((hz, rate_hz))
}

fn pacer_row(baud: u32, bytes: usize, writes: usize) -> PacerRow {
    let mut ms: Vec<f64> = (0..writes.max(1))
        .map(|_| {
            let mut p = Pacer::new(baud);
            let mut sink = Vec::with_capacity(bytes);
            let t0 = monotonic_ns();
            let _ = p.write(&mut sink, &vec![0u8; bytes]);
            (monotonic_ns() - t0) as f64 * 1e-6
        })
        .collect();
    PacerRow {
        baud,
        bytes,
        nominal_ms: wire_time_ns(bytes, baud) as f64 * 1e-6,
        median_ms: quantile(&mut ms, 0.5),
        max_ms: ms.iter().copied().fold(f64::NAN, f64::max),
    }
}

pub fn run(config: &DeviceLinksConfig) -> Result<DeviceLinksResult, DeviceLinksError> {
    let load_1min = crate::load_average_1min();
    let station = scene(&format!(
        "seed = 7\n[trajectory]\nkind = \"static\"\nposition_m = [20.0, 3.0, 1.0]\n[station]\nrate_hz = {STATION_HZ}\n"
    ))?;
    let mut geocom = Vec::new();
    for baud in [115_200, 19_200] {
        let epoch = monotonic_ns();
        let emu = tspose_sim::emulators::geocom::spawn_pty(station.clone(), epoch, GeocomOptions { baud })?;
        let link = LinkConfig::Serial {
            path: emu.path().to_string(),
            baud,
        };
        geocom.push(geocom_row(&format!("pty {baud}"), &link, epoch, config.geocom_s)?);
        emu.stop();
    }
    let epoch = monotonic_ns();
    let emu =
        tspose_sim::emulators::geocom::spawn_tcp(station, epoch, "127.0.0.1:0", GeocomOptions { baud: 0 })?;
    let link = LinkConfig::Tcp {
        addr: emu.path().to_string(),
    };
    geocom.push(geocom_row("tcp", &link, epoch, config.geocom_s)?);
    emu.stop();
    let (hca_auto_hz, hca_emulated_hz) = hca_auto_hz(config.hca_s)?;
    let pacer = [(9600, 48), (19_200, 70), (115_200, 70)]
        .into_iter()
        .map(|(baud, bytes)| pacer_row(baud, bytes, config.pacer_writes))
        .collect();
    Ok(DeviceLinksResult {
        config: *config,
        geocom,
        hca_auto_hz,
        hca_emulated_hz,
        pacer,
        load_1min,
    })
}

impl DeviceLinksResult {
    pub fn table(&self) -> String {
        let mut s = format!(
            "device links against the tspose-sim emulators (load average {})\n",
            crate::fmt_load(self.load_1min)
        );
        s += &format!(
            "GeoCOM TMC_GetFullMeas, CRC on, {:.0} s per link, instrument at {STATION_HZ} Hz\n",
            self.config.geocom_s
        );
        s += &format!(
            "{:<12} {:>9} {:>12} {:>8} {:>13} {:>10} {:>7}\n",
            "link", "rate Hz", "calls/meas", "repeats", "age median ms", "age p90 ms", "errors"
        );
        for r in &self.geocom {
            s += &format!(
                "{:<12} {:>9.2} {:>12.2} {:>8} {:>13.1} {:>10.1} {:>7}\n",
                r.link,
                r.observed_hz,
                r.calls_per_measurement,
                r.repeats,
                r.age_median_ms,
                r.age_p90_ms,
                r.errors
            );
        }
        s += &format!(
            "HCA automatic output, 115200 baud: {:.1} Hz of the emulator's {:.0} Hz\n",
            self.hca_auto_hz, self.hca_emulated_hz
        );
        s += &format!(
            "{:<8} {:>6} {:>11} {:>10} {:>8}\n",
            "pacer", "bytes", "nominal ms", "median ms", "max ms"
        );
        for p in &self.pacer {
            s += &format!(
                "{:<8} {:>6} {:>11.2} {:>10.2} {:>8.2}\n",
                p.baud, p.bytes, p.nominal_ms, p.median_ms, p.max_ms
            );
        }
        s
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "load_1min": self.load_1min,
            "geocom_s": self.config.geocom_s,
            "geocom": self.geocom.iter().map(|r| serde_json::json!({
                "link": r.link,
                "instrument_hz": r.instrument_hz,
                "observed_hz": r.observed_hz,
                "calls_per_measurement": r.calls_per_measurement,
                "repeats": r.repeats,
                "age_median_ms": r.age_median_ms,
                "age_p90_ms": r.age_p90_ms,
                "errors": r.errors,
            })).collect::<Vec<_>>(),
            "hca_auto_hz": self.hca_auto_hz,
            "hca_emulated_hz": self.hca_emulated_hz,
            "pacer": self.pacer.iter().map(|p| serde_json::json!({
                "baud": p.baud, "bytes": p.bytes, "nominal_ms": p.nominal_ms,
                "median_ms": p.median_ms, "max_ms": p.max_ms,
            })).collect::<Vec<_>>(),
        })
    }
}
