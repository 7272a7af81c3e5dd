//! Byte transports: a serial port (the `serialport` crate, 8N1) or a TCP connection.
//! Reads wait at most a given time; a link that fails is reopened by [`Transport::reopen`].

use serialport::{SerialPort, TTYPort};
use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: io::Error,
    },
    #[error("serial port {path}: {message}")]
    Serial { path: String, message: String },
    #[error("{0}")]
    Config(String),
    /// A drain before a request (or after a timeout) found no quiet moment: something on the
    /// line sends on its own (a sensor in automatic output, line noise, another device on the
    /// port). Short: it fits a health message's last error.
    #[error(
        "line never went quiet: {bytes} bytes in {elapsed_ms} ms (sensor streaming, noise, other device?)"
    )]
    LineNeverQuiet { bytes: usize, elapsed_ms: u64 },
}

/// Where a device is connected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkConfig {
    Serial { path: String, baud: u32 },
    Tcp { addr: String },
}

impl LinkConfig {
    pub fn open(&self, connect_timeout: Duration) -> Result<Box<dyn Transport>, TransportError> {
        Ok(match self {
            Self::Serial { path, baud } => Box::new(SerialTransport::open(path, *baud)?),
            Self::Tcp { addr } => Box::new(TcpTransport::connect(addr, connect_timeout)?),
        })
    }
}

pub trait Transport: Send {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Reads what arrives within `timeout`; `Ok(0)` when nothing did.
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize>;
    /// Closes and opens the link again.
    fn reopen(&mut self) -> Result<(), TransportError>;
    fn describe(&self) -> String;
    /// Time `n` bytes take on the wire (serial: 10 bits a byte; TCP: 0).
    fn wire_time_ns(&self, n: usize) -> u64;
}

/// Time a drain may run beyond its quiet windows and its bytes' wire time (a loaded host's
/// scheduling delays).
const DRAIN_SLACK: Duration = Duration::from_millis(20);

/// Reads and drops whatever is arriving: returns at once when the link is idle, else waits
/// until it has been quiet for `quiet` (the tail of a stale reply must not be taken for the
/// next one). Returns the number of bytes dropped; more than `max_bytes`, or no quiet window
/// in time (see [`drain`]), is [`TransportError::LineNeverQuiet`].
pub fn discard_stale(
    t: &mut dyn Transport,
    buf: &mut [u8],
    quiet: Duration,
    max_bytes: usize,
) -> Result<usize, TransportError> {
    drain(t, buf, Duration::ZERO, quiet, max_bytes)
}

/// Reads and drops everything until the link has been silent for `quiet` (after a timeout:
/// a late reply must not be taken for the answer to the next request). Bounded like
/// [`discard_stale`].
pub fn wait_quiet(
    t: &mut dyn Transport,
    buf: &mut [u8],
    quiet: Duration,
    max_bytes: usize,
) -> Result<usize, TransportError> {
    drain(t, buf, quiet, quiet, max_bytes)
}

/// Counts a failed drain: a line that never went quiet into `never_quiet`, any other error
/// into `io_errors`; the result is passed on.
pub fn count_drain_fault(
    result: Result<usize, TransportError>,
    never_quiet: &mut u64,
    io_errors: &mut u64,
) -> Result<usize, TransportError> {
    if let Err(e) = &result {
        match e {
            TransportError::LineNeverQuiet { .. } => *never_quiet += 1,
            _ => *io_errors += 1,
        }
    }
    result
}

/// Drops bytes until a read of `quiet` brings none (the first read waits `first_wait`). A
/// stale reply is at most `max_bytes` long and takes its wire time: a line that brings more,
/// or has no quiet window within two of them plus that wire time, streams on its own (a
/// sensor in automatic output, line noise, another device): the drain gives up with
/// [`TransportError::LineNeverQuiet`], within that time plus one `quiet`.
pub fn drain(
    t: &mut dyn Transport,
    buf: &mut [u8],
    first_wait: Duration,
    quiet: Duration,
    max_bytes: usize,
) -> Result<usize, TransportError> {
    let start_ns = tspose_time::monotonic_ns();
    let limit_ns = (2 * quiet + DRAIN_SLACK).as_nanos() as u64 + t.wire_time_ns(max_bytes);
    let mut total = 0;
    let mut wait = first_wait;
    loop {
        let n = t.read(buf, wait).map_err(|source| TransportError::Io {
            what: "read".into(),
            source,
        })?;
        if n == 0 {
            return Ok(total);
        }
        total += n;
        wait = quiet;
        let elapsed_ns = tspose_time::monotonic_ns().saturating_sub(start_ns);
        if total > max_bytes || elapsed_ns > limit_ns {
            return Err(TransportError::LineNeverQuiet {
                bytes: total,
                elapsed_ms: elapsed_ns / 1_000_000,
            });
        }
    }
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock)
}

/// A serial port, 8 data bits, no parity, one stop bit, no flow control.
pub struct SerialTransport {
    path: String,
    baud: u32,
    port: Option<TTYPort>,
}

impl SerialTransport {
    pub fn open(path: &str, baud: u32) -> Result<Self, TransportError> {
        if !crate::STANDARD_BAUDS.contains(&baud) {
            return Err(TransportError::Config(format!(
                "baud {baud} is not one of {:?}",
                crate::STANDARD_BAUDS
            )));
        }
        let mut t = Self {
            path: path.to_string(),
            baud,
            port: None,
        };
        t.port = Some(t.open_port()?);
        Ok(t)
    }

    fn open_port(&self) -> Result<TTYPort, TransportError> {
        serialport::new(&self.path, self.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(100))
            .open_native()
            .map_err(|e| TransportError::Serial {
                path: self.path.clone(),
                message: e.to_string(),
            })
    }

    pub fn baud(&self) -> u32 {
        self.baud
    }

    fn port(&mut self) -> io::Result<&mut TTYPort> {
        self.port
            .as_mut()
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotConnected, "serial port closed"))
    }
}

impl Drop for SerialTransport {
    fn drop(&mut self) {
        if let Some(p) = &mut self.port {
            // Another opener (a restarted service) must be able to take the port.
            let _ = p.set_exclusive(false);
        }
    }
}

impl Transport for SerialTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let p = self.port()?;
        p.write_all(bytes)?;
        p.flush()
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let p = self.port()?;
        p.set_timeout(timeout).map_err(io::Error::other)?;
        match p.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if is_timeout(&e) || e.kind() == io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn reopen(&mut self) -> Result<(), TransportError> {
        if let Some(mut p) = self.port.take() {
            let _ = p.set_exclusive(false);
        }
        self.port = Some(self.open_port()?);
        Ok(())
    }

    fn describe(&self) -> String {
        format!("{} at {} baud", self.path, self.baud)
    }

    fn wire_time_ns(&self, n: usize) -> u64 {
        crate::wire_time_ns(n, self.baud)
    }
}

/// A TCP connection (GeoCOM over Ethernet/WLAN, or a serial-to-TCP bridge).
pub struct TcpTransport {
    addr: String,
    connect_timeout: Duration,
    stream: Option<TcpStream>,
}

impl TcpTransport {
    pub fn connect(addr: &str, connect_timeout: Duration) -> Result<Self, TransportError> {
        let mut t = Self {
            addr: addr.to_string(),
            connect_timeout,
            stream: None,
        };
        t.stream = Some(t.connect_stream()?);
        Ok(t)
    }

    fn connect_stream(&self) -> Result<TcpStream, TransportError> {
        let io_err = |what: &str| {
            let what = format!("{what} {}", self.addr);
            move |source| TransportError::Io { what, source }
        };
        let addr = self
            .addr
            .to_socket_addrs()
            .map_err(io_err("resolve"))?
            .next()
            .ok_or_else(|| TransportError::Config(format!("no address for {}", self.addr)))?;
        let s = TcpStream::connect_timeout(&addr, self.connect_timeout).map_err(io_err("connect"))?;
        s.set_nodelay(true).map_err(io_err("nodelay"))?;
        Ok(s)
    }

    fn stream(&mut self) -> io::Result<&mut TcpStream> {
        self.stream
            .as_mut()
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotConnected, "not connected"))
    }
}

impl Transport for TcpTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.stream()?.write_all(bytes)
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let s = self.stream()?;
        s.set_read_timeout(Some(timeout.max(Duration::from_micros(100))))?;
        match s.read(buf) {
            Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "connection closed")),
            Ok(n) => Ok(n),
            Err(e) if is_timeout(&e) || e.kind() == io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn reopen(&mut self) -> Result<(), TransportError> {
        self.stream = None;
        self.stream = Some(self.connect_stream()?);
        Ok(())
    }

    fn describe(&self) -> String {
        format!("tcp {}", self.addr)
    }

    fn wire_time_ns(&self, _n: usize) -> u64 {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serial_over_a_pty_pair() {
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave name");
        let mut t = SerialTransport::open(&path, 115200).expect("open");
        t.write_all(b"ping").unwrap();
        let mut buf = [0u8; 16];
        master.set_timeout(Duration::from_secs(5)).unwrap();
        let n = master.read(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"ping");
        assert_eq!(t.read(&mut buf, Duration::from_millis(10)).unwrap(), 0);
        master.write_all(b"pong").unwrap();
        let n = t.read(&mut buf, Duration::from_secs(5)).unwrap();
        assert_eq!(&buf[..n], b"pong");
        t.reopen().unwrap();
        assert!(SerialTransport::open(&path, 12345).is_err());
        drop(slave);
    }

    /// Runs `drain` on its own thread: a drain that never returns fails the test instead of
    /// hanging it.
    fn drain_within(
        mut t: SerialTransport,
        limit: Duration,
        drain: fn(&mut dyn Transport, &mut [u8]) -> Result<usize, TransportError>,
    ) -> (Result<usize, TransportError>, Duration) {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let t0 = std::time::Instant::now();
            let r = drain(&mut t, &mut [0u8; 1024]);
            let _ = tx.send((r, t0.elapsed()));
        });
        rx.recv_timeout(limit).expect("the drain returned")
    }

    #[test]
    fn a_drain_of_a_line_that_never_goes_quiet_names_it_in_time() {
        use tspose_sim::emulators::chatter;
        // 9600 baud: a quiet window of 32 ms (a 29-byte frame and 2 ms); bytes every 1 ms (more
        // than the 116 allowed, fast) or one every 10 ms (never quiet, slow).
        const QUIET: Duration = Duration::from_millis(32);
        let discard: fn(&mut dyn Transport, &mut [u8]) -> _ = |t, b| discard_stale(t, b, QUIET, 116);
        let after_timeout: fn(&mut dyn Transport, &mut [u8]) -> _ = |t, b| wait_quiet(t, b, QUIET, 116);
        for (chunk, every_ms) in [(vec![0x55u8; 8], 1), (vec![0x68u8], 10)] {
            for (name, drain) in [("discard_stale", discard), ("wait_quiet", after_timeout)] {
                let line = chatter::spawn_pty(chunk.clone(), Duration::from_millis(every_ms)).unwrap();
                let t = SerialTransport::open(line.path(), 9600).unwrap();
                // Bytes are arriving (an idle line passes the zero-wait first read of
                // `discard_stale`).
                let sent = line.faults().replies;
                let t0 = std::time::Instant::now();
                while line.faults().replies < sent + 3 {
                    assert!(t0.elapsed() < Duration::from_secs(10), "the line streams");
                    std::thread::sleep(Duration::from_millis(1));
                }
                // Acceptance: an error naming the cause within 2 s (here within ~0.2 s).
                let (r, took) = drain_within(t, Duration::from_secs(10), drain);
                let what = format!(
                    "{name}, {} bytes every {every_ms} ms: {r:?} after {took:?}",
                    chunk.len()
                );
                println!("{what}");
                assert!(matches!(r, Err(TransportError::LineNeverQuiet { .. })), "{what}");
                assert!(took < Duration::from_secs(2), "{what}");
                assert!(r.unwrap_err().to_string().contains("never went quiet"));
                line.stop();
            }
        }
    }

    #[test]
    fn a_drain_of_a_quiet_line_returns_what_it_dropped() {
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave name");
        let mut t = SerialTransport::open(&path, 115200).unwrap();
        let mut buf = [0u8; 64];
        assert_eq!(
            discard_stale(&mut t, &mut buf, Duration::from_millis(5), 116).unwrap(),
            0
        );
        master.write_all(&[1u8; 20]).unwrap();
        master.flush().unwrap();
        let quiet = Duration::from_millis(200);
        assert_eq!(wait_quiet(&mut t, &mut buf, quiet, 116).unwrap(), 20);
    }
}
