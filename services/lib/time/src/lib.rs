//! Time in tspose: [`host`] reads the host's clocks (CLOCK_MONOTONIC nanoseconds are the time
//! base of every message), [`mapping`] maps a device's own clock onto it.

pub mod host;
pub mod mapping;

pub use host::{monotonic_ns, process_cpu_ns, realtime_ns, thread_cpu_ns};
pub use mapping::{ClockConfig, ClockMapper, Mapped};
