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

/// Reads and drops whatever is arriving: returns at once when the link is idle, else waits
/// until it has been quiet for `quiet` (the tail of a stale reply must not be taken for the
/// next one). Returns the number of bytes dropped.
pub fn discard_stale(t: &mut dyn Transport, buf: &mut [u8], quiet: Duration) -> io::Result<usize> {
    let mut total = 0;
    let mut timeout = Duration::ZERO;
    loop {
        let n = t.read(buf, timeout)?;
        if n == 0 {
            return Ok(total);
        }
        total += n;
        timeout = quiet;
    }
}

/// Reads and drops everything until the link has been silent for `quiet` (after a timeout:
/// a late reply must not be taken for the answer to the next request).
pub fn wait_quiet(t: &mut dyn Transport, buf: &mut [u8], quiet: Duration) -> io::Result<usize> {
    let mut total = 0;
    loop {
        let n = t.read(buf, quiet)?;
        if n == 0 {
            return Ok(total);
        }
        total += n;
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
}
