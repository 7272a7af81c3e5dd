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

/// Wall-clock (UNIX epoch) nanoseconds: log times of recordings, and the only time that
/// means something on another host.
pub fn realtime_ns() -> u64 {
    read(ClockId::Realtime)
}

/// How often [`WallClock`] measures the wall-clock offset again (NTP slews the wall clock).
const WALL_OFFSET_REFRESH_NS: u64 = 1_000_000_000;

/// Maps host monotonic times onto the wall clock and back: the offset (wall − monotonic),
/// measured as the tightest of a few monotonic-bracketed wall-clock readings (≈ 0.1 µs) and
/// measured again every second.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    offset_ns: i128,
    measured_ns: u64,
}

/// The wall-clock offset (wall − monotonic) in ns, and the monotonic time it was read at.
pub fn wall_offset_ns() -> (i128, u64) {
    let mut best = (u64::MAX, 0i128, 0u64);
    for _ in 0..5 {
        let a = monotonic_ns();
        let w = realtime_ns();
        let b = monotonic_ns();
        let width = b.saturating_sub(a);
        if width < best.0 {
            let mid = a + width / 2;
            best = (width, w as i128 - mid as i128, mid);
        }
    }
    (best.1, best.2)
}

impl WallClock {
    pub fn new() -> Self {
        let (offset_ns, measured_ns) = wall_offset_ns();
        Self {
            offset_ns,
            measured_ns,
        }
    }

    /// Measures the offset again when it is older than a second.
    pub fn refresh(&mut self) {
        if monotonic_ns().saturating_sub(self.measured_ns) >= WALL_OFFSET_REFRESH_NS {
            *self = Self::new();
        }
    }

    /// wall − monotonic, ns.
    pub fn offset_ns(&self) -> i128 {
        self.offset_ns
    }

    /// The wall-clock time of a host monotonic time.
    pub fn wall_ns(&self, monotonic_ns: u64) -> u64 {
        (monotonic_ns as i128 + self.offset_ns).clamp(0, u64::MAX as i128) as u64
    }

    /// The host monotonic time of a wall-clock time.
    pub fn monotonic_ns_of(&self, wall_ns: u64) -> u64 {
        (wall_ns as i128 - self.offset_ns).clamp(0, u64::MAX as i128) as u64
    }

    pub fn now_wall_ns(&self) -> u64 {
        realtime_ns()
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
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

    #[test]
    fn wall_clock_round_trips_and_agrees_with_the_clocks() {
        let c = super::WallClock::new();
        let mono = super::monotonic_ns();
        let wall = c.wall_ns(mono);
        assert_eq!(c.monotonic_ns_of(wall), mono);
        // Within a millisecond of a direct reading (the offset itself is ≈ 0.1 µs).
        let direct = super::realtime_ns() as i128 - wall as i128;
        assert!((0..1_000_000).contains(&direct), "{direct}");
    }
}
