//! The binary protocol of the `0x68` family of industrial two-axis inclinometers (Rion
//! HCA726S-class, ±15° and wider): frame `0x68 len addr cmd data… cs` where `len` counts the
//! bytes from itself to the checksum and `cs` is the low byte of the sum from `len` to the
//! last data byte. Command 0x04 reads the angles (reply 0x84); 0x0C sets the output mode
//! (reply 0x8C: 0x00 success, the family's reply convention; the command number and its
//! rate codes vary by model: check its manual). Angles are packed BCD: the high nibble of the first byte is
//! the sign (1 = negative), then the digits; 4-byte models give ±XXX.XXXX°, 3-byte models
//! ±XXX.XX° or ±XX.XXX° depending on the model: the resolution is part of the config.

use crate::mapping::AxisMapping;
use crate::ratelog::RateLimitedLog;
use crate::sync::SyncCounter;
use crate::tilt::{TiltDriver, TiltReading};
use crate::transport::{Transport, TransportError};
use serde::{Deserialize, Serialize};
use std::time::Duration;
use tspose_time::monotonic_ns;

pub const SYNC: u8 = 0x68;
/// Data bytes of the longest frame accepted.
pub const MAX_DATA: usize = 24;
const MIN_LEN: u8 = 4;
/// Bytes of the longest frame.
const MAX_FRAME_BYTES: usize = MAX_DATA + 5;
/// A drain drops at most a few stale frames; more means the line streams on its own.
const MAX_STALE_BYTES: usize = 4 * MAX_FRAME_BYTES;

pub mod cmd {
    pub const READ_ANGLES: u8 = 0x04;
    pub const READ_ANGLES_REPLY: u8 = 0x84;
    pub const SET_OUTPUT_MODE: u8 = 0x0C;
    pub const SET_OUTPUT_MODE_REPLY: u8 = 0x8C;
}

/// Output mode byte of command 0x0C: answer (polled) mode; other codes select an
/// automatic output rate (see the model's manual).
pub const MODE_ANSWER: u8 = 0x00;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HcaError {
    #[error("sign nibble {0:#x} is neither 0 nor 1")]
    Sign(u8),
    #[error("nibble {0:#x} is not a decimal digit")]
    Digit(u8),
    #[error("{0} bytes do not hold an angle of this resolution")]
    Length(usize),
    #[error("{value}° does not fit the BCD format")]
    Range { value: String },
    #[error("unexpected command {0:#04x}")]
    Command(u8),
    #[error("frame from address {got:#04x}, expected {expected:#04x}")]
    Address { got: u8, expected: u8 },
    #[error("the sensor refused the output mode (status {0:#04x})")]
    Refused(u8),
}

/// The angle format of a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resolution {
    pub bytes: usize,
    pub decimals: u32,
}

impl Resolution {
    /// ±XXX.XXXX° in 4 bytes (HCA726S high-resolution).
    pub const BCD4_DEG_0_0001: Self = Self {
        bytes: 4,
        decimals: 4,
    };
    /// ±XX.XXX° in 3 bytes.
    pub const BCD3_DEG_0_001: Self = Self {
        bytes: 3,
        decimals: 3,
    };
    /// ±XXX.XX° in 3 bytes.
    pub const BCD3_DEG_0_01: Self = Self {
        bytes: 3,
        decimals: 2,
    };

    /// The format of a configured resolution (0.0001, 0.001 or 0.01 degrees).
    pub fn from_deg(resolution_deg: f64) -> Result<Self, String> {
        [Self::BCD4_DEG_0_0001, Self::BCD3_DEG_0_001, Self::BCD3_DEG_0_01]
            .into_iter()
            .find(|r| (r.deg() - resolution_deg).abs() < 1e-12)
            .ok_or_else(|| format!("resolution_deg must be 0.0001, 0.001 or 0.01, not {resolution_deg}"))
    }

    pub fn deg(self) -> f64 {
        10f64.powi(-(self.decimals as i32))
    }

    fn digits(self) -> u32 {
        self.bytes as u32 * 2 - 1
    }

    /// The largest magnitude the format holds.
    pub fn max_deg(self) -> f64 {
        (10f64.powi(self.digits() as i32) - 1.0) * self.deg()
    }
}

/// Decodes one packed-BCD angle (degrees).
pub fn decode_bcd(bytes: &[u8], res: Resolution) -> Result<f64, HcaError> {
    if bytes.len() != res.bytes {
        return Err(HcaError::Length(bytes.len()));
    }
    let mut value: u64 = 0;
    let mut sign = 1.0;
    for (i, &b) in bytes.iter().enumerate() {
        let (hi, lo) = (b >> 4, b & 0x0F);
        if i == 0 {
            sign = match hi {
                0 => 1.0,
                1 => -1.0,
                s => return Err(HcaError::Sign(s)),
            };
        } else {
            if hi > 9 {
                return Err(HcaError::Digit(hi));
            }
            value = value * 10 + u64::from(hi);
        }
        if lo > 9 {
            return Err(HcaError::Digit(lo));
        }
        value = value * 10 + u64::from(lo);
    }
    Ok(sign * value as f64 * res.deg())
}

/// Encodes an angle (degrees), rounded to the resolution.
pub fn encode_bcd(value_deg: f64, res: Resolution) -> Result<Vec<u8>, HcaError> {
    let scaled = (value_deg.abs() / res.deg()).round();
    if !scaled.is_finite() || scaled > 10f64.powi(res.digits() as i32) - 1.0 {
        return Err(HcaError::Range {
            value: format!("{value_deg}"),
        });
    }
    let mut digits = scaled as u64;
    let mut out = vec![0u8; res.bytes];
    for (i, byte) in out.iter_mut().enumerate().rev() {
        let lo = (digits % 10) as u8;
        digits /= 10;
        let hi = if i == 0 {
            u8::from(value_deg < 0.0 && scaled > 0.0)
        } else {
            let h = (digits % 10) as u8;
            digits /= 10;
            h
        };
        *byte = (hi << 4) | lo;
    }
    Ok(out)
}

/// Low byte of the sum.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |s, &b| s.wrapping_add(b))
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub addr: u8,
    pub cmd: u8,
    pub data: Vec<u8>,
}

pub fn encode_frame(addr: u8, command: u8, data: &[u8]) -> Vec<u8> {
    let data = data.get(..data.len().min(MAX_DATA)).unwrap_or(&[]);
    let mut f = Vec::with_capacity(data.len() + 5);
    f.push(SYNC);
    f.push(MIN_LEN + data.len() as u8);
    f.push(addr);
    f.push(command);
    f.extend_from_slice(data);
    let cs = checksum(f.get(1..).unwrap_or(&[]));
    f.push(cs);
    f
}

/// The angles of a 0x84 reply (degrees): X, Y and an optional third group (temperature or a
/// third axis, depending on the model; not interpreted).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Angles {
    pub x_deg: f64,
    pub y_deg: f64,
    pub extra: Option<f64>,
}

pub fn parse_angles(frame: &Frame, res: Resolution) -> Result<Angles, HcaError> {
    if frame.cmd != cmd::READ_ANGLES_REPLY {
        return Err(HcaError::Command(frame.cmd));
    }
    let n = res.bytes;
    let d = &frame.data;
    let (x, y, extra) = match d.len() {
        l if l == 2 * n => (&d[..n], &d[n..], None),
        l if l == 2 * n + 3 => (&d[..n], &d[n..2 * n], Some(&d[2 * n..])),
        l if l == 3 * n => (&d[..n], &d[n..2 * n], Some(&d[2 * n..])),
        l => return Err(HcaError::Length(l)),
    };
    let extra = match extra {
        Some(e) => decode_bcd(
            e,
            Resolution {
                bytes: e.len(),
                decimals: 2,
            },
        )
        .ok(),
        None => None,
    };
    Ok(Angles {
        x_deg: decode_bcd(x, res)?,
        y_deg: decode_bcd(y, res)?,
        extra,
    })
}

/// Resynchronising framer: garbage before a sync byte, impossible lengths and bad
/// checksums are skipped (one error per corrupted stretch, see [`SyncCounter`]).
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    pub sync: SyncCounter,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFault {
    Garbage(usize),
    Length(u8),
    Checksum,
}

impl Framer {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// The next frame, a fault (already counted), or `None` when more bytes are needed.
    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameFault>> {
        let start = match self.buf.iter().position(|&b| b == SYNC) {
            Some(0) => 0,
            Some(i) => {
                self.buf.drain(..i);
                self.sync.failure();
                return Some(Err(FrameFault::Garbage(i)));
            }
            None if self.buf.is_empty() => return None,
            None => {
                let n = self.buf.len();
                self.buf.clear();
                self.sync.failure();
                return Some(Err(FrameFault::Garbage(n)));
            }
        };
        let len = *self.buf.get(start + 1)?;
        if !(MIN_LEN..=MIN_LEN + MAX_DATA as u8).contains(&len) {
            self.buf.drain(..1);
            self.sync.failure();
            return Some(Err(FrameFault::Length(len)));
        }
        let total = usize::from(len) + 1;
        let frame = self.buf.get(..total)?;
        let body = frame.get(1..usize::from(len)).unwrap_or(&[]);
        let cs = frame.get(usize::from(len)).copied().unwrap_or(0);
        if checksum(body) != cs {
            self.buf.drain(..1);
            self.sync.failure();
            return Some(Err(FrameFault::Checksum));
        }
        let f = Frame {
            addr: frame.get(2).copied().unwrap_or(0),
            cmd: frame.get(3).copied().unwrap_or(0),
            data: frame.get(4..usize::from(len)).unwrap_or(&[]).to_vec(),
        };
        self.buf.drain(..total);
        self.sync.good();
        Some(Ok(f))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputMode {
    /// The host asks (command 0x04) at `poll_rate_hz`.
    Polled,
    /// The sensor sends on its own (set with command 0x0C and `auto_code`).
    Auto,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HcaConfig {
    pub address: u8,
    pub resolution: Resolution,
    pub mode: OutputMode,
    pub poll_rate_hz: f64,
    /// Byte sent with command 0x0C for automatic output.
    pub auto_code: u8,
    pub timeout: Duration,
    pub mapping: AxisMapping,
    /// Readings with |η| or |θ| beyond this are flagged out of range.
    pub range_deg: f64,
}

enum ReadOutcome {
    Frame(Frame, u64),
    Timeout,
    /// A framing failure and nothing valid after it.
    Corrupt,
}

/// A driver for one sensor on one link (polled or automatic output).
pub struct HcaDriver {
    transport: Box<dyn Transport>,
    config: HcaConfig,
    pub framer: Framer,
    /// Timeouts and frames that decode badly (counted apart from the framer's stretches).
    pub timeouts: u64,
    pub bad_frames: u64,
    pub io_errors: u64,
    /// Drains that gave up: the line never went quiet (each one ends the session).
    pub never_quiet: u64,
    log: RateLimitedLog,
    next_poll_ns: u64,
    buf: Vec<u8>,
}

impl HcaDriver {
    pub fn new(transport: Box<dyn Transport>, config: HcaConfig) -> Self {
        Self {
            transport,
            config,
            framer: Framer::default(),
            timeouts: 0,
            bad_frames: 0,
            io_errors: 0,
            never_quiet: 0,
            log: RateLimitedLog::per_second("inclinometer"),
            next_poll_ns: 0,
            buf: vec![0; 1024],
        }
    }

    pub fn config(&self) -> &HcaConfig {
        &self.config
    }

    pub fn describe(&self) -> String {
        self.transport.describe()
    }

    /// Warnings actually written (the log is rate-limited).
    pub fn warnings_emitted(&self) -> u64 {
        self.log.emitted
    }

    fn warn(&mut self, message: impl std::fmt::Display) {
        self.log.warn(monotonic_ns(), message);
    }

    fn write(&mut self, frame: &[u8]) -> Result<(), TransportError> {
        self.transport.write_all(frame).map_err(|source| {
            self.io_errors += 1;
            TransportError::Io {
                what: "write".into(),
                source,
            }
        })
    }

    /// Reads until a frame is complete or `deadline_ns`. After a framing failure (already
    /// counted) the wait is cut short: in polled mode that failure most likely was the reply.
    fn read_frame(&mut self, deadline_ns: u64) -> Result<ReadOutcome, TransportError> {
        let grace = self.transport.wire_time_ns(MAX_FRAME_BYTES) + 2_000_000;
        let mut deadline = deadline_ns;
        let mut corrupt = false;
        loop {
            loop {
                let before = self.framer.sync.errors;
                match self.framer.next_frame() {
                    None => break,
                    Some(Ok(f)) => return Ok(ReadOutcome::Frame(f, monotonic_ns())),
                    Some(Err(fault)) => {
                        if self.framer.sync.errors > before {
                            self.warn(format_args!("framing: {fault:?}"));
                        }
                        corrupt = true;
                        deadline = deadline.min(monotonic_ns() + grace);
                    }
                }
            }
            let now = monotonic_ns();
            if now >= deadline {
                return Ok(if corrupt {
                    ReadOutcome::Corrupt
                } else {
                    ReadOutcome::Timeout
                });
            }
            let wait = Duration::from_nanos((deadline - now).min(50_000_000));
            match self.transport.read(&mut self.buf, wait) {
                Ok(0) => {}
                Ok(n) => {
                    let chunk = self.buf.get(..n).unwrap_or(&[]);
                    self.framer.push(chunk);
                }
                Err(source) => {
                    self.io_errors += 1;
                    self.warn(format_args!("read: {source}"));
                    let _ = self.transport.reopen();
                    return Err(TransportError::Io {
                        what: "read".into(),
                        source,
                    });
                }
            }
        }
    }

    /// No complete frame in time: one error (a partial frame left behind was that reply).
    fn timed_out(&mut self) -> Result<Option<TiltReading>, TransportError> {
        self.timeouts += 1;
        let partial = self.framer.pending();
        self.framer.clear();
        self.framer.sync.reset();
        if self.config.mode == OutputMode::Polled {
            // A late reply may still come: wait for the line to be quiet, or it would be
            // taken for the answer to the next request.
            let quiet = self.config.timeout;
            let drained =
                crate::transport::wait_quiet(self.transport.as_mut(), &mut self.buf, quiet, MAX_STALE_BYTES);
            self.drained(drained)?;
        }
        let timeout = self.config.timeout;
        self.warn(format_args!(
            "no complete frame within {timeout:?} ({partial} bytes pending)"
        ));
        Ok(None)
    }

    /// Drops a stale reply (or its tail) still arriving on the link.
    fn discard_input(&mut self) -> Result<(), TransportError> {
        let quiet =
            Duration::from_nanos(self.transport.wire_time_ns(MAX_FRAME_BYTES)) + Duration::from_millis(2);
        let drained =
            crate::transport::discard_stale(self.transport.as_mut(), &mut self.buf, quiet, MAX_STALE_BYTES);
        self.drained(drained)?;
        self.framer.clear();
        Ok(())
    }

    /// Counts a failed drain (a line that never went quiet, or an I/O error).
    fn drained(&mut self, result: Result<usize, TransportError>) -> Result<(), TransportError> {
        crate::transport::count_drain_fault(result, &mut self.never_quiet, &mut self.io_errors)
            .map(drop)
            .inspect_err(|e| self.warn(e))
    }

    /// Switches the output mode (command 0x0C) and waits for the sensor's acknowledgement;
    /// frames that arrive meanwhile are read (and their faults counted) but not returned.
    pub fn set_output_mode(&mut self, code: u8) -> Result<(), TransportError> {
        let (good_before, failures_before) = (self.framer.sync.good, self.framer.sync.failures);
        for _ in 0..3 {
            let f = encode_frame(self.config.address, cmd::SET_OUTPUT_MODE, &[code]);
            self.write(&f)?;
            let deadline =
                monotonic_ns() + self.transport.wire_time_ns(f.len()) + self.config.timeout.as_nanos() as u64;
            while monotonic_ns() < deadline {
                let ReadOutcome::Frame(frame, _) = self.read_frame(deadline)? else {
                    continue;
                };
                if frame.cmd == cmd::SET_OUTPUT_MODE_REPLY {
                    return match frame.data.first() {
                        Some(0) => Ok(()),
                        s => Err(TransportError::Config(
                            HcaError::Refused(s.copied().unwrap_or(0xFF)).to_string(),
                        )),
                    };
                }
            }
        }
        let other_frames = self.framer.sync.good - good_before;
        let faults = self.framer.sync.failures - failures_before;
        // The cause first: a health message keeps the first 96 bytes.
        Err(TransportError::Config(format!(
            "no reply to the output-mode command ({other_frames} other frames, {faults} framing faults{}) on {}",
            if other_frames + faults > 0 {
                ": another device or address?"
            } else {
                ""
            },
            self.transport.describe(),
        )))
    }
}

impl TiltDriver for HcaDriver {
    /// Puts the sensor in the configured output mode (command 0x0C); polled mode sends
    /// the answer-mode code.
    fn start(&mut self) -> Result<(), TransportError> {
        let code = match self.config.mode {
            OutputMode::Polled => MODE_ANSWER,
            OutputMode::Auto => self.config.auto_code,
        };
        self.set_output_mode(code)
    }

    /// In polled mode sends the request when due (`Ok(None)` after a wait of at most
    /// [`crate::MAX_STEP_WAIT`] when it is not), then waits for the frame.
    fn next_reading(&mut self) -> Result<Option<TiltReading>, TransportError> {
        let timeout_ns = self.config.timeout.as_nanos() as u64;
        let deadline = if self.config.mode == OutputMode::Polled {
            if !crate::wait_due(self.next_poll_ns) {
                return Ok(None);
            }
            let period = (1e9 / self.config.poll_rate_hz.max(0.001)) as u64;
            let now = monotonic_ns();
            self.next_poll_ns = (self.next_poll_ns + period).max(now);
            // Without transaction ids, anything already here is stale (a late reply).
            self.discard_input()?;
            let f = encode_frame(self.config.address, cmd::READ_ANGLES, &[]);
            self.write(&f)?;
            monotonic_ns() + self.transport.wire_time_ns(f.len()) + timeout_ns
        } else {
            monotonic_ns() + timeout_ns
        };
        let (frame, receive_ns) = match self.read_frame(deadline)? {
            ReadOutcome::Frame(f, t) => (f, t),
            ReadOutcome::Corrupt => {
                // Counted by the framer; in polled mode the rest of the buffer is that reply's.
                if self.config.mode == OutputMode::Polled {
                    self.framer.clear();
                }
                return Ok(None);
            }
            ReadOutcome::Timeout => return self.timed_out(),
        };
        if frame.addr != self.config.address {
            self.bad_frames += 1;
            let e = HcaError::Address {
                got: frame.addr,
                expected: self.config.address,
            };
            self.warn(e);
            return Ok(None);
        }
        let angles = match parse_angles(&frame, self.config.resolution) {
            Ok(a) => a,
            Err(e) => {
                self.bad_frames += 1;
                self.warn(format_args!("reply: {e}"));
                return Ok(None);
            }
        };
        let mut r = TiltReading::mapped(
            &self.config.mapping,
            angles.x_deg.to_radians(),
            angles.y_deg.to_radians(),
            receive_ns,
        );
        let range = self.config.range_deg.to_radians();
        r.out_of_range = r.eta_rad.abs() > range || r.theta_rad.abs() > range;
        Ok(Some(r))
    }

    fn errors(&self) -> u64 {
        self.framer.sync.errors + self.timeouts + self.bad_frames + self.io_errors + self.never_quiet
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_seen_on_real_sensors() {
        // Read command and a 3-byte reply logged from a Rion sensor.
        assert_eq!(
            encode_frame(0, cmd::READ_ANGLES, &[]),
            [0x68, 0x04, 0x00, 0x04, 0x08]
        );
        let reply = [
            0x68, 0x0D, 0x00, 0x84, 0x10, 0x02, 0x87, 0x10, 0x00, 0x85, 0x01, 0x59, 0x22, 0x3B,
        ];
        let mut f = Framer::default();
        f.push(&reply);
        let frame = f.next_frame().unwrap().unwrap();
        let a = parse_angles(&frame, Resolution::BCD3_DEG_0_01).unwrap();
        assert!((a.x_deg + 2.87).abs() < 1e-12 && (a.y_deg + 0.85).abs() < 1e-12);
        assert!((a.extra.unwrap() - 159.22).abs() < 1e-9);
        // 4-byte format: 10 26 87 60 is −26.8760°.
        assert!(
            (decode_bcd(&[0x10, 0x26, 0x87, 0x60], Resolution::BCD4_DEG_0_0001).unwrap() + 26.876).abs()
                < 1e-12
        );
    }

    #[test]
    fn bcd_round_trip_and_errors() {
        for res in [
            Resolution::BCD4_DEG_0_0001,
            Resolution::BCD3_DEG_0_001,
            Resolution::BCD3_DEG_0_01,
        ] {
            for v in [0.0, 1.0, -1.0, 14.9999, -15.0, 0.01, -0.01] {
                let b = encode_bcd(v, res).unwrap();
                let d = decode_bcd(&b, res).unwrap();
                assert!((d - v).abs() <= res.deg() / 2.0 + 1e-12, "{v} {d} {res:?}");
            }
        }
        assert_eq!(encode_bcd(-0.0, Resolution::BCD3_DEG_0_01).unwrap(), [0, 0, 0]);
        assert!(encode_bcd(100.0, Resolution::BCD3_DEG_0_001).is_err());
        assert!(encode_bcd(f64::NAN, Resolution::BCD3_DEG_0_001).is_err());
        assert_eq!(
            decode_bcd(&[0x20, 0, 0], Resolution::BCD3_DEG_0_01),
            Err(HcaError::Sign(2))
        );
        assert_eq!(
            decode_bcd(&[0x0A, 0, 0], Resolution::BCD3_DEG_0_01),
            Err(HcaError::Digit(10))
        );
        assert_eq!(
            decode_bcd(&[0, 0], Resolution::BCD3_DEG_0_01),
            Err(HcaError::Length(2))
        );
        assert!(Resolution::from_deg(0.0001).is_ok() && Resolution::from_deg(0.5).is_err());
        assert!((Resolution::BCD3_DEG_0_001.max_deg() - 99.999).abs() < 1e-9);
    }

    #[test]
    fn framer_resyncs_after_garbage_length_and_checksum() {
        let good = encode_frame(0, cmd::READ_ANGLES_REPLY, &[0, 1, 0x23, 0x45, 0x10, 0, 0x50, 0]);
        let mut bad = good.clone();
        *bad.last_mut().unwrap() ^= 0xFF;
        let mut f = Framer::default();
        f.push(b"\x01\x02\x03");
        f.push(&bad);
        f.push(&[0x68, 0xFF]);
        f.push(&good);
        let mut frames = 0;
        while let Some(r) = f.next_frame() {
            frames += usize::from(r.is_ok());
        }
        assert_eq!(frames, 1);
        assert_eq!(f.sync.errors, 1);
        assert!(f.sync.failures >= 3);
        f.push(&good[..6]);
        assert!(f.next_frame().is_none());
        f.push(&good[6..]);
        assert!(f.next_frame().unwrap().is_ok());
        let fr = Frame {
            addr: 0,
            cmd: 0x8C,
            data: vec![],
        };
        assert_eq!(
            parse_angles(&fr, Resolution::BCD4_DEG_0_0001),
            Err(HcaError::Command(0x8C))
        );
    }
}
