//! Time in tspose: [`host`] reads the host's clocks (CLOCK_MONOTONIC nanoseconds are the time
//! base of every message), [`mapping`] maps a device's own clock onto it.

pub mod host;
pub mod mapping;

pub use host::{WallClock, monotonic_ns, process_cpu_ns, realtime_ns, thread_cpu_ns, wall_offset_ns};
pub use mapping::{ClockConfig, ClockMapper, Mapped};
