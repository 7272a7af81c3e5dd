//! Warnings at a bounded rate: the first at once, then at most one per interval with the
//! number of occurrences folded into it.

use std::fmt::Display;

#[derive(Debug, Clone)]
pub struct RateLimitedLog {
    what: &'static str,
    interval_ns: u64,
    last_ns: Option<u64>,
    suppressed: u64,
    /// Warnings actually written (for tests of the bound).
    pub emitted: u64,
}

impl RateLimitedLog {
    pub fn new(what: &'static str, interval_ns: u64) -> Self {
        Self {
            what,
            interval_ns,
            last_ns: None,
            suppressed: 0,
            emitted: 0,
        }
    }

    /// One per second.
    pub fn per_second(what: &'static str) -> Self {
        Self::new(what, 1_000_000_000)
    }

    /// Records one occurrence; writes a warning if the interval has passed.
    pub fn warn(&mut self, now_ns: u64, message: impl Display) {
        let due = self
            .last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= self.interval_ns);
        if due {
            if self.suppressed > 0 {
                tracing::warn!(
                    "{}: {message} (and {} more since the last report)",
                    self.what,
                    self.suppressed
                );
            } else {
                tracing::warn!("{}: {message}", self.what);
            }
            self.last_ns = Some(now_ns);
            self.suppressed = 0;
            self.emitted += 1;
        } else {
            self.suppressed += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn bounded() {
        let mut l = super::RateLimitedLog::new("x", 1_000);
        for t in 0..10_000 {
            l.warn(t, "bad");
        }
        assert_eq!(l.emitted, 10);
    }
}
