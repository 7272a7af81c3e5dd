//! Host clocks: CLOCK_MONOTONIC for every timestamp, CPU clocks for accounting.

use rustix::time::{ClockId, clock_gettime};

fn read(clock: ClockId) -> u64 {
    let ts = clock_gettime(clock);
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// CLOCK_MONOTONIC in nanoseconds: the time base of every message.
pub fn monotonic_ns() -> u64 {
    read(ClockId::Monotonic)
}

/// CPU time of the calling thread.
pub fn thread_cpu_ns() -> u64 {
    read(ClockId::ThreadCPUTime)
}

/// CPU time of the whole process.
pub fn process_cpu_ns() -> u64 {
    read(ClockId::ProcessCPUTime)
}

/// Wall-clock (UNIX epoch) nanoseconds, for log times of recordings only.
pub fn realtime_ns() -> u64 {
    read(ClockId::Realtime)
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_advances() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(a > 0 && b >= a);
        assert!(super::process_cpu_ns() > 0);
        assert!(super::realtime_ns() > 1_600_000_000_000_000_000);
    }
}
