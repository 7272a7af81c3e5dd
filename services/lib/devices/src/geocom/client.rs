//! The synchronous GeoCOM client: one request in flight, transaction ids (a late reply is
//! recognised by its id and dropped), optional CRC, per-call timeouts, reconnect after
//! repeated timeouts or I/O errors. Every device error is counted once and logged at a
//! bounded rate.

use super::frame::{
    LineEvent, LineFramer, ParsedLine, Reply, ReplyError, encode_request, parse_line, peek_trid,
};
use crate::ratelog::RateLimitedLog;
use crate::sync::SyncCounter;
use crate::transport::{Transport, TransportError};
use std::time::Duration;
use tspose_time::monotonic_ns;

/// Transaction ids run 1..=32767 (the instrument handles a signed 16-bit id; 0 means "none").
const MAX_TRID: u16 = 32767;
/// After a corrupt line, how long to wait for a good reply beyond its own wire time.
const CORRUPT_GRACE: Duration = Duration::from_millis(5);
/// Bytes of the longest reply expected (for the grace period after a corrupt line).
const LONGEST_REPLY_BYTES: usize = 160;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClientConfig {
    pub crc: bool,
    pub timeout: Duration,
    /// Consecutive timeouts after which the link is reopened (0: never).
    pub reconnect_after_timeouts: u32,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            // On: without it a digit changed by line noise passes as a measurement. An
            // instrument without CRC support (before TPS1200) needs it off.
            crc: true,
            timeout: Duration::from_millis(300),
            reconnect_after_timeouts: 3,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CallError {
    #[error("no reply within {0:?}")]
    Timeout(Duration),
    #[error("corrupt reply: {0}")]
    Corrupt(ReplyError),
    #[error("communication error RC_COM {0}")]
    Com(u32),
    #[error("i/o: {0}")]
    Io(std::io::Error),
    #[error(transparent)]
    Transport(#[from] TransportError),
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ClientStats {
    pub calls: u64,
    pub replies: u64,
    pub timeouts: u64,
    /// Replies whose transaction id was not the one in flight (late replies), dropped.
    pub stale_replies: u64,
    pub io_errors: u64,
    pub reconnects: u64,
}

/// A reply and when it came.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub reply: Reply,
    /// Host monotonic time the request was written.
    pub sent_ns: u64,
    /// Host monotonic time the reply was complete in memory (the read that brought its
    /// terminator returned).
    pub receive_ns: u64,
    /// Time the reply line took on the wire (0 on TCP).
    pub wire_ns: u64,
}

pub struct Client {
    transport: Box<dyn Transport>,
    framer: LineFramer,
    config: ClientConfig,
    next_trid: u16,
    consecutive_timeouts: u32,
    /// Framing errors (garbage, bad CRC, malformed or truncated replies), one per corrupted stretch.
    pub framing: SyncCounter,
    pub stats: ClientStats,
    log: RateLimitedLog,
    buf: Vec<u8>,
}

impl Client {
    pub fn new(transport: Box<dyn Transport>, config: ClientConfig) -> Self {
        Self {
            transport,
            framer: LineFramer::default(),
            config,
            next_trid: 1,
            consecutive_timeouts: 0,
            framing: SyncCounter::default(),
            stats: ClientStats::default(),
            log: RateLimitedLog::per_second("geocom"),
            buf: vec![0; 4096],
        }
    }

    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    pub fn describe(&self) -> String {
        self.transport.describe()
    }

    /// Device errors so far: corrupted stretches, timeouts, I/O errors.
    pub fn errors(&self) -> u64 {
        self.framing.errors + self.stats.timeouts + self.stats.io_errors
    }

    /// Warnings actually written (the log is rate-limited).
    pub fn warnings_emitted(&self) -> u64 {
        self.log.emitted
    }

    /// Logs a device error at a bounded rate.
    pub fn warn(&mut self, message: impl std::fmt::Display) {
        self.log.warn(monotonic_ns(), message);
    }

    fn take_trid(&mut self) -> u16 {
        let t = self.next_trid;
        self.next_trid = if t >= MAX_TRID { 1 } else { t + 1 };
        t
    }

    fn reconnect(&mut self) {
        self.stats.reconnects += 1;
        self.framer.clear();
        match self.transport.reopen() {
            Ok(()) => tracing::info!("geocom: reopened {}", self.transport.describe()),
            Err(e) => self.warn(format_args!("reopen failed: {e}")),
        }
    }

    fn io_error(&mut self, e: std::io::Error) -> CallError {
        self.stats.io_errors += 1;
        self.warn(format_args!("i/o error on {}: {e}", self.transport.describe()));
        self.reconnect();
        CallError::Io(e)
    }

    fn framing_failure(&mut self, what: impl std::fmt::Display) {
        self.framing.failure();
        self.warn(what);
    }

    /// One RPC with the configured timeout.
    pub fn call(&mut self, rpc: u16, params: &str) -> Result<Received, CallError> {
        self.call_with_timeout(rpc, params, self.config.timeout)
    }

    /// One RPC: writes the request and waits for the reply carrying its transaction id.
    /// Replies with another id are late replies to earlier requests: dropped. A corrupt line
    /// shortens the wait (it most likely was this reply) so that the caller can retry at once.
    pub fn call_with_timeout(
        &mut self,
        rpc: u16,
        params: &str,
        timeout: Duration,
    ) -> Result<Received, CallError> {
        let trid = self.take_trid();
        let request = encode_request(rpc, trid, params, self.config.crc);
        self.stats.calls += 1;
        let sent_ns = monotonic_ns();
        if let Err(e) = self.transport.write_all(&request) {
            return Err(self.io_error(e));
        }
        let request_wire = self.transport.wire_time_ns(request.len());
        let mut deadline = sent_ns + request_wire + timeout.as_nanos() as u64;
        let mut corrupt: Option<ReplyError> = None;
        // When the bytes now in the framer had all arrived (lines left from before the
        // request cannot be its reply).
        let mut read_ns = sent_ns;
        loop {
            while let Some(event) = self.framer.next_event() {
                let line = match event {
                    LineEvent::Line(l) if l.is_empty() => continue,
                    LineEvent::Line(l) => l,
                    LineEvent::Overflow(n) => {
                        self.framing_failure(format_args!("{n} bytes without a line end dropped"));
                        continue;
                    }
                };
                let receive_ns = read_ns;
                match parse_line(&line, self.config.crc) {
                    Ok(ParsedLine {
                        reply,
                        garbage_prefix,
                    }) => {
                        if garbage_prefix > 0 {
                            self.framing_failure(format_args!(
                                "{garbage_prefix} garbage bytes before a reply"
                            ));
                        }
                        // Well framed, even if late: the stream is in sync again.
                        self.framing.good();
                        if reply.trid != trid {
                            self.stats.stale_replies += 1;
                            tracing::debug!(expected = trid, got = reply.trid, "late reply dropped");
                            continue;
                        }
                        self.stats.replies += 1;
                        self.consecutive_timeouts = 0;
                        if reply.com_rc != 0 {
                            return Err(CallError::Com(reply.com_rc));
                        }
                        let wire_ns = self.transport.wire_time_ns(line.len() + 2);
                        return Ok(Received {
                            reply,
                            sent_ns,
                            receive_ns,
                            wire_ns,
                        });
                    }
                    Err(e) => {
                        self.framing_failure(format_args!("rejected line ({e})"));
                        if e == ReplyError::NotAReply {
                            // Garbage: the reply may still follow.
                            continue;
                        }
                        if peek_trid(&line) == Some(trid) {
                            // Our reply, corrupt: the caller retries at once.
                            return Err(CallError::Corrupt(e));
                        }
                        let grace = self.transport.wire_time_ns(LONGEST_REPLY_BYTES)
                            + CORRUPT_GRACE.as_nanos() as u64;
                        deadline = deadline.min(receive_ns + grace);
                        corrupt = Some(e);
                    }
                }
            }
            let now = monotonic_ns();
            if now >= deadline {
                if let Some(e) = corrupt {
                    return Err(CallError::Corrupt(e));
                }
                self.stats.timeouts += 1;
                self.consecutive_timeouts += 1;
                self.framing.reset();
                self.warn(format_args!("RPC {rpc} (id {trid}) timed out after {timeout:?}"));
                if self.config.reconnect_after_timeouts > 0
                    && self.consecutive_timeouts >= self.config.reconnect_after_timeouts
                {
                    self.consecutive_timeouts = 0;
                    self.reconnect();
                }
                return Err(CallError::Timeout(timeout));
            }
            let wait = Duration::from_nanos((deadline - now).min(50_000_000));
            match self.transport.read(&mut self.buf, wait) {
                Ok(0) => {}
                Ok(n) => {
                    read_ns = monotonic_ns();
                    let chunk = self.buf.get(..n).unwrap_or(&[]);
                    self.framer.push(chunk);
                }
                Err(e) => return Err(self.io_error(e)),
            }
        }
    }
}
