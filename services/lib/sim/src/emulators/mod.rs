//! Device emulators answering from the scene: a GeoCOM total station (on a pseudo-terminal
//! pair or TCP loopback), a `0x68`-family inclinometer and a Leica Nivel210/220 (on
//! pseudo-terminal pairs). They pace their bytes at the configured baud (10 bits a byte),
//! measure at their own rate, and inject the faults of the scene's `[faults]` section,
//! counting each one. Their protocol code is written apart from the drivers' (in
//! `tspose-devices`) so that each checks the other.

pub mod chatter;
pub mod geocom;
pub mod hca;
pub mod nivel;
pub mod service;

use crate::scene::DeviceFaults;
use serialport::{SerialPort, TTYPort};
use std::io::{self, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

pub use tspose_time::monotonic_ns;

fn sleep_until(t_ns: u64) {
    let now = monotonic_ns();
    if t_ns > now {
        std::thread::sleep(Duration::from_nanos(t_ns - now));
    }
}

/// A fault injected into one reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    Garbage,
    BadChecksum,
    Truncated,
    Late,
    Timeout,
}

/// Decides the fault of each reply from the configured periods.
#[derive(Debug, Clone)]
pub struct FaultPlan {
    faults: DeviceFaults,
    n: u64,
    last_faulted: bool,
    /// Which faults the device can show (e.g. no timeouts in automatic output).
    allowed: fn(Fault) -> bool,
}

impl FaultPlan {
    pub fn new(faults: DeviceFaults, allowed: fn(Fault) -> bool) -> Self {
        Self {
            faults,
            n: 0,
            last_faulted: false,
            allowed,
        }
    }

    pub fn faults(&self) -> &DeviceFaults {
        &self.faults
    }

    /// The fault of the next reply, if any.
    pub fn next_fault(&mut self) -> Option<Fault> {
        self.n += 1;
        if self.last_faulted {
            self.last_faulted = false;
            return None;
        }
        let f = &self.faults;
        let hit = |every: u32| every > 0 && self.n.is_multiple_of(u64::from(every));
        let fault = [
            (f.timeout_every, Fault::Timeout),
            (f.late_reply_every, Fault::Late),
            (f.truncated_every, Fault::Truncated),
            (f.bad_checksum_every, Fault::BadChecksum),
            (f.garbage_every, Fault::Garbage),
        ]
        .into_iter()
        .find(|&(every, fault)| hit(every) && (self.allowed)(fault))
        .map(|(_, fault)| fault);
        self.last_faulted = fault.is_some();
        fault
    }
}

/// Faults injected so far (shared with the thread that owns the emulator).
#[derive(Debug, Default)]
pub struct FaultCounts {
    pub garbage: AtomicU64,
    pub bad_checksum: AtomicU64,
    pub truncated: AtomicU64,
    pub late: AtomicU64,
    pub timeout: AtomicU64,
    pub lock_loss: AtomicU64,
    /// Replies (or output frames) sent, faulty ones included.
    pub replies: AtomicU64,
}

impl FaultCounts {
    pub fn add(&self, fault: Fault) {
        let c = match fault {
            Fault::Garbage => &self.garbage,
            Fault::BadChecksum => &self.bad_checksum,
            Fault::Truncated => &self.truncated,
            Fault::Late => &self.late,
            Fault::Timeout => &self.timeout,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    pub fn summary(&self) -> FaultSummary {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        FaultSummary {
            garbage: g(&self.garbage),
            bad_checksum: g(&self.bad_checksum),
            truncated: g(&self.truncated),
            late: g(&self.late),
            timeout: g(&self.timeout),
            lock_loss: g(&self.lock_loss),
            replies: g(&self.replies),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultSummary {
    pub garbage: u64,
    pub bad_checksum: u64,
    pub truncated: u64,
    pub late: u64,
    pub timeout: u64,
    pub lock_loss: u64,
    pub replies: u64,
}

impl FaultSummary {
    /// Every injected fault (each one should be one device error at the driver).
    pub fn total(&self) -> u64 {
        self.garbage + self.bad_checksum + self.truncated + self.late + self.timeout + self.lock_loss
    }
}

/// Writes at the pace of a serial line: a chunk is written when its last byte would have
/// left the wire, in chunks of about a millisecond.
#[derive(Debug, Clone, Copy)]
pub struct Pacer {
    byte_ns: u64,
    free_at_ns: u64,
}

impl Pacer {
    /// `baud` 0: no pacing.
    pub fn new(baud: u32) -> Self {
        Self {
            byte_ns: if baud == 0 {
                0
            } else {
                10_000_000_000 / u64::from(baud)
            },
            free_at_ns: 0,
        }
    }

    pub fn byte_ns(&self) -> u64 {
        self.byte_ns
    }

    pub fn write(&mut self, w: &mut dyn Write, bytes: &[u8]) -> io::Result<()> {
        if self.byte_ns == 0 {
            w.write_all(bytes)?;
            return w.flush();
        }
        let t0 = monotonic_ns().max(self.free_at_ns);
        let per_chunk = (1_000_000 / self.byte_ns).max(1) as usize;
        let mut sent = 0u64;
        for chunk in bytes.chunks(per_chunk) {
            sent += chunk.len() as u64;
            sleep_until(t0 + sent * self.byte_ns);
            w.write_all(chunk)?;
            w.flush()?;
        }
        self.free_at_ns = t0 + sent * self.byte_ns;
        Ok(())
    }
}

/// The device end of a link.
pub enum DeviceLink {
    /// A pseudo-terminal carries bytes at any rate: a line the driver set to another rate
    /// than the device's `baud` is modelled as one on which neither end understands the
    /// other (reads dropped, nothing written), as a UART at the wrong rate shows.
    Pty { port: TTYPort, baud: u32 },
    Tcp {
        listener: TcpListener,
        client: Option<TcpStream>,
    },
}

impl DeviceLink {
    /// Reads what arrives within `timeout` (0 on timeout or while no TCP client is connected).
    pub fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        match self {
            Self::Pty { port, baud } => {
                port.set_timeout(timeout).map_err(io::Error::other)?;
                match port.read(buf) {
                    // Bytes sent at another rate are not understood: dropped (the rate as it
                    // is now: the driver sets it before it writes).
                    Ok(_) if rate_mismatch(port, *baud) => Ok(0),
                    Ok(n) => Ok(n),
                    Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {
                        Ok(0)
                    }
                    Err(e) => Err(e),
                }
            }
            Self::Tcp { listener, client } => {
                if client.is_none() {
                    match listener.accept() {
                        Ok((s, _)) => {
                            s.set_nodelay(true)?;
                            *client = Some(s);
                        }
                        Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                            std::thread::sleep(timeout.min(Duration::from_millis(5)));
                            return Ok(0);
                        }
                        Err(e) => return Err(e),
                    }
                }
                let Some(s) = client else { return Ok(0) };
                s.set_read_timeout(Some(timeout.max(Duration::from_micros(100))))?;
                match s.read(buf) {
                    Ok(0) => {
                        *client = None;
                        Ok(0)
                    }
                    Ok(n) => Ok(n),
                    Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {
                        Ok(0)
                    }
                    Err(_) => {
                        *client = None;
                        Ok(0)
                    }
                }
            }
        }
    }

    pub fn writer(&mut self) -> Option<&mut dyn Write> {
        match self {
            Self::Pty { port, baud } => (!rate_mismatch(port, *baud)).then_some(port as &mut dyn Write),
            Self::Tcp { client, .. } => client.as_mut().map(|c| c as &mut dyn Write),
        }
    }
}

/// Whether the driver set the line (the pair's termios, which the master reads through) to
/// another rate than the device's `baud` (0: no rate, nothing checked).
fn rate_mismatch(port: &TTYPort, baud: u32) -> bool {
    baud != 0 && port.baud_rate().is_ok_and(|line| line != baud)
}

/// A pseudo-terminal pair for a device at `baud`: the device end and the path a driver opens.
pub fn pty_pair(baud: u32) -> io::Result<(DeviceLink, TTYPort, String)> {
    let (master, slave) = TTYPort::pair().map_err(io::Error::other)?;
    let path = slave
        .name()
        .ok_or_else(|| io::Error::other("pty without a name"))?;
    Ok((DeviceLink::Pty { port: master, baud }, slave, path))
}

/// A TCP listener on `addr` (port 0: any free port); returns the address to connect to.
pub fn tcp_link(addr: &str) -> io::Result<(DeviceLink, String)> {
    let listener = TcpListener::bind(addr)?;
    listener.set_nonblocking(true)?;
    let local = listener.local_addr()?.to_string();
    Ok((
        DeviceLink::Tcp {
            listener,
            client: None,
        },
        local,
    ))
}

/// A running emulator: its link's address, its fault counts; stopped on drop.
pub struct EmulatorHandle {
    path: String,
    stop: Arc<AtomicBool>,
    counts: Arc<FaultCounts>,
    thread: Option<JoinHandle<()>>,
    // Keeps the pseudo-terminal open while the driver reconnects.
    _slave: Option<TTYPort>,
}

impl EmulatorHandle {
    fn spawn(
        name: &str,
        path: String,
        slave: Option<TTYPort>,
        body: impl FnOnce(Arc<AtomicBool>, Arc<FaultCounts>) + Send + 'static,
    ) -> io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let counts = Arc::new(FaultCounts::default());
        let (s, c) = (stop.clone(), counts.clone());
        let thread = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || body(s, c))?;
        Ok(Self {
            path,
            stop,
            counts,
            thread: Some(thread),
            _slave: slave,
        })
    }

    /// The serial device path (or `host:port`) a driver opens.
    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn faults(&self) -> FaultSummary {
        self.counts.summary()
    }

    /// Stops the emulator; returns what it injected.
    pub fn stop(mut self) -> FaultSummary {
        self.shutdown();
        self.counts.summary()
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_spaces_faults() {
        let f = DeviceFaults {
            garbage_every: 2,
            truncated_every: 3,
            ..DeviceFaults::default()
        };
        let mut p = FaultPlan::new(f, |_| true);
        let got: Vec<Option<Fault>> = (0..6).map(|_| p.next_fault()).collect();
        assert_eq!(
            got,
            vec![
                None,
                Some(Fault::Garbage),
                None,
                Some(Fault::Garbage),
                None,
                Some(Fault::Truncated)
            ]
        );
        let mut p = FaultPlan::new(
            DeviceFaults {
                timeout_every: 1,
                ..DeviceFaults::default()
            },
            |f| f != Fault::Timeout,
        );
        assert!((0..10).all(|_| p.next_fault().is_none()));
    }

    #[test]
    fn pacing_takes_the_wire_time() {
        // Load can only make it slower (the bench `device_links` shows the figure).
        let mut p = Pacer::new(9600);
        assert_eq!(p.byte_ns(), 1_041_666);
        let mut sink = Vec::new();
        let t0 = monotonic_ns();
        p.write(&mut sink, &[0u8; 48]).unwrap();
        let ms = (monotonic_ns() - t0) as f64 * 1e-6;
        assert!(ms > 45.0, "{ms}");
        assert_eq!(sink.len(), 48);
    }
}
