//! Device protocols of tspose, free of IPC: the Leica GeoCOM client and tracking session,
//! the binary `0x68` family of two-axis inclinometers (Rion HCA726-class), the Leica
//! Nivel210/220 ASCII protocol, the axis mapping of a tilt sensor onto the paper's (η, θ),
//! the [`TiltDriver`] trait both inclinometer drivers implement, byte-stream framers that
//! resynchronise after garbage, and serial and TCP transports. Drivers report raw times (host
//! receive time, device time where there is one); mapping them is the caller's job.
//!
//! Parsers never panic on any input: every field is checked, every error is a value.

pub mod geocom;
pub mod hca;
pub mod mapping;
pub mod nivel;
pub mod ratelog;
pub mod sync;
pub mod tilt;
pub mod transport;

pub use mapping::{AxisMapping, AxisSource};
pub use ratelog::RateLimitedLog;
pub use sync::SyncCounter;
pub use tilt::{TiltDriver, TiltReading};
pub use transport::{LinkConfig, SerialTransport, TcpTransport, Transport, TransportError};
pub use tspose_time::monotonic_ns;

/// Longest wait of one driver step (a GeoCOM session's step, an inclinometer reading) for a
/// request that is not due yet: a caller's stop flag is checked between steps.
pub const MAX_STEP_WAIT: std::time::Duration = std::time::Duration::from_millis(20);

/// Sleeps towards `due_ns` (CLOCK_MONOTONIC), at most [`MAX_STEP_WAIT`]; whether it is due.
pub fn wait_due(due_ns: u64) -> bool {
    let now = monotonic_ns();
    if now < due_ns {
        std::thread::sleep(std::time::Duration::from_nanos(due_ns - now).min(MAX_STEP_WAIT));
    }
    monotonic_ns() >= due_ns
}

/// Serial rates a link may be configured with (8N1).
pub const STANDARD_BAUDS: [u32; 8] = [1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200];

/// Nanoseconds `n` bytes take on a serial line at `baud` (10 bits a byte: start, 8 data, stop).
pub fn wire_time_ns(n: usize, baud: u32) -> u64 {
    if baud == 0 {
        return 0;
    }
    (n as u64).saturating_mul(10_000_000_000) / u64::from(baud)
}

#[cfg(test)]
mod tests {
    #[test]
    fn wire_time() {
        // A 70-character GeoCOM reply at 19200 baud: ~36 ms.
        assert_eq!(super::wire_time_ns(70, 19200) / 1_000_000, 36);
        assert_eq!(super::wire_time_ns(10, 0), 0);
    }
}
