//! Host clock and the mapping of a device clock onto it.

use std::collections::VecDeque;

pub use tspose_time::monotonic_ns;

/// Maps a device's own clock onto host time from (device time, host receive time) pairs.
/// Kept behind a trait so that an offset-and-drift estimator can replace the simple one.
pub trait ClockMap: Send {
    /// One pair: the device stamped `device_ns`, the host received it at `host_receive_ns`.
    /// Returns true when the mapping re-locked (first pair, or a jump of the device clock).
    fn observe(&mut self, device_ns: i64, host_receive_ns: u64) -> bool;
    /// The host time of device time `device_ns`, once at least one pair was seen.
    fn to_host_ns(&self, device_ns: i64) -> Option<u64>;
}

/// Offset only: the minimum of (host receive − device time) over the last `window` pairs
/// (the least-delayed sample bounds the transport delay best). A jump larger than
/// `relock_ns` (device clock reset, reconnect to another instrument) restarts the window.
#[derive(Debug, Clone)]
pub struct MinDelayOffset {
    window: usize,
    relock_ns: i64,
    offsets: VecDeque<i64>,
    min: Option<i64>,
}

impl MinDelayOffset {
    pub fn new(window: usize, relock_ns: i64) -> Self {
        Self {
            window: window.max(1),
            relock_ns: relock_ns.max(1),
            offsets: VecDeque::new(),
            min: None,
        }
    }

    /// The current offset estimate (host − device), ns.
    pub fn offset_ns(&self) -> Option<i64> {
        self.min
    }
}

impl Default for MinDelayOffset {
    fn default() -> Self {
        Self::new(200, 1_000_000_000)
    }
}

impl ClockMap for MinDelayOffset {
    fn observe(&mut self, device_ns: i64, host_receive_ns: u64) -> bool {
        let offset = (host_receive_ns as i64).saturating_sub(device_ns);
        let relocked = match self.min {
            None => true,
            Some(m) => (offset - m).abs() > self.relock_ns,
        };
        if relocked {
            self.offsets.clear();
        }
        self.offsets.push_back(offset);
        while self.offsets.len() > self.window {
            self.offsets.pop_front();
        }
        self.min = self.offsets.iter().copied().min();
        relocked
    }

    fn to_host_ns(&self, device_ns: i64) -> Option<u64> {
        let t = device_ns.checked_add(self.min?)?;
        u64::try_from(t).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimum_delay_wins_and_jumps_relock() {
        let mut m = MinDelayOffset::new(4, 1_000_000_000);
        assert!(m.observe(1_000, 5_000_000_000 + 1_000 + 30_000));
        assert!(!m.observe(2_000, 5_000_000_000 + 2_000 + 10_000));
        assert!(!m.observe(3_000, 5_000_000_000 + 3_000 + 20_000));
        assert_eq!(m.offset_ns(), Some(5_000_010_000));
        assert_eq!(m.to_host_ns(10_000), Some(5_000_020_000));
        // The window forgets old pairs.
        for k in 0..4i64 {
            m.observe(10_000 + k, 5_000_000_000 + 10_000 + k as u64 + 50_000);
        }
        assert_eq!(m.offset_ns(), Some(5_000_050_000));
        // A reset of the device clock re-locks.
        assert!(m.observe(0, 9_000_000_000));
        assert_eq!(m.offset_ns(), Some(9_000_000_000));
        assert_eq!(MinDelayOffset::default().to_host_ns(5), None);
    }
}
