//! A tracking session: ATR and LOCK on, fine adjust and lock-in, tracking EDM mode,
//! continuous distance measurement, then TMC_GetFullMeas polled, paced by the instrument's
//! measurement period (see [`super::pacing`]): a request is sent shortly before the next
//! measurement is due, not again and again for the same one. Each observation carries the raw
//! time pair (DistTime of the instrument's clock, host receive time); mapping it onto the
//! host clock is the caller's job. Lock loss is detected (MOT_ReadLockStatus after an
//! angles-only or no-target result), reported on the observations, and re-lock is tried on a
//! [`RelockPolicy`].

use super::client::{CallError, Client};
use super::frame::{Reply, ReplyError};
use super::pacing::{Freshness, Pacer};
use super::rc::{RcClass, ReturnCode};
use super::{lock_status, measure_prg, rpc};
use std::time::Duration;
use tspose_time::monotonic_ns;

/// Longest pacing sleep of one [`TrackingSession::step`] (a caller's stop flag is checked
/// between steps).
pub use crate::MAX_STEP_WAIT;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelockPolicy {
    /// Time between AUT_LockIn attempts while the lock is lost.
    pub interval: Duration,
    /// Attempts before giving up (0: never give up).
    pub max_attempts: u32,
}

impl Default for RelockPolicy {
    fn default() -> Self {
        Self {
            interval: Duration::from_millis(200),
            max_attempts: 0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingConfig {
    /// WaitTime of TMC_GetFullMeas (ms).
    pub wait_ms: u32,
    /// `TMC_INCLINE_PRG`: 0 measure, 1 automatic, 2 model.
    pub incline_mode: u8,
    /// EDM mode set before the continuous measurement is started.
    pub edm_mode: u8,
    /// Run AUT_FineAdjust before AUT_LockIn (the manual requires a fine-adjusted target).
    pub fine_adjust: bool,
    /// Search window of AUT_FineAdjust (rad).
    pub search_hz_rad: f64,
    pub search_v_rad: f64,
    /// Timeout of the set-up and re-lock calls (they move the telescope).
    pub setup_timeout: Duration,
    pub relock: RelockPolicy,
    /// Slope distances beyond this are impossible for the instrument (see
    /// [`DEFAULT_MAX_DISTANCE_M`]): such a reply is rejected.
    pub max_distance_m: f64,
}

/// The prism range of the Leica TS30/TM30-class instruments this client drives (data sheet:
/// 3500 m to a GPR1 circular prism in average atmosphere); a distance beyond it is a corrupt
/// reply. Long-range modes reach farther: raise `max_distance_m` for them.
pub const DEFAULT_MAX_DISTANCE_M: f64 = 3500.0;

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            wait_ms: 0,
            incline_mode: 1,
            edm_mode: super::edm_mode::CONT_DYNAMIC,
            fine_adjust: true,
            search_hz_rad: 0.0175,
            search_v_rad: 0.0175,
            setup_timeout: Duration::from_secs(5),
            relock: RelockPolicy::default(),
            max_distance_m: DEFAULT_MAX_DISTANCE_M,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("link: {0}")]
    Link(CallError),
    #[error("set-up: RPC {rpc} failed: {detail}")]
    Setup { rpc: u16, detail: String },
}

/// The values of TMC_GetFullMeas (RPC 2167): Hz, V, AngleAccuracy, CrossIncline,
/// LengthIncline, AccuracyIncline, SlopeDistance, DistTime.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FullMeasurement {
    pub hz_rad: f64,
    pub v_rad: f64,
    pub angle_accuracy_rad: f64,
    pub cross_incline_rad: f64,
    pub length_incline_rad: f64,
    pub incline_accuracy_rad: f64,
    pub slope_distance_m: f64,
    pub dist_time_ms: i64,
}

/// A measured value outside what the instrument can report: line noise that got past the
/// framing (a changed digit), never a measurement.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ImpossibleValue {
    /// Hz is read on the horizontal circle: [0, 2π).
    #[error("Hz {0} rad outside [0, 2π)")]
    Hz(f64),
    /// V is read on the vertical circle: [0, 2π) (face I below π, face II above).
    #[error("V {0} rad outside [0, 2π)")]
    V(f64),
    #[error("slope distance {distance_m} m outside (0, {max_m}] m")]
    Distance { distance_m: f64, max_m: f64 },
}

impl FullMeasurement {
    pub const FIELDS: usize = 8;

    /// Checks the values an observation carries against their domains; `with_distance`:
    /// the distance too (not for angles-only results, whose distance is a placeholder).
    pub fn check(&self, with_distance: bool, max_distance_m: f64) -> Result<(), ImpossibleValue> {
        // A reply's 10 decimals round an angle just below 2π up to 6.2831853072 (> 2π).
        const ROUNDING_RAD: f64 = 1e-9;
        let circle = -ROUNDING_RAD..std::f64::consts::TAU + ROUNDING_RAD;
        if !circle.contains(&self.hz_rad) {
            return Err(ImpossibleValue::Hz(self.hz_rad));
        }
        if !circle.contains(&self.v_rad) {
            return Err(ImpossibleValue::V(self.v_rad));
        }
        let d = self.slope_distance_m;
        if with_distance && !(d > 0.0 && d <= max_distance_m) {
            return Err(ImpossibleValue::Distance {
                distance_m: d,
                max_m: max_distance_m,
            });
        }
        Ok(())
    }

    pub fn from_reply(r: &Reply) -> Result<Self, ReplyError> {
        r.expect_values(Self::FIELDS)?;
        let m = Self {
            hz_rad: r.f64_at(0)?,
            v_rad: r.f64_at(1)?,
            angle_accuracy_rad: r.f64_at(2)?,
            cross_incline_rad: r.f64_at(3)?,
            length_incline_rad: r.f64_at(4)?,
            incline_accuracy_rad: r.f64_at(5)?,
            slope_distance_m: r.f64_at(6)?,
            dist_time_ms: r.i64_at(7)?,
        };
        if m.dist_time_ms < 0 {
            return Err(ReplyError::Value {
                index: 7,
                text: m.dist_time_ms.to_string(),
                kind: "non-negative time",
            });
        }
        Ok(m)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationKind {
    Full,
    /// Values usable, the instrument warned (1283/1284).
    Warning,
    /// Angles only, no distance.
    AnglesOnly,
}

/// One new measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub hz_rad: f64,
    pub zenith_rad: f64,
    /// NaN when the instrument gave no distance.
    pub slope_distance_m: f64,
    /// DistTime: the measurement's time on the instrument's clock.
    pub device_time_ms: i64,
    /// Host CLOCK_MONOTONIC when the reply was complete in memory (after its wire time, not
    /// the request's send time).
    pub receive_ns: u64,
    pub return_code: ReturnCode,
    pub kind: ObservationKind,
    pub lock_lost: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionState {
    Idle,
    Tracking,
    Lost {
        attempts: u32,
        next_attempt_ns: u64,
    },
    /// The re-lock policy is exhausted; angles are still polled.
    GaveUp,
}

pub struct TrackingSession {
    client: Client,
    config: TrackingConfig,
    state: SessionState,
    pacer: Pacer,
    /// Lock losses detected (each one a device error).
    pub lock_losses: u64,
    pub relocks: u64,
    /// Error return codes of measurement calls.
    pub instrument_errors: u64,
    /// Replies that repeated an already delivered measurement.
    pub repeats: u64,
    /// Replies with an impossible value ([`ImpossibleValue`]), rejected.
    pub impossible_values: u64,
}

const MAX_SETUP_TRIES: u32 = 3;

impl TrackingSession {
    pub fn new(client: Client, config: TrackingConfig) -> Self {
        Self {
            client,
            config,
            state: SessionState::Idle,
            pacer: Pacer::default(),
            lock_losses: 0,
            relocks: 0,
            instrument_errors: 0,
            repeats: 0,
            impossible_values: 0,
        }
    }

    pub fn state(&self) -> SessionState {
        self.state
    }

    pub fn client(&self) -> &Client {
        &self.client
    }

    pub fn client_mut(&mut self) -> &mut Client {
        &mut self.client
    }

    /// The instrument's measurement period as estimated from DistTime, once known.
    pub fn period_ns(&self) -> Option<u64> {
        self.pacer.period_ns()
    }

    /// Device errors: the link's (corrupted stretches, timeouts, I/O) plus lock losses,
    /// instrument error codes and replies with impossible values.
    pub fn errors(&self) -> u64 {
        self.client.errors() + self.lock_losses + self.instrument_errors + self.impossible_values
    }

    /// A set-up call, retried on timeouts and corrupt replies.
    fn setup_call(&mut self, rpc: u16, params: &str) -> Result<ReturnCode, SessionError> {
        let mut last = String::new();
        for _ in 0..MAX_SETUP_TRIES {
            match self
                .client
                .call_with_timeout(rpc, params, self.config.setup_timeout)
            {
                Ok(r) => return Ok(ReturnCode::from_code(r.reply.rc)),
                Err(e @ (CallError::Io(_) | CallError::Transport(_))) => return Err(SessionError::Link(e)),
                Err(e) => last = e.to_string(),
            }
        }
        Err(SessionError::Setup { rpc, detail: last })
    }

    fn require_ok(&mut self, rpc: u16, params: &str) -> Result<(), SessionError> {
        match self.setup_call(rpc, params)? {
            ReturnCode::Ok => Ok(()),
            rc => Err(SessionError::Setup {
                rpc,
                detail: format!("return code {}", rc.code()),
            }),
        }
    }

    fn start_measuring(&mut self) -> Result<bool, SessionError> {
        let params = format!("{},{}", measure_prg::DEF_DIST, self.config.incline_mode);
        Ok(self.setup_call(rpc::TMC_DO_MEASURE, &params)? == ReturnCode::Ok)
    }

    /// Tries AUT_FineAdjust (if configured), AUT_LockIn and the continuous measurement.
    fn lock_in(&mut self) -> Result<bool, SessionError> {
        if self.config.fine_adjust {
            let params = format!("{},{},0", self.config.search_hz_rad, self.config.search_v_rad);
            let rc = self.setup_call(rpc::AUT_FINE_ADJUST, &params)?;
            if rc != ReturnCode::Ok {
                tracing::debug!(rc = rc.code(), "fine adjust failed");
                return Ok(false);
            }
        }
        let rc = self.setup_call(rpc::AUT_LOCK_IN, "")?;
        if rc != ReturnCode::Ok {
            tracing::debug!(rc = rc.code(), "lock-in failed");
            return Ok(false);
        }
        self.start_measuring()
    }

    /// The set-up sequence. A missing target is not an error here: the session starts in
    /// the lost state and the re-lock policy takes over.
    pub fn start(&mut self) -> Result<(), SessionError> {
        self.require_ok(rpc::COM_NULL_PROC, "")?;
        self.require_ok(rpc::AUS_SET_USER_ATR_STATE, "1")?;
        self.require_ok(rpc::AUS_SET_USER_LOCK_STATE, "1")?;
        let edm = self.config.edm_mode.to_string();
        self.require_ok(rpc::TMC_SET_EDM_MODE, &edm)?;
        if self.lock_in()? {
            self.state = SessionState::Tracking;
            tracing::info!("geocom: tracking on {}", self.client.describe());
        } else {
            self.state = SessionState::Lost {
                attempts: 1,
                next_attempt_ns: monotonic_ns() + self.config.relock.interval.as_nanos() as u64,
            };
            self.client.warn("no target at start; re-lock policy takes over");
        }
        Ok(())
    }

    fn lost(&mut self, rc: ReturnCode) {
        self.lock_losses += 1;
        self.state = SessionState::Lost {
            attempts: 0,
            next_attempt_ns: monotonic_ns(),
        };
        self.client
            .warn(format_args!("lock lost (return code {})", rc.code()));
    }

    /// Whether the instrument still holds its lock (MOT_ReadLockStatus).
    fn still_locked(&mut self) -> Result<bool, SessionError> {
        match self.client.call(rpc::MOT_READ_LOCK_STATUS, "") {
            Ok(r) if r.reply.rc == 0 => match r.reply.i64_at(0) {
                Ok(s) => Ok(s == lock_status::LOCKED_IN),
                Err(e) => {
                    self.client.warn(format_args!("lock status: {e}"));
                    Ok(false)
                }
            },
            Ok(_) => Ok(false),
            Err(e @ (CallError::Io(_) | CallError::Transport(_))) => Err(SessionError::Link(e)),
            Err(_) => Ok(true),
        }
    }

    fn relock_attempt(&mut self, attempts: u32) -> Result<(), SessionError> {
        let policy = self.config.relock;
        if self.lock_in()? {
            self.relocks += 1;
            self.state = SessionState::Tracking;
            tracing::info!(attempts, "geocom: re-locked");
        } else if policy.max_attempts > 0 && attempts >= policy.max_attempts {
            self.state = SessionState::GaveUp;
            self.client
                .warn(format_args!("re-lock given up after {attempts} attempts"));
        } else {
            self.state = SessionState::Lost {
                attempts,
                next_attempt_ns: monotonic_ns() + policy.interval.as_nanos() as u64,
            };
        }
        Ok(())
    }

    /// One step: a measurement poll when due (or a re-lock attempt when due), after a
    /// pacing sleep of at most [`MAX_STEP_WAIT`]. Returns a new observation, or `None`
    /// (not due yet, repeat, corrupt reply, timeout — counted — or a re-lock call).
    pub fn step(&mut self) -> Result<Option<Observation>, SessionError> {
        if let SessionState::Lost {
            attempts,
            next_attempt_ns,
        } = self.state
            && monotonic_ns() >= next_attempt_ns
        {
            self.relock_attempt(attempts + 1)?;
            return Ok(None);
        }
        if !crate::wait_due(self.pacer.next_request_at_ns()) {
            return Ok(None);
        }
        let params = format!("{},{}", self.config.wait_ms, self.config.incline_mode);
        let received = match self.client.call(rpc::TMC_GET_FULL_MEAS, &params) {
            Ok(r) => r,
            Err(e @ (CallError::Io(_) | CallError::Transport(_))) => return Err(SessionError::Link(e)),
            Err(_) => return Ok(None),
        };
        let rc = ReturnCode::from_code(received.reply.rc);
        let tracking = self.state == SessionState::Tracking;
        let kind = match rc.class() {
            RcClass::Ok => ObservationKind::Full,
            RcClass::Warning => ObservationKind::Warning,
            RcClass::AnglesOnly | RcClass::NoTarget | RcClass::NotLocked => {
                if tracking && !self.still_locked()? {
                    self.lost(rc);
                }
                ObservationKind::AnglesOnly
            }
            RcClass::Busy | RcClass::Timeout => {
                // Do not hammer a busy instrument.
                self.pacer.no_measurement(monotonic_ns());
                return Ok(None);
            }
            RcClass::Error => {
                self.pacer.no_measurement(monotonic_ns());
                self.instrument_errors += 1;
                self.client
                    .warn(format_args!("measurement return code {}", rc.code()));
                return Ok(None);
            }
        };
        if !tracking && kind != ObservationKind::AnglesOnly {
            // Distances are back without our re-lock (the instrument found the prism).
            self.relocks += 1;
            self.state = SessionState::Tracking;
            tracing::info!("geocom: lock regained");
        }
        let m = match FullMeasurement::from_reply(&received.reply) {
            Ok(m) => m,
            Err(_) if kind == ObservationKind::AnglesOnly && received.reply.values.is_empty() => {
                self.pacer.no_measurement(monotonic_ns());
                return Ok(None);
            }
            Err(e) => {
                self.client.framing.failure();
                self.client.warn(format_args!("measurement reply: {e}"));
                return Ok(None);
            }
        };
        if let Err(e) = m.check(kind != ObservationKind::AnglesOnly, self.config.max_distance_m) {
            self.impossible_values += 1;
            self.client.warn(format_args!("measurement rejected: {e}"));
            // Paced as no measurement: a value that stays impossible is not asked for at link rate.
            self.pacer.no_measurement(monotonic_ns());
            return Ok(None);
        }
        // Paced from the request's send time: its phase in the instrument's cycle does not
        // depend on the reply's length on the wire.
        if self.pacer.reply(m.dist_time_ms, received.sent_ns, monotonic_ns()) == Freshness::Repeat {
            self.repeats += 1;
            return Ok(None);
        }
        let lock_lost = self.state != SessionState::Tracking;
        Ok(Some(Observation {
            hz_rad: m.hz_rad,
            zenith_rad: m.v_rad,
            slope_distance_m: if kind == ObservationKind::AnglesOnly {
                f64::NAN
            } else {
                m.slope_distance_m
            },
            device_time_ms: m.dist_time_ms,
            receive_ns: received.receive_ns,
            return_code: rc,
            kind,
            lock_lost,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geocom::{ClientConfig, crc16_arc};
    use crate::transport::{Transport, TransportError};
    use std::collections::VecDeque;
    use std::io;
    use std::sync::{Arc, Mutex};

    /// An instrument in memory: answers every request at once (with the CRC field when the
    /// request had one); TMC_GetFullMeas with the next scripted values.
    #[derive(Default)]
    struct Script {
        measurements: VecDeque<(u32, String)>,
        measurement_calls: u64,
        out: Vec<u8>,
    }

    struct Scripted(Arc<Mutex<Script>>);

    impl Transport for Scripted {
        fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
            let line = String::from_utf8_lossy(bytes);
            let header = line.split(':').next().unwrap_or("");
            let f: Vec<&str> = header.split(',').collect();
            let (rpc, trid, crc) = (f[1], f[2], f.len() > 3);
            let mut s = self.0.lock().unwrap();
            let body = match rpc {
                "2167" => {
                    s.measurement_calls += 1;
                    let (rc, values) = s.measurements.pop_front().unwrap_or((0, String::new()));
                    format!("{rc},{values}")
                }
                "6021" => "0,1".to_string(),
                _ => "0".to_string(),
            };
            let reply = if crc {
                let c = crc16_arc(format!("%R1P,0,{trid}:{body}").as_bytes());
                format!("%R1P,0,{trid},{c}:{body}\r\n")
            } else {
                format!("%R1P,0,{trid}:{body}\r\n")
            };
            s.out.extend_from_slice(reply.as_bytes());
            Ok(())
        }
        fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
            let mut s = self.0.lock().unwrap();
            if s.out.is_empty() {
                drop(s);
                std::thread::sleep(timeout.min(Duration::from_millis(1)));
                return Ok(0);
            }
            let n = buf.len().min(s.out.len());
            buf[..n].copy_from_slice(&s.out[..n]);
            s.out.drain(..n);
            Ok(n)
        }
        fn reopen(&mut self) -> Result<(), TransportError> {
            Ok(())
        }
        fn describe(&self) -> String {
            "scripted".into()
        }
        fn wire_time_ns(&self, _n: usize) -> u64 {
            0
        }
    }

    fn values(hz: &str, v: &str, d: &str, dist_time_ms: u64) -> String {
        format!("{hz},{v},0.0000048481,0.0,0.0,0.0000048481,{d},{dist_time_ms}")
    }

    #[test]
    fn geocom_impossible_values_are_rejected_and_counted() {
        let script = Arc::new(Mutex::new(Script::default()));
        // (return code, Hz, V, distance, published?)
        let cases = [
            (0, "0.5", "1.5", "20.00000", true),
            (0, "6.2831853072", "1.5", "20.00000", true), // Hz just below 2π, rounded up
            (0, "6.2831853172", "1.5", "20.00000", false), // a digit off
            (0, "-0.5", "1.5", "20.00000", false),
            (0, "0.5", "7.5", "20.00000", false),
            (0, "0.5", "4.5", "20.00000", true), // face II
            (0, "0.5", "1.5", "0.00000", false),
            (0, "0.5", "1.5", "-20.00000", false),
            (0, "0.5", "1.5", "3500.00001", false),
            (0, "0.5", "1.5", "3500.00000", true),
            // Angles only: the distance field is a placeholder, not checked.
            (1285, "0.5", "1.5", "0.00000", true),
            (1285, "0.5", "9.5", "0.00000", false),
        ];
        {
            let mut s = script.lock().unwrap();
            for (k, (rc, hz, v, d, _)) in cases.iter().enumerate() {
                s.measurements
                    .push_back((*rc, values(hz, v, d, 1_000 + 50 * k as u64)));
            }
        }
        let client = Client::new(Box::new(Scripted(script.clone())), ClientConfig::default());
        let mut session = TrackingSession::new(client, TrackingConfig::default());
        session.start().unwrap();
        assert_eq!(session.state(), SessionState::Tracking);
        let deadline = monotonic_ns() + 20_000_000_000;
        for (k, (rc, hz, v, d, published)) in cases.iter().enumerate() {
            let before = session.impossible_values;
            let got = loop {
                let calls = script.lock().unwrap().measurement_calls;
                let r = session.step().unwrap();
                if script.lock().unwrap().measurement_calls > calls {
                    break r;
                }
                assert!(monotonic_ns() < deadline, "case {k}: no request");
            };
            let case = format!("case {k}: rc {rc} Hz {hz} V {v} d {d}: {got:?}");
            assert_eq!(got.is_some(), *published, "{case}");
            assert_eq!(
                session.impossible_values - before,
                u64::from(!published),
                "{case}"
            );
        }
        assert_eq!(session.impossible_values, 7);
        assert_eq!(session.errors(), 7, "each one a device error");
    }

    #[test]
    fn value_domains() {
        let m = FullMeasurement {
            hz_rad: 0.0,
            v_rad: 0.0,
            angle_accuracy_rad: 0.0,
            cross_incline_rad: 0.0,
            length_incline_rad: 0.0,
            incline_accuracy_rad: 0.0,
            slope_distance_m: 1.0,
            dist_time_ms: 0,
        };
        assert_eq!(m.check(true, 3500.0), Ok(()));
        let with = |f: &dyn Fn(&mut FullMeasurement)| {
            let mut x = m;
            f(&mut x);
            x.check(true, 3500.0)
        };
        // A reply's last decimal rounds onto 2π: accepted; beyond that rounding: refused.
        assert_eq!(with(&|x| x.hz_rad = std::f64::consts::TAU), Ok(()));
        assert_eq!(with(&|x| x.hz_rad = -5e-11), Ok(()));
        assert_eq!(
            with(&|x| x.hz_rad = std::f64::consts::TAU + 2e-9),
            Err(ImpossibleValue::Hz(std::f64::consts::TAU + 2e-9))
        );
        assert!(matches!(with(&|x| x.v_rad = -2e-9), Err(ImpossibleValue::V(_))));
        assert!(matches!(
            with(&|x| x.slope_distance_m = 0.0),
            Err(ImpossibleValue::Distance { .. })
        ));
        assert!(matches!(
            with(&|x| x.slope_distance_m = 3500.5),
            Err(ImpossibleValue::Distance { .. })
        ));
        let mut no_distance = m;
        no_distance.slope_distance_m = 0.0;
        assert_eq!(no_distance.check(false, 3500.0), Ok(()));
    }
}
