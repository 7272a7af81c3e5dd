//! Predictive wake-up (`wait = "predictive"` on a `[[service]]` entry): the runtime learns the
//! period and phase of the input that paces a service, sleeps until shortly before its next
//! expected sample, then polls for it until it arrives or a budget passes, and falls back to
//! the event wait. The lead and the budget follow the arrivals' measured jitter.

use serde::{Deserialize, Serialize};

/// How a service waits for its inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaitMode {
    /// Sleep in the WaitSet until an input's event arrives.
    #[default]
    Event,
    /// Sleep until shortly before the paced input's next sample is expected, then poll.
    Predictive,
}

/// Timer slack of this thread down to 1 µs (from 50), so that sleeping until a window's start
/// ends on time.
pub fn sharpen_timers() {
    if let Err(e) = rustix::thread::set_current_timer_slack(std::num::NonZeroU64::new(1_000)) {
        tracing::warn!("timer slack not set: {e}");
    }
}

/// What the predictive wait did over a run (logged when the service stops).
#[derive(Debug, Default)]
pub struct Tally {
    /// Paced samples taken while polling, and through an event outside any window.
    pub polled: u64,
    pub woken: u64,
    /// Of `woken`: before the window the loop waited for, within it (the loop was off the
    /// CPU), after it, or with no window.
    pub early: u64,
    pub in_window: u64,
    pub late: u64,
    pub unpredicted: u64,
    /// Time spent in polling windows.
    pub polling_ns: u64,
    since_ns: Option<u64>,
}

impl Tally {
    /// A paced sample came through an event at `t_ns`, outside polling; `window`: the one the
    /// loop was waiting for.
    pub fn woken(&mut self, t_ns: u64, window: Option<PollWindow>) {
        self.woken += 1;
        match window {
            None => self.unpredicted += 1,
            Some(w) if t_ns < w.start_ns => self.early += 1,
            Some(w) if t_ns <= w.end_ns => self.in_window += 1,
            Some(_) => self.late += 1,
        }
    }

    /// Whether a window opened now.
    pub fn polling(&mut self, polling: bool, now_ns: u64) -> bool {
        match (polling, self.since_ns) {
            (true, None) => {
                self.since_ns = Some(now_ns);
                return true;
            }
            (false, Some(t)) => {
                self.polling_ns += now_ns.saturating_sub(t);
                self.since_ns = None;
            }
            _ => {}
        }
        false
    }
}

/// Below this, the time to a window is waited with `ppoll` (the WaitSet's epoll rounds up to
/// milliseconds).
pub const PRECISE_SLEEP_NS: u64 = 1_500_000;

/// Arrivals kept for the fit of the period, phase and spread.
const RING: usize = 64;
/// Intervals seen before a prediction is trusted.
const MIN_INTERVALS: usize = 8;
/// An interval longer than this many periods restarts the learning.
const MAX_PERIODS_PER_INTERVAL: f64 = 8.0;
/// Windows in a row without a sample before the predictor waits for a new arrival.
const MAX_MISSES: i64 = 3;
/// Polling starts this long before the earliest arrival the fit allows, and goes on this long
/// after the latest.
const MARGIN_NS: f64 = 30_000.0;
/// An arrival seen through an event was there up to a wake-up earlier (on a virtual machine's
/// idle core, tens of µs).
const EVENT_WAKE_NS: f64 = 60_000.0;

/// The learned period and phase of one input's arrivals: a line fitted through the last
/// [`RING`] arrival times (period, phase), and their spread about it (window).
#[derive(Debug, Clone, Default)]
pub struct ArrivalPredictor {
    /// (period index, arrival ns) of the recent arrivals, oldest first.
    ring: std::collections::VecDeque<(i64, u64)>,
    fit: Option<Fit>,
    /// Arrivals in a row off the fitted grid (ignored, until they are too many).
    off_grid: u32,
}

/// Arrivals in a row off the grid that make the predictor learn anew (fewer are a stall's
/// delayed samples, and a catch-up burst).
const MAX_OFF_GRID: u32 = 3;

#[derive(Debug, Clone, Copy)]
struct Fit {
    /// Arrival of period index 0 (ns, relative to `origin_ns`) and the period.
    intercept_ns: f64,
    period_ns: f64,
    origin_ns: u64,
    /// Residuals' range: earliest and latest arrival about the line.
    early_ns: f64,
    late_ns: f64,
}

impl Fit {
    fn at(&self, index: i64) -> f64 {
        self.origin_ns as f64 + self.intercept_ns + self.period_ns * index as f64
    }
}

/// When to poll for the next sample: from `start_ns` until `end_ns`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PollWindow {
    pub start_ns: u64,
    pub expected_ns: u64,
    pub end_ns: u64,
}

impl ArrivalPredictor {
    /// A sample was there at `t_ns`; `polled`: seen by polling (its arrival measured to the
    /// poll's resolution) rather than through an event.
    pub fn arrived(&mut self, t_ns: u64, polled: bool) {
        let t_ns = if polled {
            t_ns
        } else {
            t_ns.saturating_sub(EVENT_WAKE_NS as u64)
        };
        let Some(&(last_index, last_ns)) = self.ring.back() else {
            self.ring.push_back((0, t_ns));
            return;
        };
        if let Some(f) = self.fit {
            // Against the fitted grid: on it within a quarter period, in a later period.
            let index = ((t_ns as f64 - f.at(0)) / f.period_ns).round() as i64;
            let on_grid = (t_ns as f64 - f.at(index)).abs() <= 0.25 * f.period_ns;
            let gap = index - last_index;
            if on_grid && (1..=MAX_PERIODS_PER_INTERVAL as i64).contains(&gap) {
                self.off_grid = 0;
                self.push(index, t_ns);
                return;
            }
            // Past a pause the stream starts anew; off the grid, a few are a stall's stragglers.
            self.off_grid += 1;
            if gap <= MAX_PERIODS_PER_INTERVAL as i64 && self.off_grid < MAX_OFF_GRID {
                return;
            }
            self.off_grid = 0;
            self.ring.clear();
            self.fit = None;
            self.ring.push_back((0, t_ns));
            return;
        }
        let dt = t_ns.saturating_sub(last_ns) as f64;
        let period = match (self.fit, self.ring.front()) {
            (Some(f), _) => f.period_ns,
            (None, Some(&(first_index, first_ns))) if last_index > first_index => {
                (last_ns - first_ns) as f64 / (last_index - first_index) as f64
            }
            _ => dt,
        };
        let mut ratio = dt / period.max(1.0);
        let mut last_index = last_index;
        // The period so far was a multiple of the true one (samples were missing): re-index.
        let k = (1.0 / ratio).round();
        if (2.0..=MAX_PERIODS_PER_INTERVAL).contains(&k) && (k * ratio - 1.0).abs() <= 0.25 {
            let n0 = self.ring.front().map_or(0, |r| r.0);
            for r in &mut self.ring {
                r.0 = n0 + (r.0 - n0) * k as i64;
            }
            last_index = n0 + (last_index - n0) * k as i64;
            self.fit = None;
            ratio *= k;
        }
        let periods = ratio.round();
        // A whole number of periods (samples may be missing), within a quarter period.
        if !(1.0..=MAX_PERIODS_PER_INTERVAL).contains(&periods) || (ratio - periods).abs() > 0.25 {
            self.ring.clear();
            self.fit = None;
            self.ring.push_back((0, t_ns));
            return;
        }
        self.push(last_index + periods as i64, t_ns);
    }

    fn push(&mut self, index: i64, t_ns: u64) {
        self.ring.push_back((index, t_ns));
        if self.ring.len() > RING {
            self.ring.pop_front();
        }
        if self.ring.len() > MIN_INTERVALS {
            self.fit = self.fitted();
        }
    }

    /// Least squares t = a + P·n over the ring, and the residuals' range.
    fn fitted(&self) -> Option<Fit> {
        let (n0, origin_ns) = *self.ring.front()?;
        let m = self.ring.len() as f64;
        let pts = || {
            self.ring
                .iter()
                .map(|&(n, t)| ((n - n0) as f64, (t - origin_ns) as f64))
        };
        let (sx, sy) = pts().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
        let (mx, my) = (sx / m, sy / m);
        let (sxx, sxy) = pts().fold((0.0, 0.0), |(a, b), (x, y)| {
            (a + (x - mx) * (x - mx), b + (x - mx) * (y - my))
        });
        if sxx <= 0.0 {
            return None;
        }
        let period_ns = sxy / sxx;
        let intercept_ns = my - period_ns * mx - period_ns * n0 as f64;
        let (mut early_ns, mut late_ns) = (f64::INFINITY, f64::NEG_INFINITY);
        for (x, y) in pts() {
            let r = y - (my + period_ns * (x - mx));
            early_ns = early_ns.min(r);
            late_ns = late_ns.max(r);
        }
        (period_ns > 0.0).then_some(Fit {
            intercept_ns,
            period_ns,
            origin_ns,
            early_ns,
            late_ns,
        })
    }

    pub fn period_ns(&self) -> Option<f64> {
        self.fit.map(|f| f.period_ns)
    }

    /// The arrivals' spread about the fitted line (latest − earliest).
    pub fn spread_ns(&self) -> Option<f64> {
        self.fit.map(|f| f.late_ns - f.early_ns)
    }

    /// The window of the next sample expected to end after `now_ns`; `None` while learning, or
    /// after several windows in a row passed without a sample.
    pub fn window(&self, now_ns: u64) -> Option<PollWindow> {
        let f = self.fit?;
        let &(last_index, _) = self.ring.back()?;
        let spread = f.late_ns - f.early_ns;
        // Windows longer than half a period would poll more than they sleep.
        if spread + 2.0 * MARGIN_NS > 0.5 * f.period_ns {
            return None;
        }
        let end_of = |i: i64| f.at(i) + f.late_ns + MARGIN_NS;
        let mut index = last_index + 1;
        let behind = ((now_ns as f64 - end_of(index)) / f.period_ns).floor();
        if behind >= 0.0 {
            index += behind as i64 + 1;
        }
        if index - last_index > MAX_MISSES + 1 {
            return None;
        }
        let expected = f.at(index);
        Some(PollWindow {
            start_ns: (expected + f.early_ns - MARGIN_NS).max(0.0) as u64,
            expected_ns: expected.max(0.0) as u64,
            end_ns: end_of(index).max(0.0) as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const P: u64 = 10_000_000;
    const T0: u64 = 1_000_000_000;

    fn learned(jitter: impl Fn(u64) -> i64, n: u64) -> ArrivalPredictor {
        let mut p = ArrivalPredictor::default();
        for i in 0..n {
            p.arrived((T0 + i * P).saturating_add_signed(jitter(i)), true);
        }
        p
    }

    #[test]
    fn learns_period_phase_and_spread() {
        // Arrivals alternate between two offsets from a 10 ms grid.
        let p = learned(|i| if i % 2 == 0 { 100_000 } else { 600_000 }, 80);
        assert!((p.period_ns().unwrap() - P as f64).abs() < 5_000.0, "{p:?}");
        let last = T0 + 79 * P + 600_000;
        let w = p.window(last + 1_000).unwrap();
        // The window covers both offsets of the next period, and little more.
        assert!(
            w.start_ns <= T0 + 80 * P + 100_000 && w.end_ns >= T0 + 80 * P + 600_000,
            "{w:?}"
        );
        assert!(w.end_ns - w.start_ns < 700_000, "{w:?}");
    }

    #[test]
    fn the_first_interval_does_not_fix_a_harmonic() {
        // A start-up interval of 4 ms, then 10 ms.
        let mut p = ArrivalPredictor::default();
        p.arrived(T0, false);
        for i in 0..30 {
            p.arrived(T0 + 4_000_000 + i * P, false);
        }
        assert!((p.period_ns().unwrap() - P as f64).abs() < 1_000.0, "{p:?}");
    }

    #[test]
    fn no_prediction_while_learning_or_after_misses() {
        let p = learned(|_| 0, 5);
        assert_eq!(p.window(T0 + 5 * P), None);
        let p = learned(|_| 0, 20);
        let last = T0 + 19 * P;
        // A missed window moves on to the next period, then the predictor gives up.
        let w = p.window(last + P + P / 2).unwrap();
        assert!(w.expected_ns.abs_diff(last + 2 * P) < 1_000, "{w:?}");
        assert_eq!(p.window(last + 10 * P), None);
    }

    #[test]
    fn windows_never_exceed_half_a_period() {
        for scale in [100_000, 300_000, 600_000, 900_000] {
            let p = learned(|i| ((i * 7919) % 11) as i64 * scale, 60);
            for k in 0..40 {
                if let Some(w) = p.window(T0 + 59 * P + k * P / 4) {
                    assert!(w.end_ns - w.start_ns <= P / 2, "{w:?}");
                }
            }
        }
    }

    #[test]
    fn an_arrival_off_the_grid_keeps_the_learning() {
        // A stall delays one sample by 0.45 P and the next comes in the same period; then
        // the grid goes on.
        let mut p = learned(|_| 0, 20);
        p.arrived(T0 + 20 * P + 45 * P / 100, true);
        p.arrived(T0 + 20 * P + 47 * P / 100, true);
        p.arrived(T0 + 21 * P, true);
        assert!((p.period_ns().unwrap() - P as f64).abs() < 1_000.0, "{p:?}");
        let w = p.window(T0 + 21 * P + 1_000).unwrap();
        assert!(w.expected_ns.abs_diff(T0 + 22 * P) < 1_000, "{w:?}");
        assert!(w.end_ns - w.start_ns < P / 10, "{w:?}");
    }

    #[test]
    fn a_new_phase_is_learned_after_a_few_arrivals_off_the_old_grid() {
        let mut p = learned(|_| 0, 20);
        for i in 20..60 {
            p.arrived(T0 + i * P + P / 2, true);
        }
        let w = p.window(T0 + 59 * P + P / 2 + 1_000).unwrap();
        assert!(w.expected_ns.abs_diff(T0 + 60 * P + P / 2) < 1_000, "{w:?}");
    }

    #[test]
    fn a_pause_restarts_the_learning() {
        let mut p = learned(|_| 0, 20);
        p.arrived(T0 + 19 * P + 60 * P, true);
        assert_eq!(p.period_ns(), None);
    }

    proptest! {
        /// Dropped samples (gaps of whole periods) neither break the period nor the window.
        #[test]
        fn dropped_samples_keep_the_period(drop_every in 3u64..20, jitter_us in 0i64..100) {
            let mut p = ArrivalPredictor::default();
            for i in 0..200u64 {
                if i % drop_every == 1 { continue; }
                let j = if i % 3 == 0 { jitter_us * 1000 } else { -jitter_us * 1000 };
                p.arrived((T0 + i * P).saturating_add_signed(j), true);
            }
            let period = p.period_ns().unwrap();
            prop_assert!((period - P as f64).abs() < 5_000.0, "{}", period);
            let w = p.window(T0 + 199 * P + 200_000).unwrap();
            let next = T0 + 200 * P;
            prop_assert!(w.start_ns <= next - jitter_us as u64 * 1000 && w.end_ns >= next + jitter_us as u64 * 1000, "{:?}", w);
        }
    }
}
