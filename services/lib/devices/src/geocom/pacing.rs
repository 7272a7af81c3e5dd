//! Pacing of a polled measurement: TMC_GetFullMeas answers the newest measurement, so asking
//! again before the instrument has a new one only returns it again (a repeat, same DistTime).
//! The instrument's period is estimated from the DistTime steps of recent new measurements;
//! after each reply the next request waits until shortly before the next measurement is due.

use std::collections::VecDeque;

/// DistTime steps kept for the period estimate.
pub const PERIOD_WINDOW: usize = 16;
/// Steps longer than this (ms) are gaps (lock lost, instrument busy), not the period.
const MAX_PERIOD_MS: i64 = 10_000;
/// Back-off after a repeat while the period is unknown.
pub const UNKNOWN_PERIOD_BACKOFF_NS: u64 = 5_000_000;
/// Shortest margin before the expected measurement.
const MIN_MARGIN_NS: u64 = 2_000_000;

/// What one measurement reply is, against the previous one delivered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Freshness {
    /// The first measurement of the session.
    First,
    /// A new measurement, `step_ms` of the instrument's clock after the previous one
    /// (≤ 0 when its clock went back: restarted).
    New { step_ms: i64 },
    /// The same measurement again.
    Repeat,
}

/// Repeat detection: the same DistTime as the previous measurement is the same measurement.
pub fn freshness(previous_ms: Option<i64>, dist_time_ms: i64) -> Freshness {
    match previous_ms {
        None => Freshness::First,
        Some(p) if p == dist_time_ms => Freshness::Repeat,
        Some(p) => Freshness::New {
            step_ms: dist_time_ms.saturating_sub(p),
        },
    }
}

/// The median of the steps (ms), ignoring impossible ones (≤ 0 or longer than 10 s); `None`
/// without any. Missed measurements give multiples of the period: the median ignores a
/// minority of them.
pub fn median_period_ms(steps_ms: impl IntoIterator<Item = i64>) -> Option<f64> {
    let mut v: Vec<i64> = steps_ms
        .into_iter()
        .filter(|s| (1..=MAX_PERIOD_MS).contains(s))
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_unstable();
    let n = v.len();
    let mid = |i: usize| v.get(i).copied().unwrap_or(0) as f64;
    Some(if n % 2 == 1 {
        mid(n / 2)
    } else {
        0.5 * (mid(n / 2 - 1) + mid(n / 2))
    })
}

/// Margin before the expected measurement: max(10 % of the period, 2 ms).
pub fn margin_ns(period_ns: u64) -> u64 {
    (period_ns / 10).max(MIN_MARGIN_NS)
}

/// When to send the next request. `anchor_ns`: when the request that first returned the
/// newest measurement was sent (its phase in the instrument's cycle); `repeat`: the reply
/// just received was a repeat. The next measurement is expected one period after the anchor;
/// ask a margin before that. Once that instant has passed: at once after a new measurement
/// (a slow link is behind), one margin later after a repeat. Unknown period: at once after a
/// new measurement, a short back-off after a repeat.
pub fn next_request_ns(now_ns: u64, anchor_ns: u64, period_ns: Option<u64>, repeat: bool) -> u64 {
    let Some(period_ns) = period_ns.filter(|&p| p > 0) else {
        return if repeat {
            now_ns + UNKNOWN_PERIOD_BACKOFF_NS
        } else {
            now_ns
        };
    };
    let margin = margin_ns(period_ns);
    let target = (anchor_ns + period_ns).saturating_sub(margin);
    if target > now_ns {
        target.min(now_ns + period_ns)
    } else if repeat {
        now_ns + margin
    } else {
        now_ns
    }
}

/// The pacing state of one session (pure: every time is passed in).
#[derive(Debug, Clone, Default)]
pub struct Pacer {
    previous_ms: Option<i64>,
    steps_ms: VecDeque<i64>,
    anchor_ns: u64,
    next_request_ns: u64,
}

impl Pacer {
    /// A measurement reply with `dist_time_ms`, its request sent at `sent_ns`, at `now_ns`.
    pub fn reply(&mut self, dist_time_ms: i64, sent_ns: u64, now_ns: u64) -> Freshness {
        let f = freshness(self.previous_ms, dist_time_ms);
        match f {
            Freshness::Repeat => {}
            Freshness::First => self.anchor_ns = sent_ns,
            Freshness::New { step_ms } => {
                self.anchor_ns = sent_ns;
                if step_ms <= 0 {
                    // The instrument's clock restarted: its old steps say nothing.
                    self.steps_ms.clear();
                } else {
                    self.steps_ms.push_back(step_ms);
                    while self.steps_ms.len() > PERIOD_WINDOW {
                        self.steps_ms.pop_front();
                    }
                }
            }
        }
        self.previous_ms = Some(dist_time_ms);
        self.next_request_ns =
            next_request_ns(now_ns, self.anchor_ns, self.period_ns(), f == Freshness::Repeat);
        f
    }

    /// A reply without a measurement (busy, error): ask again after the short back-off.
    pub fn no_measurement(&mut self, now_ns: u64) {
        self.next_request_ns = now_ns + UNKNOWN_PERIOD_BACKOFF_NS;
    }

    /// The estimated measurement period of the instrument.
    pub fn period_ns(&self) -> Option<u64> {
        median_period_ms(self.steps_ms.iter().copied()).map(|ms| (ms * 1e6) as u64)
    }

    /// When the next request is due.
    pub fn next_request_at_ns(&self) -> u64 {
        self.next_request_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn repeats_are_the_same_dist_time() {
        assert_eq!(freshness(None, 5), Freshness::First);
        assert_eq!(freshness(Some(5), 5), Freshness::Repeat);
        assert_eq!(freshness(Some(5), 55), Freshness::New { step_ms: 50 });
        assert_eq!(freshness(Some(55), 5), Freshness::New { step_ms: -50 });
    }

    #[test]
    fn period_is_the_median_step() {
        assert_eq!(median_period_ms([]), None);
        assert_eq!(median_period_ms([0, -3, 20_000]), None);
        // Missed measurements (100) and a gap (20 s) do not move it.
        assert_eq!(median_period_ms([50, 50, 100, 50, 20_000, 49, 51]), Some(50.0));
        assert_eq!(median_period_ms([40, 60]), Some(50.0));
    }

    #[test]
    fn next_request_waits_for_the_next_measurement() {
        let p = Some(50 * MS);
        assert_eq!(margin_ns(50 * MS), 5 * MS);
        assert_eq!(margin_ns(10 * MS), 2 * MS);
        // Anchor at 1000 ms: the next measurement is due at 1050, ask at 1045.
        assert_eq!(next_request_ns(1001 * MS, 1000 * MS, p, true), 1045 * MS);
        assert_eq!(next_request_ns(1001 * MS, 1000 * MS, p, false), 1045 * MS);
        // Past that instant: a repeat waits a margin, a new measurement asks at once.
        assert_eq!(next_request_ns(1046 * MS, 1000 * MS, p, true), 1051 * MS);
        assert_eq!(next_request_ns(1046 * MS, 1000 * MS, p, false), 1046 * MS);
        // Never more than one period ahead (an anchor in the future).
        assert_eq!(next_request_ns(1000 * MS, 2000 * MS, p, true), 1050 * MS);
        // Period unknown.
        assert_eq!(next_request_ns(7 * MS, 0, None, true), 12 * MS);
        assert_eq!(next_request_ns(7 * MS, 0, None, false), 7 * MS);
    }

    #[test]
    fn pacer_against_an_instrument_measuring_every_50_ms() {
        // Instant replies; measurement k is available from 50·k ms.
        let mut pacer = Pacer::default();
        let (mut now, mut calls, mut new) = (3 * MS, 0u64, 0u64);
        while now < 2000 * MS {
            let dist_time_ms = (now / MS / 50 * 50) as i64;
            calls += 1;
            if pacer.reply(dist_time_ms, now, now) != Freshness::Repeat {
                new += 1;
            }
            now = pacer.next_request_at_ns().max(now + 1000);
        }
        assert_eq!(pacer.period_ns(), Some(50 * MS));
        assert!(new >= 39, "{new}");
        assert!(calls <= 3 * new, "{calls} calls for {new} measurements");
        // Clock restart: steps forgotten.
        pacer.reply(0, now, now);
        assert_eq!(pacer.period_ns(), None);
    }
}
