//! Leica Nivel210/220 (NIVEL200 technical reference): request
//! `SYN STX "N1C1 G A" ETX CR LF`, answer `SYN STX "C1N1 X:-0.084 Y:+0.296 T:+24.4" ETX ss`
//! with X (inclination-cross) and Y (inclination-length) in mrad and T in °C; `ss` is the
//! 16-bit sum of the characters from the addressee to the last character of the text (STX
//! and ETX excluded), sent as two bytes, high first. The sensor does not check the host's
//! checksum. `G P` answers the status `OK` or `F`. Ranges: A ±1.51, B ±2.51, C ±3.00 mrad;
//! it measures about once a second.

use crate::mapping::AxisMapping;
use crate::ratelog::RateLimitedLog;
use crate::sync::SyncCounter;
use crate::tilt::{TiltDriver, TiltReading};
use crate::transport::{Transport, TransportError};
use std::time::Duration;
use tspose_time::monotonic_ns;

pub const SYN: u8 = 0x16;
pub const STX: u8 = 0x02;
pub const ETX: u8 = 0x03;
/// Longest information block (the manual's limit) plus the two addresses.
pub const MAX_TEXT: usize = 204;
/// Bytes of the longest answer (SYN STX text ETX and two checksum bytes, with slack).
const MAX_ANSWER_BYTES: usize = MAX_TEXT + 8;
/// A drain drops at most a couple of stale answers; more means the line streams on its own.
const MAX_STALE_BYTES: usize = 2 * MAX_ANSWER_BYTES;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NivelError {
    #[error("answer too short")]
    Short,
    #[error(
        "answer from `{sender}` to `{addressee}`, expected from `{expected_sender}` to `{expected_addressee}`"
    )]
    Address {
        addressee: String,
        sender: String,
        expected_addressee: String,
        expected_sender: String,
    },
    #[error("bad field `{0}`")]
    Field(String),
    #[error("missing {0}")]
    Missing(&'static str),
}

/// 16-bit sum of the characters.
pub fn checksum(text: &[u8]) -> u16 {
    text.iter().fold(0u16, |s, &b| s.wrapping_add(u16::from(b)))
}

/// `SYN STX <sensor><host> <command> ETX CR LF`.
pub fn encode_request(sensor: &str, host: &str, command: &str) -> Vec<u8> {
    let mut f = vec![SYN, STX];
    f.extend_from_slice(format!("{sensor}{host} {command}").as_bytes());
    f.extend_from_slice(&[ETX, b'\r', b'\n']);
    f
}

/// `SYN STX <text> ETX hi lo` (what the sensor sends).
pub fn encode_answer(text: &str) -> Vec<u8> {
    let mut f = vec![SYN, STX];
    f.extend_from_slice(text.as_bytes());
    let [hi, lo] = checksum(text.as_bytes()).to_be_bytes();
    f.extend_from_slice(&[ETX, hi, lo]);
    f
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFault {
    Garbage(usize),
    BadCharacter,
    TooLong,
    Checksum,
}

/// Resynchronising framer for answers (one error per corrupted stretch).
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    pub sync: SyncCounter,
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

    fn fault(&mut self, drop: usize, f: FrameFault) -> Option<Result<Vec<u8>, FrameFault>> {
        let n = drop.min(self.buf.len());
        self.buf.drain(..n);
        self.sync.failure();
        Some(Err(f))
    }

    /// The text of the next answer (addresses and information), a fault, or `None`.
    pub fn next_frame(&mut self) -> Option<Result<Vec<u8>, FrameFault>> {
        let Some(start) = self.buf.iter().position(|&b| b == STX) else {
            let junk = self.buf.iter().filter(|&&b| b != SYN).count();
            if junk == 0 {
                // Only SYN bytes so far: the start of a block.
                if self.buf.len() > 8 {
                    self.buf.clear();
                }
                return None;
            }
            let n = self.buf.len();
            return self.fault(n, FrameFault::Garbage(junk));
        };
        if start > 0 {
            let junk = self
                .buf
                .get(..start)
                .unwrap_or(&[])
                .iter()
                .filter(|&&b| b != SYN)
                .count();
            self.buf.drain(..start);
            if junk > 0 {
                self.sync.failure();
                return Some(Err(FrameFault::Garbage(junk)));
            }
        }
        // buf[0] is STX.
        let mut etx = None;
        for (i, &b) in self.buf.iter().enumerate().skip(1) {
            if b == ETX {
                etx = Some(i);
                break;
            }
            if !(0x20..=0x7E).contains(&b) {
                return self.fault(i, FrameFault::BadCharacter);
            }
            if i > MAX_TEXT {
                return self.fault(1, FrameFault::TooLong);
            }
        }
        let etx = etx?;
        let hi = *self.buf.get(etx + 1)?;
        let lo = *self.buf.get(etx + 2)?;
        let text = self.buf.get(1..etx).unwrap_or(&[]).to_vec();
        if checksum(&text) != u16::from_be_bytes([hi, lo]) {
            return self.fault(1, FrameFault::Checksum);
        }
        self.buf.drain(..etx + 3);
        self.sync.good();
        Some(Ok(text))
    }
}

/// What an answer says.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// `G A`, `G X`, `G Y`, `G T`: whichever signals were present.
    Signals {
        x_mrad: Option<f64>,
        y_mrad: Option<f64>,
        temperature_c: Option<f64>,
    },
    /// `G P`: `OK` or `F`.
    Status(bool),
    Other(String),
}

fn value(token: &str) -> Result<f64, NivelError> {
    match token.parse::<f64>() {
        Ok(v) if v.is_finite() && v.abs() < 1e6 => Ok(v),
        _ => Err(NivelError::Field(token.chars().take(16).collect())),
    }
}

/// Parses an answer's text, checking that it comes from `sensor` and is meant for `host`.
pub fn parse_answer(text: &[u8], host: &str, sensor: &str) -> Result<Answer, NivelError> {
    let text = std::str::from_utf8(text).map_err(|_| NivelError::Field("non-ASCII".into()))?;
    let (addressee, rest) = text.split_at_checked(2).ok_or(NivelError::Short)?;
    let (sender, info) = rest.split_at_checked(2).ok_or(NivelError::Short)?;
    if addressee != host || sender != sensor {
        return Err(NivelError::Address {
            addressee: addressee.into(),
            sender: sender.into(),
            expected_addressee: host.into(),
            expected_sender: sensor.into(),
        });
    }
    let info = info.trim();
    match info {
        "OK" => return Ok(Answer::Status(true)),
        "F" => return Ok(Answer::Status(false)),
        _ => {}
    }
    let compact = info.replace(": ", ":");
    let (mut x, mut y, mut t) = (None, None, None);
    let mut any = false;
    for token in compact.split_whitespace() {
        let (key, v) = match token.split_once(':') {
            Some(kv) => kv,
            None if !any => return Ok(Answer::Other(info.to_string())),
            None => return Err(NivelError::Field(token.chars().take(16).collect())),
        };
        let slot = match key {
            "X" => &mut x,
            "Y" => &mut y,
            "T" => &mut t,
            _ if !any => return Ok(Answer::Other(info.to_string())),
            _ => return Err(NivelError::Field(key.chars().take(16).collect())),
        };
        *slot = Some(value(v)?);
        any = true;
    }
    if !any {
        return Ok(Answer::Other(info.to_string()));
    }
    Ok(Answer::Signals {
        x_mrad: x,
        y_mrad: y,
        temperature_c: t,
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct NivelConfig {
    pub sensor_address: String,
    pub host_address: String,
    pub poll_period: Duration,
    pub timeout: Duration,
    /// The model's range (A 1.51, B 2.51, C 3.00 mrad): readings at or beyond it are flagged.
    pub range_mrad: f64,
    /// Ask `G P` every this many polls (0: never).
    pub status_every: u32,
    pub mapping: AxisMapping,
}

pub struct NivelDriver {
    transport: Box<dyn Transport>,
    config: NivelConfig,
    pub framer: Framer,
    pub timeouts: u64,
    pub bad_answers: u64,
    pub io_errors: u64,
    /// Late answers to an earlier command, dropped.
    pub stale_answers: u64,
    /// Drains that gave up: the line never went quiet (each one ends the session).
    pub never_quiet: u64,
    status_ok: bool,
    polls: u64,
    next_poll_ns: u64,
    log: RateLimitedLog,
    buf: Vec<u8>,
}

impl NivelDriver {
    pub fn new(transport: Box<dyn Transport>, config: NivelConfig) -> Self {
        Self {
            transport,
            config,
            framer: Framer::default(),
            timeouts: 0,
            bad_answers: 0,
            io_errors: 0,
            stale_answers: 0,
            never_quiet: 0,
            status_ok: true,
            polls: 0,
            next_poll_ns: 0,
            log: RateLimitedLog::per_second("nivel"),
            buf: vec![0; 1024],
        }
    }

    pub fn describe(&self) -> String {
        self.transport.describe()
    }

    /// The last status answer was `OK` (true before the first one).
    pub fn status_ok(&self) -> bool {
        self.status_ok
    }

    /// Warnings actually written (the log is rate-limited).
    pub fn warnings_emitted(&self) -> u64 {
        self.log.emitted
    }

    fn warn(&mut self, message: impl std::fmt::Display) {
        self.log.warn(monotonic_ns(), message);
    }

    /// Counts a failed drain (a line that never went quiet, or an I/O error).
    fn drained(&mut self, result: Result<usize, TransportError>) -> Result<(), TransportError> {
        crate::transport::count_drain_fault(result, &mut self.never_quiet, &mut self.io_errors)
            .map(drop)
            .inspect_err(|e| self.warn(e))
    }

    /// Sends `command` and returns the parsed answer and its receive time; `None` on a
    /// timeout or a bad answer (counted).
    fn exchange(
        &mut self,
        command: &str,
        expect: fn(&Answer) -> bool,
    ) -> Result<Option<(Answer, u64)>, TransportError> {
        let req = encode_request(&self.config.sensor_address, &self.config.host_address, command);
        // No transaction ids: a late answer (or its tail) still arriving is stale.
        let quiet = Duration::from_nanos(self.transport.wire_time_ns(64)) + Duration::from_millis(2);
        let drained =
            crate::transport::discard_stale(self.transport.as_mut(), &mut self.buf, quiet, MAX_STALE_BYTES);
        self.drained(drained)?;
        self.framer.clear();
        if let Err(source) = self.transport.write_all(&req) {
            self.io_errors += 1;
            let _ = self.transport.reopen();
            return Err(TransportError::Io {
                what: "write".into(),
                source,
            });
        }
        let mut deadline =
            monotonic_ns() + self.transport.wire_time_ns(req.len()) + self.config.timeout.as_nanos() as u64;
        let grace = self.transport.wire_time_ns(MAX_ANSWER_BYTES) + 2_000_000;
        let mut corrupt = false;
        loop {
            loop {
                let before = self.framer.sync.errors;
                match self.framer.next_frame() {
                    None => break,
                    Some(Ok(text)) => {
                        let receive_ns = monotonic_ns();
                        match parse_answer(&text, &self.config.host_address, &self.config.sensor_address) {
                            Ok(a) if expect(&a) => return Ok(Some((a, receive_ns))),
                            // A late answer to the previous command: dropped.
                            Ok(a) => {
                                self.stale_answers += 1;
                                tracing::debug!("stale answer dropped: {a:?}");
                            }
                            Err(e) => {
                                self.bad_answers += 1;
                                self.warn(format_args!("answer: {e}"));
                                return Ok(None);
                            }
                        }
                    }
                    Some(Err(f)) => {
                        if self.framer.sync.errors > before {
                            self.warn(format_args!("framing: {f:?}"));
                        }
                        // Most likely this was the answer: do not wait for a timeout.
                        corrupt = true;
                        deadline = deadline.min(monotonic_ns() + grace);
                    }
                }
            }
            let now = monotonic_ns();
            if now >= deadline && corrupt {
                self.framer.clear();
                return Ok(None);
            }
            if now >= deadline {
                self.timeouts += 1;
                let partial = self.framer.pending();
                self.framer.clear();
                self.framer.sync.reset();
                self.warn(format_args!("`{command}`: no answer ({partial} bytes pending)"));
                // A late answer may still come: wait for the line to be quiet.
                let quiet = self.config.timeout;
                let drained = crate::transport::wait_quiet(
                    self.transport.as_mut(),
                    &mut self.buf,
                    quiet,
                    MAX_STALE_BYTES,
                );
                self.drained(drained)?;
                return Ok(None);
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
                    let _ = self.transport.reopen();
                    return Err(TransportError::Io {
                        what: "read".into(),
                        source,
                    });
                }
            }
        }
    }
}

impl TiltDriver for NivelDriver {
    /// Waits for the next poll instant (`Ok(None)` after at most [`crate::MAX_STEP_WAIT`]
    /// when it is not due), asks `G A` (and `G P` when due). Out of range: a device axis at
    /// the model's range, or the last status `F`.
    fn next_reading(&mut self) -> Result<Option<TiltReading>, TransportError> {
        if !crate::wait_due(self.next_poll_ns) {
            return Ok(None);
        }
        let now = monotonic_ns();
        self.next_poll_ns = (self.next_poll_ns + self.config.poll_period.as_nanos() as u64).max(now);
        self.polls += 1;
        if self.config.status_every > 0
            && (self.polls - 1).is_multiple_of(u64::from(self.config.status_every))
        {
            match self.exchange("G P", |a| matches!(a, Answer::Status(_)))? {
                Some((Answer::Status(ok), _)) => {
                    if !ok && self.status_ok {
                        self.warn("sensor status F (out of its operating range)");
                    }
                    self.status_ok = ok;
                }
                Some((other, _)) => {
                    self.bad_answers += 1;
                    self.warn(format_args!("unexpected answer to G P: {other:?}"));
                }
                None => {}
            }
        }
        let is_all = |a: &Answer| {
            matches!(
                a,
                Answer::Signals {
                    x_mrad: Some(_),
                    y_mrad: Some(_),
                    ..
                }
            )
        };
        let Some((answer, receive_ns)) = self.exchange("G A", is_all)? else {
            return Ok(None);
        };
        let Answer::Signals {
            x_mrad: Some(x),
            y_mrad: Some(y),
            temperature_c,
        } = answer
        else {
            self.bad_answers += 1;
            self.warn(format_args!("unexpected answer to G A: {answer:?}"));
            return Ok(None);
        };
        let mut r = TiltReading::mapped(&self.config.mapping, x * 1e-3, y * 1e-3, receive_ns);
        let range = self.config.range_mrad;
        r.temperature_c = temperature_c.unwrap_or(f64::NAN);
        r.out_of_range = x.abs() >= range || y.abs() >= range || !self.status_ok;
        Ok(Some(r))
    }

    fn errors(&self) -> u64 {
        self.framer.sync.errors + self.timeouts + self.bad_answers + self.io_errors + self.never_quiet
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_examples() {
        // The technical reference's answers and their checksum bytes.
        assert_eq!(checksum(b"C1N1 X:+0.766"), 0x02D1);
        assert_eq!(checksum(b"C1N1 X:-0.084 Y:+0.296 T:+24.4"), 0x064A);
        assert_eq!(checksum(b"C1N1 OK").to_be_bytes(), [1, 173]);
        assert_eq!(
            encode_request("N1", "C1", "G A"),
            b"\x16\x02N1C1 G A\x03\r\n".to_vec()
        );
        let mut f = Framer::default();
        f.push(&[22, 2]);
        f.push(b"C1N1 X:-0.084 Y:+0.296 T:+24.4");
        f.push(&[3, 6, 74]);
        let text = f.next_frame().unwrap().unwrap();
        assert_eq!(
            parse_answer(&text, "C1", "N1").unwrap(),
            Answer::Signals {
                x_mrad: Some(-0.084),
                y_mrad: Some(0.296),
                temperature_c: Some(24.4)
            }
        );
        assert_eq!(
            parse_answer(b"C1N1 T: +24.2", "C1", "N1").unwrap(),
            Answer::Signals {
                x_mrad: None,
                y_mrad: None,
                temperature_c: Some(24.2)
            }
        );
        assert_eq!(
            parse_answer(b"C1N1 OK", "C1", "N1").unwrap(),
            Answer::Status(true)
        );
        assert_eq!(
            parse_answer(b"C1N1 F", "C1", "N1").unwrap(),
            Answer::Status(false)
        );
        assert!(matches!(
            parse_answer(b"C1N2 OK", "C1", "N1"),
            Err(NivelError::Address { .. })
        ));
        assert!(parse_answer(b"C1", "C1", "N1").is_err());
        assert!(parse_answer(b"C1N1 X:+0.1 Y:abc", "C1", "N1").is_err());
        assert!(matches!(
            parse_answer(b"C1N1 OFF", "C1", "N1"),
            Ok(Answer::Other(_))
        ));
    }

    #[test]
    fn framer_resyncs() {
        let good = encode_answer("C1N1 X:+0.001 Y:-0.002 T:+20.0");
        let mut bad = good.clone();
        *bad.last_mut().unwrap() ^= 1;
        let mut f = Framer::default();
        f.push(b"noise\x02\x01");
        f.push(&bad);
        f.push(&good[..10]);
        f.push(&good);
        let mut ok = 0;
        while let Some(r) = f.next_frame() {
            ok += usize::from(r.is_ok());
        }
        assert_eq!((ok, f.sync.errors), (1, 1));
        f.push(&[SYN, SYN]);
        assert!(f.next_frame().is_none());
        f.push(&good[1..]);
        let r = f.next_frame();
        assert!(matches!(r, Some(Ok(_))), "{r:?} {:?}", f.buf);
        assert_eq!(f.sync.errors, 1);
    }
}
