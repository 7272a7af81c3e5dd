//! Error counting of a byte stream: one error per corrupted stretch. The first bad byte,
//! frame or line after good data counts; further failures until the next good frame belong
//! to the same stretch (garbage that happens to look like a frame start is not counted
//! twice). Every failure is still tallied in `failures`.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncCounter {
    in_sync: bool,
    /// Corrupted stretches (what a service reports as device errors).
    pub errors: u64,
    /// Individual failures (frames rejected, garbage runs skipped).
    pub failures: u64,
    /// Good frames.
    pub good: u64,
}

impl Default for SyncCounter {
    fn default() -> Self {
        Self {
            in_sync: true,
            errors: 0,
            failures: 0,
            good: 0,
        }
    }
}

impl SyncCounter {
    /// A failure; returns true when it starts a new corrupted stretch (counted as an error).
    pub fn failure(&mut self) -> bool {
        self.failures += 1;
        if self.in_sync {
            self.in_sync = false;
            self.errors += 1;
            true
        } else {
            false
        }
    }

    pub fn good(&mut self) {
        self.in_sync = true;
        self.good += 1;
    }

    /// Back to "in sync" without a good frame (after a timeout was counted on its own).
    pub fn reset(&mut self) {
        self.in_sync = true;
    }

    pub fn in_sync(&self) -> bool {
        self.in_sync
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn stretches() {
        let mut s = super::SyncCounter::default();
        assert!(s.failure());
        assert!(!s.failure());
        s.good();
        assert!(s.failure());
        assert_eq!((s.errors, s.failures, s.good), (2, 3, 1));
    }
}
