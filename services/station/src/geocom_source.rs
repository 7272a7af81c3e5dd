//! `source = "geocom"`: a Leica instrument in tracking mode over a serial port or TCP. The
//! source runtime's device thread opens the link and runs the tracking session through
//! [`GeocomConnect`]. Observations carry the instrument's DistTime as `device_time_ns` and
//! the reply's arrival as `receive_time_ns`; the service's `clock` table maps the pair to host
//! time, once (`device_clock = true`, `min_delay_ms` ≈ processing + the reply on the wire).

use serde::{Deserialize, Serialize};
use std::time::Duration;
use tspose_devices::LinkConfig;
use tspose_devices::geocom::{
    Client, ClientConfig, DEFAULT_MAX_DISTANCE_M, Observation, ObservationKind, RelockPolicy, TrackingConfig,
    TrackingSession,
};
use tspose_ipc_types::{StationObservation, stage, station_flags};
use tspose_node::source::{Connect, DeviceError, DeviceSession};

/// The `[config.geocom]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeocomSourceConfig {
    /// Serial device (e.g. `/dev/ttyUSB0`).
    pub port: Option<String>,
    /// `host:port` of a TCP link.
    pub tcp: Option<String>,
    /// Serial rate (the instrument's default is 19200; up to 115200).
    pub baud: u32,
    /// Add the CRC-16 field to requests and require it in replies (on by default: without it
    /// a digit changed by line noise passes; off only for an instrument without CRC support).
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
    /// Observations the ring holds between the reader thread and the loop.
    pub ring_capacity: usize,
    /// The instrument's range (m): a longer (or non-positive) slope distance is rejected as a
    /// corrupt reply. Default: the TS30/TM30 prism range, [`DEFAULT_MAX_DISTANCE_M`].
    pub max_distance_m: f64,
}

impl Default for GeocomSourceConfig {
    fn default() -> Self {
        Self {
            port: None,
            tcp: None,
            baud: 19200,
            crc: ClientConfig::default().crc,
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
            ring_capacity: 256,
            max_distance_m: DEFAULT_MAX_DISTANCE_M,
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
        if self.port.is_none() == self.tcp.is_none() {
            return Err("geocom: give exactly one of `port` or `tcp`".into());
        }
        if self.timeout_ms == 0 || self.setup_timeout_ms == 0 || self.ring_capacity == 0 {
            return Err("geocom: timeouts and ring_capacity must be positive".into());
        }
        if !(self.max_distance_m > 0.0 && self.max_distance_m.is_finite()) {
            return Err(format!(
                "geocom.max_distance_m must be positive, not {}",
                self.max_distance_m
            ));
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
            max_distance_m: self.max_distance_m,
            ..TrackingConfig::default()
        }
    }

    pub fn link(&self) -> LinkConfig {
        match (&self.port, &self.tcp) {
            (Some(path), _) => LinkConfig::Serial {
                path: path.clone(),
                baud: self.baud,
            },
            (None, addr) => LinkConfig::Tcp {
                addr: addr.clone().unwrap_or_default(),
            },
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
    let mut msg = StationObservation {
        sequence: 0,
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

/// Opens the link and starts a tracking session (the device thread's [`Connect`]).
pub struct GeocomConnect {
    config: GeocomSourceConfig,
    link: LinkConfig,
}

impl GeocomConnect {
    pub fn new(config: GeocomSourceConfig) -> Self {
        Self {
            link: config.link(),
            config,
        }
    }
}

impl Connect<StationObservation> for GeocomConnect {
    fn connect(&mut self) -> Result<Box<dyn DeviceSession<StationObservation>>, DeviceError> {
        let transport = self
            .link
            .open(Duration::from_millis(self.config.connect_timeout_ms))
            .map_err(|e| DeviceError::new("cannot open the link", e))?;
        let client = Client::new(transport, self.config.client());
        let mut session = TrackingSession::new(client, self.config.tracking());
        if let Err(e) = session.start() {
            return Err(DeviceError::new("set-up failed", e).with_errors(session.errors()));
        }
        Ok(Box::new(GeocomSession(session)))
    }
}

struct GeocomSession(TrackingSession);

impl DeviceSession<StationObservation> for GeocomSession {
    fn next_sample(&mut self) -> Result<Option<StationObservation>, DeviceError> {
        match self.0.step() {
            Ok(o) => Ok(o.as_ref().map(to_message)),
            Err(e) => Err(DeviceError::new("session ended", e)),
        }
    }

    fn errors(&self) -> u64 {
        self.0.errors()
    }

    fn end(&mut self) {
        let s = &self.0;
        let c = s.client().stats;
        tracing::info!(
            errors = s.errors(),
            lock_losses = s.lock_losses,
            relocks = s.relocks,
            repeats = s.repeats,
            impossible_values = s.impossible_values,
            calls = c.calls,
            timeouts = c.timeouts,
            stale_replies = c.stale_replies,
            reconnects = c.reconnects,
            "geocom session ended"
        );
    }
}
