//! Mapping a device's clock onto host CLOCK_MONOTONIC.
//!
//! Each sample gives a pair (device time d, host receive time h) with
//! `h = T(d) + L + j`, where `T(d) = a + b·d` is the host time of the device instant, `L` the
//! link's minimum delay (configured: no filter can see it) and `j ≥ 0` the jitter. The lower
//! envelope of the points is `T(d) + L`; the estimator is the line below every point of a
//! sliding window that minimises the summed vertical gap (the linear-programming clock-skew
//! estimator): an edge of the window's lower convex hull, the one spanning the window's mean
//! device time. Device clock resets and impossible points (earlier than the envelope allows)
//! are detected; after a reset the mapping re-locks from new samples and says so.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// How a device's samples get their host time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockConfig {
    /// The device stamps its samples with its own clock.
    pub device_clock: bool,
    /// Minimum delay from the device instant to host reception (measurement latency +
    /// minimum transport time), ms. For devices without a clock: the latency subtracted from
    /// the receive time.
    pub min_delay_ms: f64,
    /// Sliding window of samples used for the fit.
    pub window_s: f64,
    /// A sample off the current mapping by more than this is a reset (or a wild outlier).
    pub reset_threshold_ms: f64,
    /// Samples needed before the mapping is trusted (also after a re-lock).
    pub min_samples: usize,
    /// Largest plausible rate error of the device clock (crystal oscillators: tens of ppm).
    pub max_drift_ppm: f64,
    /// Once locked, a change of the fitted line (a lower delay seen) reaches the mapped times
    /// at most this fast, as NTP slews: a track fed the times sees a rate, not a jump.
    pub slew_ppm: f64,
    /// A change larger than this is applied at once (the line was wrong, not refined).
    pub step_threshold_ms: f64,
}

impl Default for ClockConfig {
    fn default() -> Self {
        Self {
            device_clock: false,
            min_delay_ms: 0.0,
            window_s: 30.0,
            reset_threshold_ms: 500.0,
            min_samples: 8,
            max_drift_ppm: 200.0,
            slew_ppm: 1000.0,
            step_threshold_ms: 1.5,
        }
    }
}

impl ClockConfig {
    /// A clear error for a setting no mapping can work with.
    pub fn validate(&self) -> Result<(), String> {
        for (key, v, positive) in [
            ("min_delay_ms", self.min_delay_ms, false),
            ("window_s", self.window_s, true),
            ("reset_threshold_ms", self.reset_threshold_ms, true),
            ("max_drift_ppm", self.max_drift_ppm, false),
            ("slew_ppm", self.slew_ppm, false),
            ("step_threshold_ms", self.step_threshold_ms, false),
        ] {
            if !(v.is_finite() && (v > 0.0 || (!positive && v == 0.0))) {
                let bound = if positive { "> 0" } else { "≥ 0" };
                return Err(format!("clock.{key} must be finite and {bound}, not {v}"));
            }
        }
        if self.min_samples == 0 {
            return Err("clock.min_samples must be at least 1".into());
        }
        Ok(())
    }
}

/// The result of mapping one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mapped {
    /// Host time of the device instant.
    pub host_ns: u64,
    /// The mapping was (re)initialised recently: fewer than `min_samples` since.
    pub relocking: bool,
    /// This sample started a re-lock (device clock reset or jump).
    pub reset: bool,
    /// How far this sample moved the mapping (ns): its host time minus where the mapping
    /// before it put this device instant (a lower delay's step, or a slew's share). A track
    /// fed the times sees the device's time base jump by it. 0 on the sample that starts a
    /// (re-)lock and on samples not trusted (a frozen clock, an isolated outlier).
    pub shift_ns: f64,
    /// The mapped time's σ as the mapping judges it (ns): the delays' median excess over the
    /// envelope over √(samples in the window), with what is still being slewed. Simulated
    /// (10–100 Hz, 1–10 ms of uniform link jitter, 2–12 s after start) this is 1.2–2.3× the RMS
    /// error. 0 when not mapped from a device clock (unknown).
    pub sigma_ns: f64,
}

#[derive(Debug, Clone, Copy)]
struct Point {
    d: f64,
    h: f64,
}

/// See [`ClockMapper::envelope_bias_ns`].
const ENVELOPE_BIAS_FACTOR: f64 = 3.7;

/// Device-time → host-time mapper for one device.
#[derive(Debug, Clone)]
pub struct ClockMapper {
    config: ClockConfig,
    window: VecDeque<Point>,
    hull: Vec<Point>,
    /// Line h = a + b·(d − d_ref) of the lower envelope (before subtracting the min delay).
    line: Option<(f64, f64, f64)>,
    /// The window's median delay above the line (ns), and its scratch.
    median_excess_ns: f64,
    excess: Vec<f64>,
    /// Mapped times = the line + this (ns): what of the line's changes is still being slewed.
    slewing: f64,
    since_reset: usize,
    /// Consecutive samples earlier than the envelope allows.
    impossible_run: usize,
    /// Samples whose device time had not moved since the previous one.
    frozen: u64,
    resets: u64,
    outliers: u64,
    /// Reference times, subtracted to keep the arithmetic in f64 precise.
    d0: Option<u64>,
    h0: u64,
}

impl ClockMapper {
    pub fn new(config: ClockConfig) -> Self {
        Self {
            config,
            window: VecDeque::new(),
            hull: Vec::new(),
            line: None,
            median_excess_ns: 0.0,
            excess: Vec::new(),
            slewing: 0.0,
            since_reset: 0,
            impossible_run: 0,
            frozen: 0,
            resets: 0,
            outliers: 0,
            d0: None,
            h0: 0,
        }
    }

    pub fn resets(&self) -> u64 {
        self.resets
    }
    pub fn outliers(&self) -> u64 {
        self.outliers
    }
    /// Samples whose device time had not moved since the previous one (a frozen clock).
    pub fn frozen(&self) -> u64 {
        self.frozen
    }

    /// Host time of a device instant from this sample's (device time, host receive time).
    pub fn map(&mut self, device_ns: u64, receive_ns: u64) -> Mapped {
        let min_delay = self.config.min_delay_ms * 1e6;
        if !self.config.device_clock {
            return Mapped {
                host_ns: (receive_ns as f64 - min_delay).max(0.0) as u64,
                relocking: false,
                reset: false,
                shift_ns: 0.0,
                sigma_ns: 0.0,
            };
        }
        let mut reset = false;
        if self.d0.is_none() {
            self.start(device_ns, receive_ns);
        }
        let mut p = self.point(device_ns, receive_ns);
        if self
            .window
            .back()
            .is_some_and(|last| p.d == last.d && p.h > last.h)
        {
            // The device clock did not move while the host's did (a frozen or zero timestamp):
            // its times say nothing; the receive time is the best there is, not trusted.
            self.frozen += 1;
            return Mapped {
                host_ns: (receive_ns as f64 - min_delay).max(0.0) as u64,
                relocking: true,
                reset: false,
                shift_ns: 0.0,
                sigma_ns: 0.0,
            };
        }
        if let Some(pred) = self.envelope_at(p.d) {
            let gap = p.h - pred; // ≥ 0 up to estimation error for a consistent sample
            let threshold = self.config.reset_threshold_ms * 1e6;
            let went_back = self.window.back().is_some_and(|last| p.d < last.d);
            if went_back || gap.abs() > threshold {
                if went_back || gap < 0.0 || self.since_reset >= self.config.min_samples {
                    // A jump of the device clock: start over.
                    self.resets += 1;
                    reset = true;
                    self.start(device_ns, receive_ns);
                    p = self.point(device_ns, receive_ns);
                }
            } else if gap < -0.25 * threshold {
                // Earlier than the envelope allows. One such sample is an outlier: ignore it.
                // A run of them means the envelope is wrong: its anchor arrived late (while
                // re-locking: 2 in a row), or the device clock stepped forward (`min_samples`
                // in a row): start over from this sample.
                self.outliers += 1;
                self.impossible_run += 1;
                let relocking = self.since_reset < self.config.min_samples;
                let run_needed = if relocking {
                    2
                } else {
                    self.config.min_samples.max(2)
                };
                if self.impossible_run < run_needed {
                    // Either this sample's receive stamp or its device time is wrong (after a
                    // forward clock step the line puts it 300 ms late): mapped by the line,
                    // but not to be trusted until the run ends or re-locks.
                    let host = self.host_of(pred + self.slewing - min_delay);
                    return Mapped {
                        host_ns: host,
                        relocking: true,
                        reset,
                        shift_ns: 0.0,
                        sigma_ns: 0.0,
                    };
                }
                if !relocking {
                    self.resets += 1;
                    reset = true;
                }
                self.start(device_ns, receive_ns);
                p = self.point(device_ns, receive_ns);
            }
        }
        self.impossible_run = 0;
        let before = self.envelope_at(p.d).map(|line| line - self.envelope_bias_ns());
        let mapped_before = before.map(|line| line + self.slewing);
        let previous_d = self.window.back().map(|l| l.d);
        self.push(p);
        let env = self.envelope_at(p.d).unwrap_or(p.h) - self.envelope_bias_ns();
        self.slew(before, env, previous_d.map(|d| p.d - d));
        let mapped = env + self.slewing;
        Mapped {
            host_ns: self.host_of(mapped - min_delay),
            relocking: self.since_reset < self.config.min_samples,
            reset,
            shift_ns: match mapped_before {
                Some(b) if !reset => mapped - b,
                _ => 0.0,
            },
            sigma_ns: (self.median_excess_ns.powi(2) / self.window.len().max(1) as f64
                + self.slewing.powi(2))
            .sqrt(),
        }
    }

    /// Keeps the mapped time where the line `before` had it at this sample, then lets at most
    /// `slew_ppm` of the `elapsed_ns` since the previous one of the difference through.
    fn slew(&mut self, before: Option<f64>, env: f64, elapsed_ns: Option<f64>) {
        let locked = self.since_reset > self.config.min_samples;
        self.slewing = match (before, elapsed_ns) {
            (Some(before), Some(elapsed)) if locked => {
                let offset = self.slewing + before - env;
                let budget = (self.config.slew_ppm * 1e-6 * elapsed).max(0.0);
                if offset.abs() <= self.config.step_threshold_ms * 1e6 {
                    offset - offset.clamp(-budget, budget)
                } else {
                    0.0
                }
            }
            _ => 0.0,
        };
    }

    fn start(&mut self, device_ns: u64, receive_ns: u64) {
        self.window.clear();
        self.hull.clear();
        self.line = None;
        self.slewing = 0.0;
        self.since_reset = 0;
        self.d0 = Some(device_ns);
        self.h0 = receive_ns;
    }

    fn point(&self, device_ns: u64, receive_ns: u64) -> Point {
        let d0 = self.d0.unwrap_or(device_ns);
        Point {
            d: device_ns as f64 - d0 as f64,
            h: receive_ns as f64 - self.h0 as f64,
        }
    }

    fn host_of(&self, h_rel: f64) -> u64 {
        (self.h0 as f64 + h_rel).max(0.0) as u64
    }

    fn push(&mut self, p: Point) {
        self.window.push_back(p);
        self.since_reset += 1;
        let span = self.config.window_s * 1e9;
        while self.window.len() > 2 && self.window.front().is_some_and(|f| p.d - f.d > span) {
            self.window.pop_front();
        }
        self.fit();
    }

    /// Lower convex hull (monotone chain over device time), then the edge spanning the mean.
    fn fit(&mut self) {
        self.hull.clear();
        for &p in &self.window {
            while self.hull.len() >= 2 {
                let (a, b) = (self.hull[self.hull.len() - 2], self.hull[self.hull.len() - 1]);
                // Remove b if it lies on or above the segment a → p.
                if (b.d - a.d) * (p.h - a.h) - (b.h - a.h) * (p.d - a.d) <= 0.0 {
                    self.hull.pop();
                } else {
                    break;
                }
            }
            if self.hull.last().is_none_or(|l| p.d > l.d) {
                self.hull.push(p);
            } else if let Some(l) = self.hull.last_mut()
                && p.h < l.h
            {
                *l = p; // same device time, smaller delay
            }
        }
        let n = self.window.len() as f64;
        let mean_d = self.window.iter().map(|p| p.d).sum::<f64>() / n;
        self.line = match self.hull.len() {
            0 => None,
            1 => Some((self.hull[0].h, 1.0, self.hull[0].d)),
            _ => {
                let i = self
                    .hull
                    .windows(2)
                    .position(|w| w[1].d >= mean_d)
                    .unwrap_or(self.hull.len() - 2);
                let (a, b) = (self.hull[i], self.hull[i + 1]);
                let slope = (b.h - a.h) / (b.d - a.d);
                let limit = self.config.max_drift_ppm * 1e-6;
                if (slope - 1.0).abs() <= limit {
                    Some((a.h, slope, a.d))
                } else {
                    // A short hull edge can be steeper than any clock drifts: clamp the rate and
                    // take the supporting line of that slope.
                    let slope = slope.clamp(1.0 - limit, 1.0 + limit);
                    let c = self
                        .hull
                        .iter()
                        .map(|p| p.h - slope * p.d)
                        .fold(f64::INFINITY, f64::min);
                    Some((c, slope, 0.0))
                }
            }
        };
        // The median, not the mean: a busy host's odd late sample moves it little.
        self.median_excess_ns = match self.line {
            Some((h, slope, d_ref)) => {
                self.excess.clear();
                self.excess.extend(
                    self.window
                        .iter()
                        .map(|p| (p.h - (h + slope * (p.d - d_ref))).max(0.0)),
                );
                let mid = self.excess.len() / 2;
                *self.excess.select_nth_unstable_by(mid, f64::total_cmp).1
            }
            None => 0.0,
        };
    }

    fn envelope_at(&self, d: f64) -> Option<f64> {
        self.line.map(|(h, slope, d_ref)| h + slope * (d - d_ref))
    }

    /// How far the envelope lies above the least delays on average (ns): the tightest of n
    /// delays exceeds the least possible by about their spread over n, so a line on them is
    /// late by that. 3.7 × the median excess over n: the mean error of the uncorrected mapping,
    /// simulated at 10–100 Hz with 1–10 ms of uniform jitter, 2–12 s after start.
    fn envelope_bias_ns(&self) -> f64 {
        ENVELOPE_BIAS_FACTOR * self.median_excess_ns / self.window.len().max(1) as f64
    }

    /// Maps a device instant without adding a sample (e.g. the exposure start of a frame whose
    /// pair was already added).
    pub fn host_time_of(&self, device_ns: u64) -> Option<u64> {
        let d0 = self.d0?;
        let env = self.envelope_at(device_ns as f64 - d0 as f64)?;
        Some(self.host_of(env + self.slewing - self.envelope_bias_ns() - self.config.min_delay_ms * 1e6))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_mapping_s_sigma_is_its_error_or_somewhat_more() {
        // Station- and inclinometer-like links, 2–12 s after start: a σ the estimator can take
        // for the mapped times' error, neither hiding it nor far above it.
        for (rate_hz, jitter_ms) in [(10.0, 3.0), (20.0, 3.0), (10.0, 10.0), (100.0, 1.0)] {
            let (mut error2, mut sigma2, mut n, mut sum_e) = (0.0, 0.0, 0.0, 0.0);
            for seed in 0..40u64 {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut m = ClockMapper::new(ClockConfig {
                    device_clock: true,
                    min_delay_ms: 36.0,
                    ..ClockConfig::default()
                });
                for k in 0..(12.0 * rate_hz) as u64 {
                    let t = k as f64 / rate_hz;
                    let device = ((2.5 + t * (1.0 - 30e-6)) * 1e9) as u64;
                    let delay_s = 0.036 + rng.random_range(0.0..jitter_ms * 1e-3);
                    let out = m.map(device, ((1.0 + t + delay_s) * 1e9) as u64);
                    if t >= 2.0 {
                        sum_e += out.host_ns as f64 - (1.0 + t) * 1e9;
                        error2 += (out.host_ns as f64 - (1.0 + t) * 1e9).powi(2);
                        sigma2 += out.sigma_ns.powi(2);
                        n += 1.0;
                    }
                }
            }
            let ratio = (error2 / sigma2).sqrt();
            let mean_ms = sum_e / n * 1e-6;
            assert!(
                mean_ms.abs() <= 0.25 * (error2 / n).sqrt() * 1e-6,
                "{rate_hz} Hz, {jitter_ms} ms: mean error {mean_ms:.4} ms (the envelope is late)"
            );
            assert!(
                (0.4..=1.25).contains(&ratio),
                "{rate_hz} Hz, {jitter_ms} ms: error {:.3} ms, σ {:.3} ms",
                (error2 / n).sqrt() * 1e-6,
                (sigma2 / n).sqrt() * 1e-6
            );
        }
        let mut plain = ClockMapper::new(ClockConfig::default());
        assert_eq!(plain.map(5, 10).sigma_ns, 0.0, "no device clock: unknown");
    }

    /// A device clock with 1 s offset and 50 ppm drift, 20 Hz samples, 2 ms minimum delay
    /// plus 0–35 ms uniform jitter.
    struct Device {
        rng: ChaCha8Rng,
        offset_ns: f64,
        drift: f64,
    }

    impl Device {
        fn device_time(&self, host_event_ns: f64) -> u64 {
            (host_event_ns * (1.0 + self.drift) + self.offset_ns) as u64
        }
        fn sample(&mut self, host_event_ns: f64) -> (u64, u64) {
            let delay = 2e6 + self.rng.random_range(0.0..35e6);
            (self.device_time(host_event_ns), (host_event_ns + delay) as u64)
        }
    }

    fn config() -> ClockConfig {
        ClockConfig {
            device_clock: true,
            min_delay_ms: 2.0,
            ..ClockConfig::default()
        }
    }

    /// Worst and RMS mapped-time error over the 5 s after `seconds` of samples.
    fn errors_after(seed: u64, seconds: f64, rate_hz: f64) -> (f64, f64) {
        let mut dev = Device {
            rng: ChaCha8Rng::seed_from_u64(seed),
            offset_ns: 1e9,
            drift: 50e-6,
        };
        let mut m = ClockMapper::new(config());
        let start = 5e9;
        let n = (seconds * rate_hz) as usize;
        let (mut worst, mut sum2, mut count): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for k in 0..n + (5.0 * rate_hz) as usize {
            let t = start + k as f64 * 1e9 / rate_hz;
            let (d, h) = dev.sample(t);
            let mapped = m.map(d, h);
            if k >= n {
                let e = mapped.host_ns as f64 - t;
                worst = worst.max(e.abs());
                sum2 += e * e;
                count += 1.0;
            }
        }
        (worst, (sum2 / count).sqrt())
    }

    #[test]
    fn offset_drift_and_jitter_within_half_a_millisecond_after_10_s() {
        // The error is set by the lowest of the delays seen: with N samples of 0–35 ms jitter
        // the best one still exceeds 0.5 ms with probability (1 − 0.5/35)^N (6 % at 200
        // samples, 10 s at 20 Hz). So: RMS over the next 5 s below 0.5 ms on 95 % of 40 seeds
        // at 100 Hz (an inclinometer), and on most seeds at 20 Hz (a total station).
        for (rate, fraction) in [(100.0, 0.95), (20.0, 0.6)] {
            let ok = (0..40)
                .filter(|&seed| errors_after(seed, 10.0, rate).1 < 0.5e6)
                .count();
            assert!(
                ok as f64 >= fraction * 40.0,
                "{rate} Hz: {ok} of 40 seeds within 0.5 ms RMS"
            );
        }
    }

    /// `cargo test -p tspose-time report -- --ignored --nocapture`: the figures of the issue.
    #[test]
    #[ignore]
    fn report() {
        for rate in [20.0, 50.0, 100.0] {
            let e: Vec<(f64, f64)> = (0..100).map(|s| errors_after(s, 10.0, rate)).collect();
            let worst = e.iter().map(|x| x.0).fold(0.0, f64::max) / 1e6;
            let mut rms: Vec<f64> = e.iter().map(|x| x.1 / 1e6).collect();
            rms.sort_by(f64::total_cmp);
            println!(
                "{rate:>5} Hz: worst {worst:.3} ms, RMS median {:.3} ms, RMS p95 {:.3} ms (100 seeds)",
                rms[50], rms[95]
            );
        }
    }

    #[test]
    fn recovers_after_a_device_clock_reset() {
        let mut dev = Device {
            rng: ChaCha8Rng::seed_from_u64(3),
            offset_ns: 1e9,
            drift: 50e-6,
        };
        let mut m = ClockMapper::new(config());
        let mut t = 1e9;
        for _ in 0..1000 {
            let (d, h) = dev.sample(t);
            m.map(d, h);
            t += 10e6;
        }
        dev.offset_ns = -t + 1e6; // the device restarts from ~0
        let mut resets = 0;
        let mut sum2 = 0.0;
        for k in 0..1500 {
            let (d, h) = dev.sample(t);
            let r = m.map(d, h);
            resets += r.reset as u32;
            if k == 0 {
                assert!(r.reset && r.relocking);
            }
            if k >= 1000 {
                assert!(!r.relocking);
                sum2 += (r.host_ns as f64 - t).powi(2);
            }
            t += 10e6;
        }
        assert_eq!(resets, 1);
        assert_eq!(m.resets(), 1);
        let rms = (sum2 / 500.0).sqrt();
        assert!(rms < 0.5e6, "after re-lock: {:.3} ms RMS", rms / 1e6);
    }

    #[test]
    fn early_outliers_are_ignored() {
        let mut dev = Device {
            rng: ChaCha8Rng::seed_from_u64(4),
            offset_ns: 1e9,
            drift: -30e-6,
        };
        let mut m = ClockMapper::new(config());
        let mut t = 1e9;
        let mut worst: f64 = 0.0;
        for k in 0..600 {
            let (d, mut h) = dev.sample(t);
            if k % 97 == 50 {
                h -= 200_000_000; // a receive stamp 200 ms too early: impossible
            }
            let r = m.map(d, h);
            if k > 300 {
                worst = worst.max((r.host_ns as f64 - t).abs());
            }
            t += 50e6;
        }
        assert!(m.outliers() >= 5, "{}", m.outliers());
        assert_eq!(m.resets(), 0);
        assert!(worst < 0.5e6, "{:.3} ms", worst / 1e6);
    }

    #[test]
    fn the_samples_of_a_forward_clock_step_are_not_trusted_before_the_re_lock() {
        // 20 Hz, the device clock 300 ms ahead from sample 200 on: the line maps the next
        // `min_samples` samples 300 ms late until the run of impossible ones re-locks it.
        // They said `relocking: false`, and a 1 m/s track took them 30 cm off, unflagged.
        let mut m = ClockMapper::new(config());
        for k in 0..260u64 {
            let t = 1e9 + k as f64 * 50e6;
            let step = if k >= 200 { 300e6 } else { 0.0 };
            let r = m.map((t + step + 1e9) as u64, (t + 2e6 + (k % 3) as f64 * 1e6) as u64);
            let error_ms = (r.host_ns as f64 - t) / 1e6;
            if error_ms.abs() > 10.0 {
                assert!(r.relocking, "sample {k}: {error_ms:.1} ms off, trusted");
            }
        }
        assert_eq!(m.resets(), 1);
    }

    /// RMS mapped-time error over samples 500…999 of a 100 Hz device whose samples are
    /// altered by `alter(k, device_ns, receive_ns)`, with the device clock stepping forward by
    /// `step_ns` at sample 300.
    fn rms_after_trouble(alter: impl Fn(usize, &mut u64, &mut u64), step_ns: f64) -> (f64, u64) {
        let mut dev = Device {
            rng: ChaCha8Rng::seed_from_u64(5),
            offset_ns: 1e9,
            drift: 20e-6,
        };
        let mut m = ClockMapper::new(config());
        let mut t = 1e9;
        let mut sum2 = 0.0;
        for k in 0..1000 {
            if k == 300 {
                dev.offset_ns += step_ns;
            }
            let (mut d, mut h) = dev.sample(t);
            alter(k, &mut d, &mut h);
            let r = m.map(d, h);
            if k >= 500 {
                sum2 += (r.host_ns as f64 - t).powi(2);
            }
            t += 10e6;
        }
        ((sum2 / 500.0).sqrt(), m.resets())
    }

    #[test]
    fn a_frozen_device_clock_is_never_trusted() {
        for frozen_at in [0, u64::MAX] {
            let mut dev = Device {
                rng: ChaCha8Rng::seed_from_u64(9),
                offset_ns: 1e9,
                drift: 20e-6,
            };
            let mut m = ClockMapper::new(config());
            let mut t = 1e9;
            let mut trusted_after = 0;
            for k in 0..300 {
                let (d, h) = dev.sample(t);
                // From sample 100 on the device reports one time only (0, or stuck).
                let d = if k < 100 {
                    d
                } else if frozen_at == 0 {
                    0
                } else {
                    dev.device_time(1e9 + 99.0 * 10e6)
                };
                let r = m.map(d, h);
                if k > 101 && !r.relocking {
                    trusted_after += 1;
                }
                t += 10e6;
            }
            assert_eq!(trusted_after, 0, "frozen at {frozen_at}");
            assert!(m.frozen() > 150);
        }
    }

    #[test]
    fn a_late_first_sample_does_not_lock_the_mapping_late() {
        // 125–500 ms late: below the reset threshold, above the outlier bound.
        for late_ms in [150.0, 300.0, 480.0] {
            let (rms, resets) = rms_after_trouble(
                |k, _, h| {
                    if k == 0 {
                        *h += (late_ms * 1e6) as u64;
                    }
                },
                0.0,
            );
            assert!(
                rms < 0.5e6,
                "first sample {late_ms} ms late: {:.3} ms RMS",
                rms / 1e6
            );
            assert_eq!(resets, 0);
        }
    }

    #[test]
    fn a_forward_clock_step_below_the_reset_threshold_re_locks() {
        // (The jitter is 0–35 ms: from 160 ms on every later sample is impossible.)
        for step_ms in [200.0, 300.0, 480.0] {
            let (rms, resets) = rms_after_trouble(|_, _, _| {}, step_ms * 1e6);
            assert!(rms < 0.5e6, "step {step_ms} ms: {:.3} ms RMS", rms / 1e6);
            assert_eq!(resets, 1, "step {step_ms} ms");
        }
    }

    #[test]
    fn a_locked_mapping_moves_smoothly_when_a_lower_delay_arrives() {
        // A station at 20 Hz with 0–3 ms of link jitter and, 1 sample in 10, a host busy for
        // up to 20 ms more. Each new lowest delay moved the fitted line at once: mapped times
        // stepped by up to 1.2 ms between samples (a 1 m/s track jumps 1.2 mm).
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let drift = -30e-6;
            let mut m = ClockMapper::new(ClockConfig {
                device_clock: true,
                min_delay_ms: 36.0,
                ..ClockConfig::default()
            });
            let mut previous: Option<f64> = None;
            let mut worst_step: f64 = 0.0;
            for k in 0..400 {
                let t = 5e9 + k as f64 * 50e6;
                let busy = if rng.random_range(0..10) == 0 {
                    rng.random_range(0.0..20e6)
                } else {
                    0.0
                };
                let delay = 36e6 + rng.random_range(0.0..3e6) + busy;
                let r = m.map((t * (1.0 + drift) + 2.5e9) as u64, (t + delay) as u64);
                let e = r.host_ns as f64 - t;
                if !r.relocking
                    && let Some(p) = previous
                {
                    worst_step = worst_step.max((e - p).abs());
                }
                previous = (!r.relocking).then_some(e);
            }
            // The slew, the clamped rate and the true one over 50 ms (61.5 µs).
            let c = ClockConfig::default();
            let bound = (c.slew_ppm + c.max_drift_ppm - drift * 1e6) * 1e-6 * 50e6;
            assert!(
                worst_step <= bound + 1.0,
                "seed {seed}: mapped time stepped {:.0} µs between samples",
                worst_step / 1e3
            );
        }
    }

    #[test]
    fn a_sample_s_shift_is_how_far_it_moved_the_mapped_times() {
        // 20 Hz, 2–5 ms of delay, 1 in 15 samples up to 3 ms below the least so far (a new
        // least delay: a step above 1.5 ms, a slew below). The error of the mapped time changes
        // from one sample to the next by the shift, up to the line's rate error (≤ 250 ppm of
        // 50 ms).
        let (mut steps, mut slews) = (0, 0);
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut m = ClockMapper::new(config());
            let mut least: f64 = 5e6;
            let mut previous: Option<f64> = None;
            for k in 0..600 {
                let t = 5e9 + k as f64 * 50e6;
                if k > 20 && rng.random_range(0..15) == 0 {
                    least = (least - rng.random_range(0.0..3e6)).max(2e6);
                }
                let delay = 2e6 + least + rng.random_range(0.0..3e6);
                let r = m.map((t * (1.0 + 40e-6) + 1e9) as u64, (t + delay) as u64);
                let e = r.host_ns as f64 - t;
                if let Some(p) = previous {
                    assert!(
                        (e - p - r.shift_ns).abs() <= 12.5e3 + 1.0,
                        "seed {seed}, sample {k}: error moved {:.1} µs, shift {:.1} µs",
                        (e - p) / 1e3,
                        r.shift_ns / 1e3
                    );
                }
                steps += usize::from(r.shift_ns.abs() > 1.5e6);
                slews += usize::from(r.shift_ns.abs() > 1e3 && r.shift_ns.abs() <= 1.5e6);
                previous = (!r.relocking).then_some(e);
            }
        }
        assert!(steps > 10 && slews > 100, "{steps} steps, {slews} slewed samples");
    }

    #[test]
    fn a_clock_setting_no_mapping_works_with_is_refused() {
        assert!(ClockConfig::default().validate().is_ok());
        for bad in [
            ClockConfig {
                slew_ppm: -1.0,
                ..ClockConfig::default()
            },
            ClockConfig {
                step_threshold_ms: f64::NAN,
                ..ClockConfig::default()
            },
            ClockConfig {
                window_s: 0.0,
                ..ClockConfig::default()
            },
            ClockConfig {
                min_delay_ms: -2.0,
                ..ClockConfig::default()
            },
            ClockConfig {
                min_samples: 0,
                ..ClockConfig::default()
            },
        ] {
            let e = bad.validate().unwrap_err();
            assert!(e.starts_with("clock."), "{e}");
        }
    }

    #[test]
    fn devices_without_a_clock_subtract_the_latency() {
        let mut m = ClockMapper::new(ClockConfig {
            device_clock: false,
            min_delay_ms: 5.0,
            ..ClockConfig::default()
        });
        assert_eq!(m.map(0, 1_000_000_000).host_ns, 995_000_000);
    }
}
